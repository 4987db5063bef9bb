"""What the trainer feeds the model: data sets, per-sample seeding, global batches, loaders, seeds."""

from __future__ import annotations

import random
from typing import Any

import numpy as np
import torch

from p2v.errors import P2VError
from p2v.train.config import TrainConfig
from p2v.train.distributed import Ranks


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _epoch_seed(seed: int, epoch: int, rank: int = 0) -> int:
    """The seed of one epoch: with ``rank`` for the per-rank global RNGs, without for what all ranks share."""
    return (seed * 1_000_003 + epoch * 9_176 + rank * 7_919) % 2**31


def views_generator(seed: int, global_epoch: int) -> torch.Generator:
    """The generator of one epoch's view counts (multi-view stages), seeded alike on every rank:
    all ranks of a step must feed the same number of views."""
    return torch.Generator().manual_seed(_epoch_seed(seed, global_epoch) + 1)


def draw_views(max_views: int, weights: list[float] | None, generator: torch.Generator) -> int:
    """One step's view count: 1 for a single-view stage, else 1…``max_views``, uniformly or with
    the relative ``weights`` of 1, 2, … views (:attr:`TrainConfig.view_weights`, as many as the
    stage's ``max_views`` or more, the rest ignored)."""
    if max_views == 1:
        return 1
    if not weights:
        return int(torch.randint(1, max_views + 1, (1,), generator=generator))
    w = torch.tensor(weights[:max_views], dtype=torch.float64)
    if len(w) < max_views or bool((w < 0).any()) or float(w.sum()) <= 0:
        raise P2VError(f"view weights {list(weights)}: give {max_views} non-negative weights (1…{max_views} views), not all zero")
    return int(torch.multinomial(w, 1, generator=generator)) + 1


def _sample_seed(epoch_seed: int, index: int, stream: int = 0) -> int:
    """The seed of one sample's random draws in one epoch (``stream`` tells apart independent uses)."""
    return int(np.random.SeedSequence([epoch_seed, index, stream]).generate_state(1, np.uint64)[0] % 2**63)


def _worker_init(_: int) -> None:
    import cv2

    cv2.setNumThreads(1)  # one thread per worker, as torch does there: the cores belong to the training step
    s = torch.initial_seed() % 2**32
    np.random.seed(s)
    random.seed(s)


def to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    out = {}
    for k, v in batch.items():
        if isinstance(v, torch.Tensor):
            v = v.to(device, non_blocking=True)
        out[k] = v
    return out


def yaw_augment(batch: dict[str, Any], epoch_seed: int) -> dict[str, Any]:
    """Rotate each scene of a batch by a random yaw drawn from its epoch and dataset index.

    Drawn per sample (``batch["index"]``, from :class:`SampleSeeded`), not per batch, so a
    scene gets the same yaw whichever rank trains on it.
    """
    from lsm_fusion.augment import apply_yaw, sample_yaw

    seeds = [_sample_seed(epoch_seed, i, stream=1) for i in batch["index"].tolist()]
    yaw = torch.cat([sample_yaw(1, torch.Generator().manual_seed(s)) for s in seeds])
    K, R, t, vox = apply_yaw(batch["K"], batch["R"], batch["t"], batch["voxels"], batch["grid_translate"], batch["grid_scale"], yaw)
    return {**batch, "K": K, "R": R, "t": t, "voxels": vox, "yaw": yaw}


def make_dataset(cfg: TrainConfig, split: str, n_views: int, train: bool, augment: bool = True):
    """The R2N2 data set of a split; with ``cfg.on_bad_sample == "skip"`` its bad samples are listed in ``OUT/bad_samples.json``."""
    from pathlib import Path

    from p2v.data.augment import Preprocess
    from p2v.data.r2n2 import R2N2Dataset

    if cfg.on_bad_sample == "skip" and torch.distributed.is_available() and torch.distributed.is_initialized():
        raise P2VError("--on-bad-sample skip is for single-process runs (ranks would take unequal steps); run p2v check DATA and fix the data")

    return R2N2Dataset(
        cfg.data,
        split=split,
        n_views=n_views,
        resolution=cfg.resolution,
        split_file=cfg.split_file,
        categories=cfg.categories,
        preprocess=Preprocess(train=train and augment),
        random_views=train,
        max_objects_per_category=cfg.max_objects_per_category,
        cache_images=cfg.cache_images,
        on_bad_sample=cfg.on_bad_sample,
        max_bad_fraction=cfg.max_bad_fraction,
        bad_sample_log=Path(cfg.out) / "bad_samples.json",
    )


