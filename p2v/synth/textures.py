"""Solid (3-D) procedural textures with random palettes.

A texture is a deterministic function of the object-frame position, so a surface point has
the same colour from every view (what multi-view stereo and COLMAP need), and it is evaluated
only at ray hits. Kinds: value-noise fBm, stripes (noise-warped), 3-D checker, marble,
lattice dots, and a cell mosaic. Every kind gets a fine high-contrast detail layer so that
SIFT finds features at 512² even on flat-looking parts. Palettes are drawn independently of
the category, so colour carries no class information.
"""

from __future__ import annotations

import colorsys
import math
from dataclasses import dataclass, field

import numpy as np

KINDS = ("noise", "stripes", "checker", "marble", "dots", "cells")

_M1, _M2, _M3 = np.uint32(0x9E3779B1), np.uint32(0x85EBCA77), np.uint32(0xC2B2AE3D)


def _hash3(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, salt: int) -> np.ndarray:
    """Integer lattice hash → uniform floats in [0, 1) (wrapping uint32 arithmetic)."""
    h = ix.astype(np.uint32) * _M1
    h ^= iy.astype(np.uint32) * _M2
    h ^= iz.astype(np.uint32) * _M3
    h ^= np.uint32(salt & 0xFFFFFFFF)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x2C1B3C6D)
    h ^= h >> np.uint32(12)
    h *= np.uint32(0x297A2D39)
    h ^= h >> np.uint32(15)
    return h.astype(np.float64) * (1.0 / 4294967296.0)


def _mix32(h: np.ndarray) -> np.ndarray:
    """Finaliser of a 32-bit hash (in place) → uniform float32 in [0, 1)."""
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x2C1B3C6D)
    h ^= h >> np.uint32(12)
    h *= np.uint32(0x297A2D39)
    h ^= h >> np.uint32(15)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / 16777216.0)


def value_noise(p: np.ndarray, salt: int) -> np.ndarray:
    """Trilinear value noise with smoothstep fade at ``p (N, 3)`` → ``(N,)`` float32 in [0, 1).

    Equal to hashing every lattice corner with :func:`_hash3`-style mixing; the per-axis
    products are shared between corners ((i + 1)·M = i·M + M in wrapping arithmetic).
    """
    fl = np.floor(p)
    i = fl.astype(np.int64).astype(np.uint32)
    f = (p - fl).astype(np.float32)
    f = f * f * (np.float32(3.0) - np.float32(2.0) * f)
    hx0 = i[:, 0] * _M1 ^ np.uint32(salt & 0xFFFFFFFF)
    hy0 = i[:, 1] * _M2
    hz0 = i[:, 2] * _M3
    hx = (hx0, (i[:, 0] + np.uint32(1)) * _M1 ^ np.uint32(salt & 0xFFFFFFFF))
    hy = (hy0, hy0 + _M2)
    hz = (hz0, hz0 + _M3)
    fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]

    def corner(a, b, c):
        return _mix32(hx[a] ^ hy[b] ^ hz[c])

    def lerp(u, v, w):
        return u + (v - u) * w

    x00 = lerp(corner(0, 0, 0), corner(1, 0, 0), fx)
    x10 = lerp(corner(0, 1, 0), corner(1, 1, 0), fx)
    x01 = lerp(corner(0, 0, 1), corner(1, 0, 1), fx)
    x11 = lerp(corner(0, 1, 1), corner(1, 1, 1), fx)
    return lerp(lerp(x00, x10, fy), lerp(x01, x11, fy), fz)


def fbm(p: np.ndarray, salt: int, octaves: int = 3) -> np.ndarray:
    """Fractal sum of value noise, normalised to about [0, 1]."""
    out = np.zeros(len(p), dtype=np.float32)
    amp, norm = 1.0, 0.0
    for o in range(octaves):
        out += np.float32(amp) * value_noise(p * (2.0**o), salt + 7919 * o)
        norm += amp
        amp *= 0.5
    return out / np.float32(norm)


