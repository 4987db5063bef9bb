"""ShapeNet as 3D-R2N2 distributes it (FACTS §1), laid out as users have it on disk::

    ROOT/
      split.json                       # or --split FILE, e.g. the official ShapeNet.json
      ShapeNetRendering/<synset>/<model>/rendering/00.png … 23.png   (137², RGBA)
                                               renderings.txt
                                               rendering_metadata.txt
      ShapeNetRenderingHR/…            # optional, same layout (hr=True)
      ShapeNetVox32/<synset>/<model>/model.binvox                   (also Vox64/128/256)

The split file is a JSON list of ``{"taxonomy_id", "taxonomy_name", "train", "val", "test"}``.
:class:`R2N2Dataset` yields one dict per *model* with its views, voxels and the cameras of
the preprocessed views (:func:`calib.cameras.r2n2_cameras`, then the crop/resize/flip of
:mod:`p2v.data.augment`), so both routes read the same samples.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import warnings
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from calib.cameras import Cameras, r2n2_cameras
from p2v.data.augment import Preprocess, preprocess_masks, preprocess_views
from p2v.data.binvox import read_binvox
from p2v.data.images import load_image
from p2v.errors import P2VError

SPLITS = ("train", "val", "test")
RESOLUTIONS = (32, 64, 128, 256)
SPLIT_FILE_NAMES = ("split.json", "ShapeNet.json")
METADATA_COLUMNS = "azimuth elevation in_plane distance_ratio fov"
BAD_SAMPLE_POLICIES = ("error", "skip")
BAD_SAMPLE = "bad_sample"  # the key of a sample that could not be read (on_bad_sample="skip")
# A folder name and nothing more: no separators, no drive letters, not '.' or '..'.
_ID_RE = re.compile(r"^[A-Za-z0-9_\-][A-Za-z0-9_.\-]*$")


# ---------------------------------------------------------------- format readers


def read_split(path: str | os.PathLike) -> list[dict]:
    """Read a split file: a JSON list of ``{taxonomy_id, taxonomy_name, train, val, test}``.

    Returns the entries with ``taxonomy_id`` (str), ``taxonomy_name`` (str, the id if absent)
    and each of ``train``/``val``/``test`` as a list of str (empty if absent), plus
    ``baseline`` (``{"1-view": float, …}``) where the file has one (the official file does;
    ``p2v render`` writes none, and older versions wrote ``{}``: both are accepted).

    Raises:
        P2VError: unreadable JSON (with its line), wrong structure (with the entry's index),
        or ids that are not plain folder names (they would escape the data root).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise P2VError("split file not found", path) from None
    except (OSError, UnicodeDecodeError) as e:
        raise P2VError(f"cannot read split file ({e})", path) from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise P2VError(f"split file is not valid JSON (line {e.lineno}: {e.msg})", path) from None
    if not isinstance(data, list):
        raise P2VError("split file must be a JSON list of {taxonomy_id, taxonomy_name, train, val, test}", path)
    out = []
    for i, entry in enumerate(data):
        if not isinstance(entry, dict) or not isinstance(entry.get("taxonomy_id"), str):
            raise P2VError(f"split entry {i} has no string 'taxonomy_id'", path)
        tid = entry["taxonomy_id"]
        _check_id(tid, f"split entry {i}: taxonomy_id", path)
        item = {"taxonomy_id": tid, "taxonomy_name": str(entry.get("taxonomy_name", tid))}
        for split in SPLITS:
            ids = entry.get(split, [])
            if not isinstance(ids, list) or not all(isinstance(m, str) for m in ids):
                raise P2VError(f"split entry {i} ({tid}): '{split}' must be a list of model id strings", path)
            for m in ids:
                _check_id(m, f"split entry {i} ({tid}) '{split}': model id", path)
            item[split] = list(ids)
        if "baseline" in entry:
            item["baseline"] = _read_baseline(entry["baseline"], f"split entry {i} ({tid})", path)
        out.append(item)
    return out


def _read_baseline(value: Any, where: str, path: Path) -> dict[str, float]:
    """The optional ``baseline`` of a split entry: ``{"1-view": IoU, …}`` as the official ShapeNet.json
    has it, or ``{}`` (written by earlier versions of ``p2v render``); kept for reference, unused."""
    if not isinstance(value, dict) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value.values()):
        raise P2VError(f"{where}: 'baseline' must map names such as '1-view' to numbers", path)
    return {str(k): float(v) for k, v in value.items()}


