"""The stage-2 cache: frozen encoder/decoder outputs computed once, so stage 2 costs the fusion.

In the paper's second stage with the author's freezing, encoder and decoder do not change:
each augmented view maps to the same context grid (the decoder's last features + the coarse
volume, (9, R, R, R) for Pix2Vox++/F) in every epoch. :func:`build_cache` runs them once over
``draws`` augmented views per training object (views and augmentation drawn as the uncached
loader draws them, from ``(seed, dataset index)``) and stores the grids in a memory-mapped
``.npy`` file; :class:`CachedViews` then serves samples of 1…V of those draws per object, and
the step runs only :meth:`Pix2VoxPP.fuse_and_refine` and its backward.

The cache is keyed by the data set's hash, the frozen weights, the draws and the seed: a
resumed run reuses it, a different stage 1 rebuilds it. With ``shuffle=False`` a sample takes
its first V draws, which are the V views the uncached loader would give in the epoch whose
seed built the cache (``tests/test_train.py`` checks that the two losses agree).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from p2v.errors import P2VError

CACHE_DTYPES = {"float16": np.float16, "float32": np.float32}


def frozen_hash(model: nn.Module) -> str:
    """sha256 over the encoder's and decoder's state (what the cache depends on)."""
    h = hashlib.sha256()
    for part in ("encoder", "decoder"):
        for k, v in getattr(model, part).state_dict().items():
            h.update(k.encode())
            h.update(v.detach().cpu().contiguous().float().numpy().tobytes())
    return h.hexdigest()


def build_cache(
    model: nn.Module,
    dataset,
    folder: Path,
    draws: int,
    seed: int,
    device: torch.device,
    use_bf16: bool,
    dtype: str = "float16",
    batch_size: int = 16,
    workers: int = 2,
    progress: bool = True,
    data_hash: str = "",
) -> CachedViews:
    """Decode ``draws`` augmented views of every object of ``dataset`` (which yields ``draws`` views per sample).

    Reuses ``folder`` when its key matches; writes through a temporary file, then renames.
    """
    from tqdm import tqdm

    from p2v.io import atomic_path, write_json
    from p2v.train.data import SampleSeeded, make_loader, to_device
    from p2v.train.precision import autocast

    if dtype not in CACHE_DTYPES:
        raise P2VError(f"unknown cache dtype {dtype!r} (choose from {', '.join(CACHE_DTYPES)})")
    if dataset.n_views != draws:
        raise ValueError(f"the cache's data set must yield {draws} views per sample, it yields {dataset.n_views}")
    key = {"data": data_hash, "frozen": frozen_hash(model), "draws": draws, "seed": seed, "dtype": dtype, "objects": len(dataset)}
    folder = Path(folder)
    grids, meta_path = folder / "contexts.npy", folder / "cache.json"
    if meta_path.is_file() and grids.is_file():
        try:
            if json.loads(meta_path.read_text()).get("key") == key:
                return CachedViews(folder)
        except (OSError, ValueError):
            pass
    folder.mkdir(parents=True, exist_ok=True)
    r = dataset.resolution
    was_training = model.training
    model.eval()
    loader = make_loader(SampleSeeded(dataset, seed), batch_size, workers, False, 0, False, False)
    voxels = np.zeros((len(dataset), r, r, r), np.uint8)
    with atomic_path(grids) as tmp:
        out = None
        row = 0
        with torch.inference_mode():
            for batch in tqdm(loader, desc="stage-2 cache", disable=not progress, leave=False):
                batch = to_device(batch, device)
                b, v = batch["images"].shape[:2]
                with autocast(device, use_bf16):
                    _, context = model.encode_decode(batch["images"].flatten(0, 1))
                ctx = context.float().unflatten(0, (b, v)).cpu().numpy()
                if out is None:
                    out = np.lib.format.open_memmap(tmp, mode="w+", dtype=CACHE_DTYPES[dtype], shape=(len(dataset), draws, *ctx.shape[2:]))
                out[row : row + b] = ctx
                voxels[row : row + b] = batch["voxels"].cpu().numpy().astype(np.uint8)
                row += b
        if out is not None:
            out.flush()
            del out
        if row != len(dataset):  # samples dropped by --on-bad-sample skip: the rows would not line up
            raise P2VError(
                f"{len(dataset) - row} bad samples were skipped while building the stage-2 cache; they are listed in the run's"
                " bad_samples.json and left out from now on: run the same command again to resume"
            )
    np.save(folder / "voxels.npy", voxels)
    write_json(meta_path, {"key": key, "shape": [len(dataset), draws], "resolution": r})
    model.train(was_training)
    return CachedViews(folder)


class CachedViews(torch.utils.data.Dataset):
    """Samples of ``n_views`` cached draws per object: ``context`` (V, C, R, R, R) float32, ``voxels``.

    As the uncached loader, a sample holds the stage's ``max_views`` and a step takes its
    first 1…V. The draws are a random subset (``shuffle``) from torch's generator, which
    :class:`p2v.train.SampleSeeded` seeds per sample and epoch, or the first ``n_views``.
    """

    def __init__(self, folder: str | Path, n_views: int = 1, shuffle: bool = True):
        self.folder = Path(folder)
        meta = json.loads((self.folder / "cache.json").read_text())
        self.n_objects, self.draws = meta["shape"]
        self.resolution = meta["resolution"]
        if not 1 <= n_views <= self.draws:
            raise P2VError(f"the stage-2 cache holds {self.draws} draws per object; the stage takes {n_views} views")
        self.n_views = n_views
        self.shuffle = shuffle
        self._grids: np.ndarray | None = None  # opened lazily: a memmap per process (workers too)
        self._voxels = np.load(self.folder / "voxels.npy", mmap_mode="r")

    def __len__(self) -> int:
        return self.n_objects

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_grids": None}

    def __getitem__(self, index: int) -> dict[str, Any]:
        if self._grids is None:
            self._grids = np.load(self.folder / "contexts.npy", mmap_mode="r")
        if self.shuffle:
            pick = torch.randperm(self.draws)[: self.n_views].sort().values.numpy()
        else:
            pick = np.arange(self.n_views)
        ctx = torch.from_numpy(np.ascontiguousarray(self._grids[index, pick], dtype=np.float32))
        return {"context": ctx, "voxels": torch.from_numpy(self._voxels[index].astype(np.float32))}