def random_palette(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` colours far apart in lightness and hue (strong contrast), ``(n, 3)`` in [0, 1]."""
    h0 = rng.random()
    cols = []
    for k in range(n):
        h = (h0 + k / n + rng.uniform(-0.08, 0.08)) % 1.0
        s = rng.uniform(0.15, 0.9)
        v = (0.3 + 0.7 * ((k + rng.uniform(0.2, 1.0)) / n)) if n > 1 else rng.uniform(0.5, 1.0)
        cols.append(colorsys.hsv_to_rgb(h, s, min(v, 1.0)))
    cols = np.array(cols)
    return cols[rng.permutation(n)]


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


@dataclass
class SolidTexture:
    """A solid texture: ``texture(points (N, 3)) -> (N, 3)`` albedo in [0, 1].

    Attributes:
        kind: one of :data:`KINDS`.
        palette: ``(K, 3)`` colours.
        frequency: pattern cycles per object unit (the object's diagonal is 1).
        rotation, offset: orientation and phase of the pattern.
        detail: contrast of the fine detail layer (0..1).
        detail_frequency: cycles per unit of the detail layer.
        salt: hash salt (the texture's own random stream).
    """

    kind: str
    palette: np.ndarray
    frequency: float
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    detail: float = 0.3
    detail_frequency: float = 60.0
    salt: int = 0

    def _mix(self, t: np.ndarray) -> np.ndarray:
        """Palette lookup at ``t ∈ [0, 1]`` with linear blending between neighbours."""
        k = len(self.palette)
        x = np.clip(t, 0.0, 1.0) * (k - 1)
        i0 = np.clip(np.floor(x).astype(np.int64), 0, k - 2) if k > 1 else np.zeros(len(t), np.int64)
        if k == 1:
            return np.repeat(self.palette[:1], len(t), axis=0)
        w = (x - i0)[:, None]
        return self.palette[i0] * (1 - w) + self.palette[i0 + 1] * w

    def __call__(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        q = (p @ self.rotation.T) * self.frequency + self.offset
        kind = self.kind
        if kind == "noise":
            t = fbm(q, self.salt, 3)
            t = 0.5 + (t - 0.5) * 2.2  # stretch contrast: fBm clusters around 0.5
            col = self._mix(t)
        elif kind == "stripes":
            warp = 1.5 * fbm(q * 0.5, self.salt + 1, 2)
            t = 0.5 + 0.5 * np.sin(2 * math.pi * q[:, 0] + warp * 2 * math.pi)
            col = self._mix(np.clip((t - 0.5) * 4 + 0.5, 0, 1))
        elif kind == "checker":
            c = np.floor(q).astype(np.int64).sum(axis=1) & 1
            col = self.palette[np.minimum(c * (len(self.palette) - 1), len(self.palette) - 1)]
        elif kind == "marble":
            n = fbm(q, self.salt + 2, 3)
            t = 0.5 + 0.5 * np.sin(2 * math.pi * (q[:, 0] * 0.5 + 2.5 * n))
            col = self._mix(t**0.7)
        elif kind == "dots":
            cell = np.floor(q)
            ci = cell.astype(np.int64)
            jit = np.stack([_hash3(ci[:, 0], ci[:, 1], ci[:, 2], self.salt + 11 + a) for a in range(3)], axis=1)
            local = q - cell - (0.3 + 0.4 * jit)
            rad = 0.18 + 0.14 * _hash3(ci[:, 0], ci[:, 1], ci[:, 2], self.salt + 17)
            inside = _length(local) < rad
            pick = 1 + (_hash3(ci[:, 0], ci[:, 1], ci[:, 2], self.salt + 23) * (len(self.palette) - 1)).astype(np.int64)
            pick = np.minimum(pick, len(self.palette) - 1)
            col = np.where(inside[:, None], self.palette[pick], self.palette[0])
        elif kind == "cells":
            ci = np.floor(q).astype(np.int64)
            pick = (_hash3(ci[:, 0], ci[:, 1], ci[:, 2], self.salt + 29) * len(self.palette)).astype(np.int64)
            col = self.palette[np.minimum(pick, len(self.palette) - 1)]
        else:
            raise ValueError(f"unknown texture kind {kind!r}")
        if self.detail > 0:
            d = value_noise(p * self.detail_frequency + self.offset * 3.1, self.salt + 31)
            col = col * (1.0 - self.detail + 2.0 * self.detail * d)[:, None]
        return np.clip(col, 0.0, 1.0)


def _length(v: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("...i,...i->...", v, v))


def random_texture(rng: np.random.Generator) -> SolidTexture:
    """A texture of random kind, palette, scale and orientation."""
    kind = KINDS[int(rng.integers(len(KINDS)))]
    n_colors = int(rng.integers(2, 5))
    freq = {"noise": (6, 16), "stripes": (5, 14), "checker": (8, 20), "marble": (3, 8), "dots": (10, 24), "cells": (10, 24)}[kind]
    return SolidTexture(
        kind=kind,
        palette=random_palette(rng, n_colors),
        frequency=float(rng.uniform(*freq)),
        rotation=_random_rotation(rng),
        offset=rng.uniform(-100, 100, size=3),
        detail=float(rng.uniform(0.25, 0.45)),
        detail_frequency=float(rng.uniform(40, 80)),
        salt=int(rng.integers(0, 2**31)),
    )