def _check_id(value: str, what: str, path: Path) -> None:
    if not _ID_RE.match(value) or value in (".", ".."):
        raise P2VError(f"{what} {value!r} is not a plain folder name (path separators, '..' and absolute paths would escape the data root)", path)


def read_metadata(path: str | os.PathLike) -> np.ndarray:
    """Read ``rendering_metadata.txt``: ``(V, 5)`` float64 rows of azimuth, elevation,
    in-plane rotation (degrees), distance ratio, fov (degrees; unused by the renderer).

    Raises:
        P2VError: missing file, no rows, a line with other than 5 numbers, a value that is not
        a finite number, or a distance ratio <= 0, naming the file and the line number.
    """
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except FileNotFoundError:
        raise P2VError("rendering metadata not found", path) from None
    except OSError as e:
        raise P2VError(f"cannot read rendering metadata ({e.strerror})", path) from None
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise P2VError("rendering metadata is empty (expected one line per view)", path)
    rows = []
    for n, line in enumerate(lines, start=1):
        parts = line.split()
        if len(parts) != 5:
            raise P2VError(f"line {n}: expected 5 numbers ({METADATA_COLUMNS}), got {len(parts)}: {line.strip()[:60]!r}", path)
        try:
            row = [float(p) for p in parts]
        except ValueError:
            raise P2VError(f"line {n}: not a number in {line.strip()[:60]!r}", path) from None
        if not all(math.isfinite(v) for v in row):
            raise P2VError(f"line {n}: non-finite value in {line.strip()[:60]!r}", path)
        if row[3] <= 0:
            raise P2VError(f"line {n}: distance ratio must be > 0, got {row[3]}", path)
        rows.append(row)
    return np.asarray(rows, dtype=np.float64)