class SampleSeeded(torch.utils.data.Dataset):
    """A data set whose samples draw their randomness from ``(epoch seed, dataset index)``.

    The data sets draw view choice and augmentation from torch's global generator; this
    seeds it for each sample (in a forked RNG state, leaving the caller's untouched), so a
    sample is the same whichever rank or DataLoader worker loads it. Adds ``index`` (the
    dataset index, for per-sample draws after collation such as :func:`yaw_augment`).
    """

    def __init__(self, dataset, epoch_seed: int):
        self.dataset = dataset
        self.epoch_seed = int(epoch_seed)

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> dict[str, Any]:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(_sample_seed(self.epoch_seed, int(index)))
            sample = self.dataset[index]
        return {**sample, "index": torch.tensor(int(index), dtype=torch.long)}


class GlobalBatchSampler(torch.utils.data.Sampler):
    """Rank ``rank``'s share of each global batch of one (optionally shuffled) epoch.

    The order of the epoch (``torch.randperm`` seeded with ``seed``, or the identity) is cut
    into global batches of ``global_batch``; rank r yields the slice
    ``[r·b, (r+1)·b)`` of each, b = global_batch / world. The ranks' batches of a step are
    thus, together, exactly the batch one process would take with the same seed. With
    ``drop_last`` an incomplete last global batch is dropped; otherwise its slices are
    shorter (and empty ones are skipped), which suits evaluation but not training (the
    ranks' losses would average over unequal shards).
    """

    def __init__(
        self, n: int, global_batch: int, rank: int = 0, world: int = 1, shuffle: bool = True, seed: int = 0, drop_last: bool = True
    ):
        if global_batch < 1 or world < 1 or not 0 <= rank < world:
            raise P2VError(f"bad batch sampler: global batch {global_batch}, rank {rank} of {world}")
        if global_batch % world:
            raise P2VError(f"the batch size ({global_batch}, the global batch) must be a multiple of the number of processes ({world})")
        self.n, self.global_batch, self.rank, self.world = n, global_batch, rank, world
        self.shuffle, self.seed, self.drop_last = shuffle, seed, drop_last
        self.per_rank = global_batch // world

    def _global_batches(self) -> list[list[int]]:
        order = torch.randperm(self.n, generator=torch.Generator().manual_seed(self.seed)).tolist() if self.shuffle else list(range(self.n))
        batches = [order[i : i + self.global_batch] for i in range(0, self.n, self.global_batch)]
        if batches and self.drop_last and len(batches[-1]) < self.global_batch:
            batches.pop()
        return batches

    def __iter__(self):
        lo = self.rank * self.per_rank
        for batch in self._global_batches():
            mine = batch[lo : lo + self.per_rank]
            if mine:
                yield mine

    def __len__(self) -> int:
        full, rest = divmod(self.n, self.global_batch)
        return full + (0 if self.drop_last else int(rest > self.rank * self.per_rank))


def make_loader(
    dataset, batch_size: int, workers: int, shuffle: bool, seed: int, distributed: bool, drop_last: bool, ranks: Ranks | None = None
):
    """A DataLoader over :class:`GlobalBatchSampler`: ``batch_size`` is the global batch.

    Without ``distributed`` the process takes whole batches; with it, its rank's slice
    (``ranks``, default the process group's).
    """
    from torch.utils.data import DataLoader

    from p2v.data.r2n2 import collate, skip_bad_samples

    if not distributed:
        ranks = Ranks()
    elif ranks is None:
        import torch.distributed as dist

        ranks = Ranks(dist.get_rank(), dist.get_world_size())
    sampler = GlobalBatchSampler(len(dataset), batch_size, ranks.rank, ranks.world, shuffle, seed, drop_last)
    loader = DataLoader(
        dataset,
        batch_sampler=sampler,
        num_workers=workers,
        collate_fn=collate,
        generator=torch.Generator().manual_seed(seed),
        worker_init_fn=_worker_init,
        persistent_workers=False,
    )
    return skip_bad_samples(loader, dataset)  # the loader itself unless the data set skips bad samples
