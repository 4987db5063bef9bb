"""Solid (3-D) procedural textures with random palettes.

A texture is a deterministic function of the object-frame position, so a surface point has
the same colour from every view (what multi-view stereo and COLMAP need), and it is evaluated
only at ray hits. Kinds: value-noise fBm, stripes (noise-warped), 3-D checker, marble,
lattice dots, and a cell mosaic. Every kind gets a fine high-contrast detail layer so that
SIFT finds features at 512² even on flat-looking parts. Palettes are drawn independently of
the category, so colour carries no class information.

:data:`OOD_KINDS` ("wood": noise-warped growth rings about an axis, "lines": thin lines of a
3-D grid) are kept out of training: :func:`random_texture` never draws them; only the
out-of-distribution shape family (:mod:`p2v.synth.families`) is textured with them, through
:func:`random_ood_texture`.
"""

from __future__ import annotations

import colorsys
import math
from dataclasses import dataclass, field

import numpy as np

KINDS = ("noise", "stripes", "checker", "marble", "dots", "cells")  # what random_texture draws
OOD_KINDS = ("wood", "lines")  # kept out of training: only random_ood_texture draws them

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
    h >>= np.uint32(8)
    out = h.astype(np.float32)
    out *= np.float32(1.0 / 16777216.0)
    return out