def read_renderings_list(path: str | os.PathLike) -> list[str]:
    """Read ``renderings.txt``: the view image names, one a line (e.g. ``00.png``)."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except FileNotFoundError:
        raise P2VError("renderings list not found", path) from None
    except OSError as e:
        raise P2VError(f"cannot read renderings list ({e.strerror})", path) from None
    names = [s.strip() for s in lines if s.strip()]
    if not names:
        raise P2VError("renderings list is empty", path)
    for n, name in enumerate(names, start=1):
        if "/" in name or "\\" in name or name in (".", ".."):
            raise P2VError(f"line {n}: {name!r} is not a file name in the rendering folder", path)
    return names


def read_r2n2_png(path: str | os.PathLike) -> np.ndarray:
    """Decode one rendering to ``(H, W, 4)`` uint8 RGBA, fast.

    OpenCV's ``imdecode`` was ~30 % faster than Pillow on 137² RGBA PNGs here (7.3k vs 5.6k
    views/s, one core). Anything that is not plain 8-bit BGRA (or fails to decode) goes
    through :func:`p2v.data.images.load_image`, which converts or raises a P2VError.
    """
    try:
        raw = np.fromfile(path, dtype=np.uint8)
    except FileNotFoundError:
        raise P2VError("rendering not found", path) from None
    except OSError as e:
        raise P2VError(f"cannot read rendering ({e.strerror})", path) from None
    img = cv2.imdecode(raw, cv2.IMREAD_UNCHANGED) if raw.size else None
    if img is None or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 4:
        return load_image(path, apply_exif=False)
    return cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)


# ---------------------------------------------------------------- data set


@dataclass(frozen=True)
class R2N2Model:
    taxonomy_id: str
    taxonomy_name: str
    model_id: str


class _ViewCache:
    """LRU of decoded views keyed by (model index, view name), bounded in bytes.

    Each DataLoader worker process holds its own copy; size it per worker.
    """

    def __init__(self, max_bytes: int):
        self.max_bytes = max_bytes
        self.bytes = 0
        self.items: OrderedDict[tuple[int, str], np.ndarray] = OrderedDict()
        self.hits = self.misses = 0

    def get(self, key: tuple[int, str]) -> np.ndarray | None:
        a = self.items.get(key)
        if a is None:
            self.misses += 1
            return None
        self.items.move_to_end(key)
        self.hits += 1
        return a

    def put(self, key: tuple[int, str], a: np.ndarray) -> None:
        if a.nbytes > self.max_bytes:
            return
        self.items[key] = a
        self.bytes += a.nbytes
        while self.bytes > self.max_bytes:
            _, old = self.items.popitem(last=False)
            self.bytes -= old.nbytes


def _load_split_entries(root: Path, split_file: str | os.PathLike | None) -> tuple[list[dict], Path]:
    if split_file is not None:
        return read_split(split_file), Path(split_file)
    for name in SPLIT_FILE_NAMES:
        if (root / name).is_file():
            return read_split(root / name), root / name
    raise P2VError(f"no split file: expected {' or '.join(SPLIT_FILE_NAMES)} in the data root, or pass one (--split FILE)", root)


def _select_models(
    entries: list[dict], split: str, categories: Iterable[str] | None, max_objects_per_category: int | None, split_path: Path
) -> list[R2N2Model]:
    if split not in SPLITS:
        raise P2VError(f"unknown split {split!r} (expected one of {', '.join(SPLITS)})", split_path)
    if categories is not None:
        wanted = {c.lower() for c in categories}
        known = {e["taxonomy_id"].lower() for e in entries} | {e["taxonomy_name"].lower() for e in entries}
        unknown = sorted(wanted - known)
        if unknown:
            names = ", ".join(f"{e['taxonomy_id']} ({e['taxonomy_name']})" for e in entries)
            raise P2VError(f"unknown categories {unknown}; the split lists {names}", split_path)
        entries = [e for e in entries if e["taxonomy_id"].lower() in wanted or e["taxonomy_name"].lower() in wanted]
    models = []
    for e in entries:
        ids = e[split] if max_objects_per_category is None else e[split][:max_objects_per_category]
        models.extend(R2N2Model(e["taxonomy_id"], e["taxonomy_name"], m) for m in ids)
    return models


class R2N2Dataset(Dataset):
    """ShapeNet renderings and voxels of one split, one sample per model.

    Args:
        root: the data root (see the module docstring).
        split: ``"train"``, ``"val"`` or ``"test"``.
        n_views: views per sample.
        resolution: voxel resolution, read from ``ShapeNetVox{resolution}``.
        split_file: the split JSON (default ``ROOT/split.json``, then ``ROOT/ShapeNet.json``).
        categories: taxonomy ids or names to keep (default all).
        preprocess: image preprocessing (default: the official one, ``train`` when
            ``split == "train"``).
        random_views: random ``n_views`` of a model's views (default in training), else the
            first ``n_views`` (default otherwise; the official test protocol).
        hr: read ``ShapeNetRenderingHR`` instead of ``ShapeNetRendering``.
        max_objects_per_category: keep the first N models of each category.
        strict: raise on models listed in the split but missing on disk (default: skip them
            with one warning).
        cache_images: keep decoded uint8 views in memory (LRU, ``cache_max_bytes`` per process).
        on_bad_sample: ``"error"`` (default): a file that cannot be read raises its P2VError;
            ``"skip"``: the sample is yielded as ``{BAD_SAMPLE: {sample, file, error}}``, which
            :func:`collate` drops and :func:`skip_bad_samples` records in :attr:`bad_samples`.
        max_bad_fraction: with ``"skip"``, stop (P2VError) once more than this fraction of the
            split's samples is bad.
        bad_sample_log: with ``"skip"``, a JSON file that keeps the list (see :class:`BadSampleLog`);
            samples it already lists are left out from the start.

    A sample is a dict: ``images`` (V, 3, 224, 224) float32, ``voxels`` (R, R, R) float32
    ``[x, y, z]``, ``taxonomy_id`` / ``model_id`` str, ``view_ids`` (V,) long, the cameras of
    the preprocessed views ``K`` (V, 3, 3), ``R`` (V, 3, 3), ``t`` (V, 3), ``image_size``
    (V, 2) as (width, height), and the binvox placement ``grid_translate`` (3,),
    ``grid_scale`` ().
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "train",
        n_views: int = 1,
        resolution: int = 32,
        split_file: str | os.PathLike | None = None,
        categories: Iterable[str] | None = None,
        preprocess: Preprocess | None = None,
        random_views: bool | None = None,
        hr: bool = False,
        max_objects_per_category: int | None = None,
        strict: bool = False,
        cache_images: bool = False,
        cache_max_bytes: int = 4 << 30,
        on_bad_sample: str = "error",
        max_bad_fraction: float = 0.01,
        bad_sample_log: str | os.PathLike | None = None,
    ):
        self.root = Path(root)
        if not self.root.is_dir():
            raise P2VError("data root not found (expected a folder holding ShapeNetRendering/ and ShapeNetVox32/)", self.root)
        if resolution not in RESOLUTIONS:
            raise P2VError(f"voxel resolution must be one of {RESOLUTIONS}, got {resolution}")
        if n_views < 1:
            raise P2VError(f"n_views must be >= 1, got {n_views}")
        self.split = split
        self.n_views = int(n_views)
        self.resolution = int(resolution)
        self.preprocess = preprocess if preprocess is not None else Preprocess(train=split == "train")
        self.random_views = (split == "train") if random_views is None else bool(random_views)
        self.rendering_root = self.root / ("ShapeNetRenderingHR" if hr else "ShapeNetRendering")
        self.voxel_root = self.root / f"ShapeNetVox{resolution}"
        for d in (self.rendering_root, self.voxel_root):
            if not d.is_dir():
                raise P2VError(f"missing folder {d.name}/ in the data root", self.root)
        entries, self.split_path = _load_split_entries(self.root, split_file)
        listed = _select_models(entries, split, categories, max_objects_per_category, self.split_path)
        self.models, missing = [], []
        for m in listed:
            why = self._missing(m)
            (missing if why else self.models).append((m, why) if why else m)
        if missing:
            first = ", ".join(f"{m.taxonomy_id}/{m.model_id} ({why})" for m, why in missing[:3])
            msg = f"{len(missing)} of {len(listed)} models of split '{split}' in {self.split_path.name} are missing on disk, e.g. {first}"
            if strict:
                raise P2VError(msg, self.root)
            warnings.warn(f"{self.root}: {msg}; skipped", stacklevel=2)
        if on_bad_sample not in BAD_SAMPLE_POLICIES:
            raise P2VError(f"unknown bad-sample policy {on_bad_sample!r} (choose from {', '.join(BAD_SAMPLE_POLICIES)})")
        self.on_bad_sample = on_bad_sample
        self._hashed_models = list(self.models)  # what the data is, whatever was found broken in it
        self.bad_samples: BadSampleLog | None = None
        if on_bad_sample == "skip":
            self.bad_samples = BadSampleLog(split, len(self.models), max_bad_fraction, bad_sample_log)
            known = self.bad_samples.known()
            self.models = [m for m in self.models if f"{m.taxonomy_id}/{m.model_id}" not in known]
        if not self.models:
            raise P2VError(f"no models to load for split '{split}' (split file {self.split_path})", self.root)
        self._meta: dict[int, tuple[list[str], np.ndarray]] = {}
        self.cache = _ViewCache(cache_max_bytes) if cache_images else None

    # -- paths

    def rendering_dir(self, index: int) -> Path:
        m = self.models[index]
        return self.rendering_root / m.taxonomy_id / m.model_id / "rendering"

    def voxel_path(self, index: int) -> Path:
        m = self.models[index]
        return self.voxel_root / m.taxonomy_id / m.model_id / "model.binvox"

    def _missing(self, m: R2N2Model) -> str | None:
        rdir = self.rendering_root / m.taxonomy_id / m.model_id / "rendering"
        if not (rdir / "rendering_metadata.txt").is_file():
            return f"no {rdir.relative_to(self.root)}/rendering_metadata.txt"
        vox = self.voxel_root / m.taxonomy_id / m.model_id / "model.binvox"
        if not vox.is_file():
            return f"no {vox.relative_to(self.root)}"
        return None

    # -- reading

    def views_of(self, index: int) -> tuple[list[str], np.ndarray]:
        """The view file names and their metadata rows ``(N, 5)`` of a model (cached)."""
        got = self._meta.get(index)
        if got is None:
            rdir = self.rendering_dir(index)
            meta = read_metadata(rdir / "rendering_metadata.txt")
            listing = rdir / "renderings.txt"
            names = read_renderings_list(listing) if listing.is_file() else [f"{i:02d}.png" for i in range(len(meta))]
            if len(meta) < len(names):
                raise P2VError(f"has {len(meta)} lines but renderings.txt lists {len(names)} views", rdir / "rendering_metadata.txt")
            got = (names, meta[: len(names)])
            self._meta[index] = got
        return got

    def load_views(self, index: int, view_ids: np.ndarray) -> np.ndarray:
        """Decoded RGBA uint8 views ``(V, H, W, 4)`` of a model."""
        names, _ = self.views_of(index)
        rdir = self.rendering_dir(index)
        out = []
        for v in view_ids:
            name = names[int(v)]
            a = self.cache.get((index, name)) if self.cache is not None else None
            if a is None:
                a = read_r2n2_png(rdir / name)
                if self.cache is not None:
                    self.cache.put((index, name), a)
            if out and a.shape != out[0].shape:
                raise P2VError(f"view is {a.shape[1]}x{a.shape[0]} pixels, other views are {out[0].shape[1]}x{out[0].shape[0]}", rdir / name)
            out.append(a)
        return np.stack(out)

    def choose_views(self, n_available: int, rng: np.random.Generator) -> np.ndarray:
        if self.n_views > n_available:
            raise P2VError(f"asked for {self.n_views} views but a model has only {n_available}")
        if self.random_views:
            # Random views in random order, as random.sample in the official loader.
            return rng.choice(n_available, self.n_views, replace=False)
        return np.arange(self.n_views)

    def __len__(self) -> int:
        return len(self.models)

    def __getitem__(self, index: int) -> dict[str, Any]:
        if self.on_bad_sample == "error":
            return self._sample(index)
        try:
            return self._sample(index)
        except P2VError as e:
            m = self.models[index]
            return {BAD_SAMPLE: {"sample": f"{m.taxonomy_id}/{m.model_id}", "file": e.path, "error": str(e)}}

    def _sample(self, index: int) -> dict[str, Any]:
        m = self.models[index]
        # Seeded from torch's generator, which DataLoader seeds per worker: reproducible
        # under torch.manual_seed, different in each worker.
        rng = np.random.default_rng(int(torch.randint(0, 2**62, (1,)).item()))
        names, meta = self.views_of(index)
        view_ids = self.choose_views(len(names), rng)
        views = self.load_views(index, view_ids)
        h, w = views.shape[1:3]
        images, geometry = preprocess_views(views, self.preprocess, rng=rng)
        masks = preprocess_masks(views, geometry)
        cams = geometry.apply(r2n2_cameras(meta[view_ids], w, h))
        occ, placement = read_binvox(self.voxel_path(index))
        if occ.shape[0] != self.resolution:
            raise P2VError(f"voxel grid is {occ.shape[0]}^3, expected {self.resolution}^3", self.voxel_path(index))
        return {
            "images": images,
            "masks": masks,
            "voxels": torch.from_numpy(occ.astype(np.float32)),
            "taxonomy_id": m.taxonomy_id,
            "model_id": m.model_id,
            "view_ids": torch.as_tensor(view_ids, dtype=torch.long),
            "K": cams.K,
            "R": cams.R,
            "t": cams.t,
            "image_size": cams.size,
            "grid_translate": torch.tensor(placement.translate, dtype=torch.float32),
            "grid_scale": torch.tensor(placement.scale, dtype=torch.float32),
        }

    def hash(self) -> str:
        """:func:`dataset_hash` of this data set's models."""
        return _hash_models(self.root, self.split, self.split_path, self._hashed_models, self.rendering_root, self.voxel_root)


