"""binvox reading and writing (https://www.patrickmin.com/binvox/binvox.html).

The file is a text header followed by run-length encoded bytes::

    #binvox 1
    dim D H W
    translate tx ty tz
    scale s
    data
    <(value, count) byte pairs>

Voxels are stored in x-z-y order (y fastest). :func:`read_binvox` returns the
occupancy as ``data[x, y, z]`` (the "fixed coordinates" every reader of ShapeNetVox32
uses), with the header's placement as a :class:`~p2v.grid.GridPlacement`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from p2v.errors import P2VError
from p2v.grid import GridPlacement
from p2v.io import atomic_open


def parse_binvox(raw: bytes, path: str | os.PathLike = "<bytes>") -> tuple[np.ndarray, GridPlacement]:
    """Parse binvox bytes into ``(occupancy[x, y, z] bool, placement)``."""
    header: dict[str, list[str]] = {}
    pos = 0
    lines = 0
    magic_seen = False
    while True:
        end = raw.find(b"\n", pos)
        if end < 0 or lines > 16:
            raise P2VError("not a binvox file (header has no 'data' line)", path)
        try:
            line = raw[pos:end].decode("ascii").strip()
        except UnicodeDecodeError:
            raise P2VError("not a binvox file (binary bytes in the header)", path) from None
        pos = end + 1
        lines += 1
        if not magic_seen:
            if not line.startswith("#binvox"):
                raise P2VError("not a binvox file (missing '#binvox' magic)", path)
            magic_seen = True
            continue
        if line == "data":
            break
        if not line:
            continue
        key, *vals = line.split()
        header[key] = vals
    try:
        dims = [int(v) for v in header["dim"]]
        translate = tuple(float(v) for v in header.get("translate", ["0", "0", "0"]))
        scale = float(header.get("scale", ["1"])[0])
    except (KeyError, ValueError, IndexError):
        raise P2VError("malformed binvox header (dim/translate/scale)", path) from None
    if len(dims) != 3 or len(translate) != 3:
        raise P2VError(f"malformed binvox header: dim {header.get('dim')} translate {header.get('translate')}", path)
    if dims[0] != dims[1] or dims[1] != dims[2] or not 1 <= dims[0] <= 1024:
        raise P2VError(f"binvox grid must be cubic with 1..1024 voxels a side, got dim {dims}", path)
    if not all(np.isfinite(translate)) or not np.isfinite(scale) or scale <= 0:
        raise P2VError(f"binvox placement must be finite with scale > 0, got translate {translate} scale {scale}", path)
    n = dims[0] ** 3
    body = np.frombuffer(raw, dtype=np.uint8, offset=pos)
    if body.size % 2:
        raise P2VError("binvox data is truncated (odd number of run-length bytes)", path)
    values, counts = body[0::2], body[1::2].astype(np.int64)
    if counts.sum() != n:
        raise P2VError(f"binvox data holds {int(counts.sum())} voxels, header says {dims[0]}^3 = {n}", path)
    if values.size and values.max() > 1:
        raise P2VError("binvox data has run values other than 0 and 1", path)
    flat = np.repeat(values.astype(bool), counts)
    # Stored order is x-z-y with y fastest: reshape to [x, z, y], then swap to [x, y, z].
    occ = flat.reshape(dims[0], dims[0], dims[0]).transpose(0, 2, 1)
    return np.ascontiguousarray(occ), GridPlacement(dims[0], translate, scale)


def read_binvox(path: str | os.PathLike) -> tuple[np.ndarray, GridPlacement]:
    """Read a ``.binvox`` file: ``(occupancy[x, y, z] bool, placement)``."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise P2VError("voxel file not found", path) from None
    except OSError as e:
        raise P2VError(f"cannot read voxel file ({e.strerror})", path) from None
    return parse_binvox(raw, path)


def encode_binvox(occupancy: np.ndarray, placement: GridPlacement | None = None) -> bytes:
    """Encode ``occupancy[x, y, z]`` (cubic, bool-like) as binvox bytes."""
    occ = np.asarray(occupancy).astype(bool)
    if occ.ndim != 3 or len(set(occ.shape)) != 1:
        raise ValueError(f"occupancy must be a cubic 3-D array, got shape {occ.shape}")
    r = occ.shape[0]
    placement = placement or GridPlacement(r)
    if placement.resolution != r:
        raise ValueError(f"placement resolution {placement.resolution} != grid size {r}")
    flat = occ.transpose(0, 2, 1).reshape(-1).astype(np.uint8)
    # Run-length encode with runs of at most 255.
    change = np.flatnonzero(np.diff(flat)) + 1
    starts = np.concatenate([[0], change])
    lengths = np.diff(np.concatenate([starts, [flat.size]]))
    vals = flat[starts]
    reps = (lengths + 254) // 255
    run_vals = np.repeat(vals, reps)
    run_lens = np.full(run_vals.size, 255, dtype=np.int64)
    last = np.cumsum(reps) - 1
    run_lens[last] = lengths - 255 * (reps - 1)
    body = np.empty(run_vals.size * 2, dtype=np.uint8)
    body[0::2] = run_vals
    body[1::2] = run_lens
    tx, ty, tz = placement.translate
    header = (
        f"#binvox 1\ndim {r} {r} {r}\ntranslate {tx!r} {ty!r} {tz!r}\nscale {placement.scale!r}\ndata\n"
    ).encode("ascii")
    return header + body.tobytes()


def write_binvox(path: str | os.PathLike, occupancy: np.ndarray, placement: GridPlacement | None = None) -> None:
    """Write ``occupancy[x, y, z]`` to ``path`` atomically."""
    data = encode_binvox(occupancy, placement)
    with atomic_open(path, "wb") as f:
        f.write(data)