def _lattice(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Integer cell (wrapped to uint32) and fractional position of ``q (3, N)`` float32."""
    fl = np.floor(q)
    f = q - fl
    return fl.astype(np.int32).view(np.uint32), f


def _lerp_(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``a + (b − a)·w``, written into ``b``."""
    b -= a
    b *= w
    b += a
    return b


def value_noise_t(q: np.ndarray, salt: int) -> np.ndarray:
    """Trilinear value noise with smoothstep fade at ``q (3, N)`` float32 → ``(N,)`` float32 in [0, 1).

    Lattice point ``(a, b, c)`` gets ``_mix32(a·M1 ^ salt ^ b·M2 ^ c·M3)``; the per-axis
    products are shared between the corners ((i + 1)·M = i·M + M in wrapping arithmetic).
    """
    i, f = _lattice(q)
    f *= f * (np.float32(3.0) - np.float32(2.0) * f)  # smoothstep fade, in place
    s = np.uint32(salt & 0xFFFFFFFF)
    ax = i[0] * _M1
    hx = (ax ^ s, (ax + _M1) ^ s)
    hy0 = i[1] * _M2
    hy = (hy0, hy0 + _M2)
    hz0 = i[2] * _M3
    hz = (hz0, hz0 + _M3)
    fx, fy, fz = f[0], f[1], f[2]

    def edge(b: int, c: int) -> np.ndarray:  # lerp along x of the corners (0, b, c), (1, b, c)
        yz = hy[b] ^ hz[c]
        return _lerp_(_mix32(hx[0] ^ yz), _mix32(hx[1] ^ yz), fx)

    x0 = _lerp_(edge(0, 0), edge(1, 0), fy)
    x1 = _lerp_(edge(0, 1), edge(1, 1), fy)
    return _lerp_(x0, x1, fz)


def value_noise(p: np.ndarray, salt: int) -> np.ndarray:
    """:func:`value_noise_t` at points ``p (N, 3)`` → ``(N,)`` float32 in [0, 1)."""
    return value_noise_t(np.ascontiguousarray(np.asarray(p, dtype=np.float32).reshape(-1, 3).T), salt)


def fbm_t(q: np.ndarray, salt: int, octaves: int = 3) -> np.ndarray:
    """Fractal sum of value noise at ``q (3, N)`` float32, normalised to about [0, 1]."""
    out = np.zeros(q.shape[1], dtype=np.float32)
    amp, norm = 1.0, 0.0
    for o in range(octaves):
        n = value_noise_t(q * np.float32(2.0**o) if o else q, salt + 7919 * o)
        n *= np.float32(amp)
        out += n
        norm += amp
        amp *= 0.5
    out *= np.float32(1.0 / norm)
    return out


def fbm(p: np.ndarray, salt: int, octaves: int = 3) -> np.ndarray:
    """:func:`fbm_t` at points ``p (N, 3)`` → ``(N,)`` float32."""
    return fbm_t(np.ascontiguousarray(np.asarray(p, dtype=np.float32).reshape(-1, 3).T), salt, octaves)


def _affine_t(pt: np.ndarray, M: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``M @ p + b`` for ``pt (3, N)`` float32 → ``(3, N)`` float32, without BLAS (no threads)."""
    M = np.asarray(M, dtype=np.float32)
    b = np.asarray(b, dtype=np.float32)
    out = np.empty_like(pt)
    tmp = np.empty_like(pt[0])
    for k in range(3):
        row = out[k]
        np.multiply(pt[0], M[k, 0], out=row)
        np.multiply(pt[1], M[k, 1], out=tmp)
        row += tmp
        np.multiply(pt[2], M[k, 2], out=tmp)
        row += tmp
        row += b[k]
    return out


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
        kind: one of :data:`KINDS` or :data:`OOD_KINDS`.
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

    def _palette_rows(self) -> np.ndarray:
        """The palette as rows ``(3, K)`` float32 (one row per channel, for 1-D gathers)."""
        return np.ascontiguousarray(np.asarray(self.palette, dtype=np.float32).T)

    def _mix(self, t: np.ndarray) -> np.ndarray:
        """Palette lookup at ``t ∈ [0, 1]`` ``(N,)`` with linear blending between neighbours → rows ``(3, N)`` float32."""
        pal = self._palette_rows()
        k = pal.shape[1]
        if k == 1:
            return np.repeat(pal, len(t), axis=1)
        x = np.clip(t, 0.0, 1.0)
        x *= np.float32(k - 1)
        i0 = np.minimum(x.astype(np.int32), k - 2)  # x ≥ 0: truncation is the floor
        w = x - i0
        step = pal[:, 1:] - pal[:, :-1]
        col = np.empty((3, len(t)), dtype=np.float32)
        for c in range(3):
            np.take(step[c], i0, out=col[c])
            col[c] *= w
            col[c] += pal[c].take(i0)
        return col

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Albedo ``(N, 3)`` float32 at object-frame ``points (N, 3)``."""
        p = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        return np.ascontiguousarray(self.eval_t(np.ascontiguousarray(p.T)).T)

    def eval_t(self, pt: np.ndarray) -> np.ndarray:
        """Albedo as rows ``(3, N)`` float32 at points given as rows ``pt (3, N)`` float32 (the renderer's layout)."""
        kind = self.kind
        q = _affine_t(pt, np.asarray(self.rotation) * self.frequency, self.offset)
        if kind == "noise":
            t = fbm_t(q, self.salt, 3)
            t -= np.float32(0.5)
            t *= np.float32(2.2)  # stretch contrast: fBm clusters around 0.5
            t += np.float32(0.5)
            col = self._mix(t)
        elif kind == "stripes":
            warp = fbm_t(q * np.float32(0.5), self.salt + 1, 2)
            warp *= np.float32(1.5)
            warp += q[0]
            warp *= np.float32(2 * math.pi)
            t = np.sin(warp)
            t *= np.float32(2.0)  # (0.5 + 0.5 sin − 0.5)·4 + 0.5
            t += np.float32(0.5)
            col = self._mix(t)
        elif kind == "checker":
            c = np.floor(q).astype(np.int64).sum(axis=0) & 1
            pal = self._palette_rows()
            col = pal[:, np.minimum(c * (pal.shape[1] - 1), pal.shape[1] - 1)]
        elif kind == "marble":
            n = fbm_t(q, self.salt + 2, 3)
            n *= np.float32(2.5)
            n += q[0] * np.float32(0.5)
            n *= np.float32(2 * math.pi)
            t = np.sin(n)
            t *= np.float32(0.5)
            t += np.float32(0.5)
            col = self._mix(t ** np.float32(0.7))
        elif kind == "dots":
            cell = np.floor(q)
            ci = cell.astype(np.int64)
            jit = np.stack([_hash3(ci[0], ci[1], ci[2], self.salt + 11 + a) for a in range(3)]).astype(np.float32)
            local = q - cell - (np.float32(0.3) + np.float32(0.4) * jit)
            rad = 0.18 + 0.14 * _hash3(ci[0], ci[1], ci[2], self.salt + 17)
            inside = np.sqrt(np.einsum("ij,ij->j", local, local)) < rad
            pal = self._palette_rows()
            pick = 1 + (_hash3(ci[0], ci[1], ci[2], self.salt + 23) * (pal.shape[1] - 1)).astype(np.int64)
            pick = np.minimum(pick, pal.shape[1] - 1)
            col = np.where(inside[None, :], pal[:, pick], pal[:, :1])
        elif kind == "cells":
            ci = np.floor(q).astype(np.int64)
            pal = self._palette_rows()
            pick = (_hash3(ci[0], ci[1], ci[2], self.salt + 29) * pal.shape[1]).astype(np.int64)
            col = pal[:, np.minimum(pick, pal.shape[1] - 1)]
        elif kind == "wood":  # rings about the pattern's y axis, warped by noise, sharp late-wood edges
            r = np.sqrt(q[0] * q[0] + q[2] * q[2])
            warp = fbm_t(q * np.float32(0.35), self.salt + 37, 2)
            warp *= np.float32(1.2)
            r += warp
            r -= np.floor(r)
            col = self._mix(r ** np.float32(3.0))
        elif kind == "lines":  # thin lines where the surface cuts the planes of a 3-D grid
            on = np.abs(q[0] - np.round(q[0])) < np.float32(0.07)
            for a in (1, 2):
                on |= np.abs(q[a] - np.round(q[a])) < np.float32(0.07)
            pal = self._palette_rows()
            col = np.where(on[None, :], pal[:, -1:], pal[:, :1])
        else:
            raise ValueError(f"unknown texture kind {kind!r}")
        if self.detail > 0:
            qd = pt * np.float32(self.detail_frequency)
            qd += (np.asarray(self.offset) * 3.1).astype(np.float32)[:, None]
            d = value_noise_t(qd, self.salt + 31)
            d *= np.float32(2.0 * self.detail)
            d += np.float32(1.0 - self.detail)
            col *= d[None, :]
        return np.clip(col, 0.0, 1.0, out=col)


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


def random_ood_texture(rng: np.random.Generator) -> SolidTexture:
    """A texture of a kept-out kind (:data:`OOD_KINDS`), random palette, scale and orientation.

    For the out-of-distribution evaluation family only: no training object is textured with it.
    """
    kind = OOD_KINDS[int(rng.integers(len(OOD_KINDS)))]
    freq = {"wood": (4, 12), "lines": (6, 14)}[kind]
    return SolidTexture(
        kind=kind,
        palette=random_palette(rng, int(rng.integers(2, 4))),
        frequency=float(rng.uniform(*freq)),
        rotation=_random_rotation(rng),
        offset=rng.uniform(-100, 100, size=3),
        detail=float(rng.uniform(0.2, 0.4)),
        detail_frequency=float(rng.uniform(40, 80)),
        salt=int(rng.integers(0, 2**31)),
    )