# ---------------------------------------------------------------- helpers


def collate(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack a list of samples: tensors along a new batch dimension, everything else into lists.

    Samples that could not be read (``on_bad_sample="skip"``) are left out; their records go
    to ``out[BAD_SAMPLE]`` (a batch of only bad samples has nothing else).
    """
    if not samples:
        raise ValueError("collate needs at least one sample")
    bad = [s[BAD_SAMPLE] for s in samples if BAD_SAMPLE in s]
    good = [s for s in samples if BAD_SAMPLE not in s]
    out: dict[str, Any] = {}
    for key in good[0] if good else ():
        vals = [s[key] for s in good]
        out[key] = torch.stack(vals) if isinstance(vals[0], torch.Tensor) else vals
    if bad:
        out[BAD_SAMPLE] = bad
    return out


class BadSampleLog:
    """The samples of one split dropped under ``on_bad_sample="skip"``: counted, listed, bounded.

    DataLoader workers only mark a sample as bad; the main process records it here
    (:func:`skip_bad_samples`), prints one warning line per sample, and raises
    :class:`P2VError` once more than ``max_fraction`` of the split's ``total`` samples is bad.
    With a ``path`` the list lives in that JSON file (``{split: {"total", "samples": {id:
    {file, error}}}}``, rewritten atomically at each new entry): every data set of a run (each
    stage, a resume) reads it, leaves those samples out from the start, and adds to it.
    """

    def __init__(self, split: str, total: int, max_fraction: float = 0.01, path: str | os.PathLike | None = None):
        if not 0 <= max_fraction <= 1:
            raise P2VError(f"the fraction of bad samples to tolerate must be in [0, 1], got {max_fraction}")
        self.split, self.total, self.max_fraction = split, int(total), float(max_fraction)
        self.path = None if path is None else Path(path)
        self.entries: dict[str, dict[str, Any]] = {}
        if self.path is not None and self.path.is_file():
            try:
                self.entries = dict(json.loads(self.path.read_text()).get(split, {}).get("samples", {}))
            except (OSError, ValueError, AttributeError) as e:
                raise P2VError(f"cannot read the list of bad samples ({e}); delete it to start the list afresh", self.path) from None

    def known(self) -> set[str]:
        """Ids (``taxonomy/model``) of the samples already found bad."""
        return set(self.entries)

    def record(self, bad: list[dict[str, Any]]) -> None:
        """Add the bad samples of one batch; raise P2VError when there are too many."""
        import sys

        new = [b for b in bad if b["sample"] not in self.entries]
        for b in new:
            self.entries[b["sample"]] = {"file": b.get("file"), "error": b.get("error")}
            print(f"warning: skipped bad sample {b['sample']} ({len(self.entries)} of {self.total} {self.split} samples so far): {b.get('error')}", file=sys.stderr)
        if new and self.path is not None:
            from p2v.io import write_json

            try:
                book = json.loads(self.path.read_text()) if self.path.is_file() else {}
            except (OSError, ValueError):
                book = {}
            book[self.split] = {"total": self.total, "samples": self.entries}
            write_json(self.path, book)
        if len(self.entries) > self.max_fraction * self.total:
            where = f" (listed in {self.path})" if self.path is not None else ""
            first = next(iter(self.entries.values()))
            raise P2VError(
                f"{len(self.entries)} of {self.total} {self.split} samples are bad, more than the {self.max_fraction:.1%} that --on-bad-sample skip"
                f" tolerates{where}; the first: {first['error']} (p2v check DATA lists every broken file)"
            )

    def summary(self) -> dict[str, Any]:
        """What ``eval.json`` records: the policy, the count, and every bad sample's file and error."""
        return {
            "policy": "skip",
            "split": self.split,
            "bad": len(self.entries),
            "of": self.total,
            "max_fraction": self.max_fraction,
            "samples": [{"sample": k, **v} for k, v in self.entries.items()],
        }


class _SkipBadSamples:
    """A DataLoader that records and drops bad samples (see :func:`skip_bad_samples`)."""

    def __init__(self, loader, log: BadSampleLog):
        self.loader, self.log = loader, log

    def __len__(self) -> int:
        return len(self.loader)

    def __iter__(self):
        for batch in self.loader:
            bad = batch.pop(BAD_SAMPLE, None)
            if bad:
                self.log.record(bad)
            if batch:
                yield batch


def skip_bad_samples(loader, dataset):
    """``loader`` as it is, or, when ``dataset`` (or the data set it wraps: ``.dataset``) skips bad
    samples, an iterable of its batches with the bad samples recorded in its
    :class:`BadSampleLog` and batches of only bad samples left out."""
    base = dataset
    while getattr(base, "bad_samples", None) is None and hasattr(base, "dataset"):
        base = base.dataset
    log = getattr(base, "bad_samples", None)
    return loader if log is None else _SkipBadSamples(loader, log)


def cameras(sample: dict[str, Any]) -> Cameras:
    """The cameras of a sample or batch (``K``, ``R``, ``t``, ``image_size``) as :class:`Cameras`."""
    if "K" not in sample:
        raise P2VError("this sample has no cameras (an uncalibrated source such as Pix3D or an image folder without cameras.json)")
    return Cameras(sample["K"], sample["R"], sample["t"], sample["image_size"])


def _hash_models(root: Path, split: str, split_path: Path, models: list[R2N2Model], rendering_root: Path, voxel_root: Path) -> str:
    from tqdm import tqdm

    h = hashlib.sha256()
    h.update(json.dumps({"split": split, "models": [[m.taxonomy_id, m.model_id] for m in models]}).encode())
    for m in tqdm(models, desc="hashing data set", unit="model", disable=len(models) < 2000, leave=False):
        for d in (rendering_root / m.taxonomy_id / m.model_id / "rendering", voxel_root / m.taxonomy_id / m.model_id):
            try:
                entries = sorted((e.name, e.stat().st_size) for e in os.scandir(d) if e.is_file())
            except OSError:
                entries = []
            h.update(f"{d.relative_to(root).as_posix()}:{entries}".encode())
    return h.hexdigest()


def dataset_hash(
    root: str | os.PathLike,
    split: str = "train",
    split_file: str | os.PathLike | None = None,
    resolution: int = 32,
    categories: Iterable[str] | None = None,
    hr: bool = False,
) -> str:
    """SHA-256 (hex) of a split's model list and of the names and sizes of its files.

    Cheap (no file is read, only listed), so a checkpoint can record which data it saw and
    a later run can tell whether the data changed.
    """
    root = Path(root)
    entries, split_path = _load_split_entries(root, split_file)
    models = _select_models(entries, split, categories, None, split_path)
    return _hash_models(root, split, split_path, models, root / ("ShapeNetRenderingHR" if hr else "ShapeNetRendering"), root / f"ShapeNetVox{resolution}")
