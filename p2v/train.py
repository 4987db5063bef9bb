"""One trainer for both routes.

The schedule is the paper's two stages (Implementation Details), written as data:

1. ``single-view``: every network except the fusion, trained on one view per sample
   (Pix2Vox++: encoder, decoder, refiner; the fusion is bypassed, so fused = coarse).
2. ``multi-view``: 1…k random views per batch with the fusion on. As the author prescribes
   for the official code, ``freeze_encoder_decoder`` keeps the stage-1 encoder/decoder fixed
   (their BatchNorm statistics too) and trains the fusion and refiner only.

Adam (β = 0.9, 0.999), lr 1e-3 halved at a milestone in each stage, BCE loss. The
calibrated route uses the same loop with ``stages`` of its own (usually one multi-view stage)
and, optionally, a random yaw per training scene.

Checkpoints (``p2v.checkpoint``): ``last`` after every epoch with the full training state
(resume reaches the same weights as an uninterrupted run: every epoch reseeds all RNGs from
``(seed, epoch)``), ``best`` on the validation IoU. Logs: ``log.csv`` and a progress bar.
Runs under ``torchrun`` (single- or multi-node; only its environment variables are read) with
DistributedDataParallel, gloo on CPU and nccl on GPU. ``batch_size`` is the *global* batch: a
run on W ranks takes the same steps as one process with the same config, up to float rounding:

* data order: one seeded permutation per epoch is cut into global batches and rank r loads
  the r-th slice of each (:class:`GlobalBatchSampler`), so the global batch of every step
  holds the samples a single process would take;
* per-sample randomness (view choice, augmentation, random yaw) is drawn from
  ``(seed, epoch, dataset index)`` (:class:`SampleSeeded`), whichever rank or worker loads
  the sample; the number of views of a multi-view step comes from a generator that every
  rank seeds alike; the global RNGs, seeded per rank, serve nothing that is tied to a sample;
* BatchNorm normalises over the global batch (:func:`sync_batchnorm`), and every rank's loss
  is the mean over an equal shard, so DDP's gradient average is the global batch's gradient;
* rank 0 alone loads checkpoints (resume, ``init_from``, backbone weights) and broadcasts
  weights and optimizer state, so the run folder need not be shared between nodes; rank 0
  alone writes checkpoints, ``log.csv`` and progress; validation is sharded and reduced.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import math
import os
import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from p2v.errors import P2VError
from p2v.models.inference import bf16_supported, to_channels_last  # re-exported


@dataclass
class Stage:
    name: str
    epochs: int
    max_views: int = 1  # views per sample: 1, or a random 1…max_views per batch
    fusion: bool = True
    freeze_encoder_decoder: bool = False
    lr: float = 1e-3
    milestone: int | None = None  # epoch within the stage at which lr is halved


@dataclass
class TrainConfig:
    data: str
    out: str
    route: str = "uncalibrated"
    model: dict[str, Any] = field(default_factory=dict)
    split_file: str | None = None
    categories: list[str] | None = None
    resolution: int = 32
    stages: list[Stage] = field(default_factory=list)
    batch_size: int = 32
    workers: int = 2
    seed: int = 0
    bf16: bool = True  # bf16 autocast where the device has bf16 (AVX-512/AMX CPU, GPU): 2.4x fp32 here, same IoU (scripts/bench_train.py)
    dtype: str = "float32"  # "float64": weights and data in double (exact comparisons of runs, ~2.5x slower on CPU)
    channels_last: bool = True
    random_yaw: bool = False  # calibrated route: rotate each scene about +Y (cameras + voxels)
    val_views: int = 0  # views for validation (0: the stage's max_views)
    val_every: int = 1
    max_objects_per_category: int | None = None
    cache_images: bool = True
    augment: bool = True  # the official training augmentation (off: test-time preprocessing, random views still)
    checkpoint_every: int = 1  # epochs between "last" checkpoints (always at the end of a stage)
    steps_per_epoch: int | None = None  # cap (tests, quick runs)
    resume: bool = True
    init_from: str | None = None  # start from another run's weights (e.g. stage 1 shared by several fusions)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> "TrainConfig":
        d = dict(d)
        d["stages"] = [Stage(**s) for s in d.get("stages", [])]
        known = {f.name for f in dataclasses.fields(TrainConfig)}
        return TrainConfig(**{k: v for k, v in d.items() if k in known})


def default_stages(route: str, stage1_epochs: int, stage2_epochs: int, max_views: int, freeze: bool, lr: float = 1e-3) -> list[Stage]:
    """The paper's schedule (250 + 100 epochs, lr halved at 150) scaled to the given lengths."""
    if route == "calibrated":
        return [Stage("multi-view", stage1_epochs + stage2_epochs, max_views, True, False, lr, milestone=int(0.6 * (stage1_epochs + stage2_epochs)) or None)]
    stages = []
    if stage1_epochs:
        stages.append(Stage("single-view", stage1_epochs, 1, False, False, lr, milestone=int(0.6 * stage1_epochs) or None))
    if stage2_epochs:
        stages.append(Stage("multi-view", stage2_epochs, max_views, True, freeze, lr, milestone=int(0.6 * stage2_epochs) or None))
    return stages


# ----------------------------------------------------------------------------- helpers


def autocast(device: torch.device, enabled: bool):
    if not enabled:
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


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


DTYPES = {"float32": torch.float32, "float64": torch.float64}


def model_dtype(cfg: TrainConfig) -> torch.dtype:
    try:
        return DTYPES[cfg.dtype]
    except KeyError:
        raise P2VError(f"unknown training dtype {cfg.dtype!r} (choose from {', '.join(DTYPES)})") from None


def as_model_dtype(batch: dict[str, Any], model: nn.Module) -> dict[str, Any]:
    """The batch's floating-point tensors in the model's dtype, when that is not float32."""
    dtype = next(_unwrap(model).parameters()).dtype
    if dtype == torch.float32:
        return batch
    return {k: v.to(dtype) if isinstance(v, torch.Tensor) and v.is_floating_point() else v for k, v in batch.items()}


def _unwrap(model: nn.Module) -> nn.Module:
    return model.module if hasattr(model, "module") else model


def set_stage_mode(model: nn.Module, stage: Stage) -> list[nn.Parameter]:
    """Apply a stage to the model (fusion on/off, freezing) and return the trainable parameters."""
    m = _unwrap(model)
    if hasattr(m, "fusion_enabled"):
        m.fusion_enabled = stage.fusion
    frozen: list[nn.Module] = []
    if stage.freeze_encoder_decoder:
        frozen = [getattr(m, name) for name in ("encoder", "decoder") if hasattr(m, name)]
    frozen_ids = {id(p) for mod in frozen for p in mod.parameters()}
    for p in m.parameters():
        p.requires_grad_(id(p) not in frozen_ids)
    m.train()
    for mod in frozen:
        mod.eval()  # frozen BatchNorm statistics too
    return [p for p in m.parameters() if p.requires_grad]


def yaw_augment(batch: dict[str, Any], epoch_seed: int) -> dict[str, Any]:
    """Rotate each scene of a batch by a random yaw drawn from its epoch and dataset index.

    Drawn per sample (``batch["index"]``, from :class:`SampleSeeded`), not per batch, so a
    scene gets the same yaw whichever rank trains on it.
    """
    from lsm_fusion.augment import apply_yaw, sample_yaw

    seeds = [_sample_seed(epoch_seed, i, stream=1) for i in batch["index"].tolist()]
    yaw = torch.cat([sample_yaw(1, torch.Generator().manual_seed(s)) for s in seeds])
    K, R, t, vox = apply_yaw(batch["K"], batch["R"], batch["t"], batch["voxels"], batch["grid_translate"], batch["grid_scale"], yaw)
    return {**batch, "K": K, "R": R, "t": t, "voxels": vox}


# ----------------------------------------------------------------------------- distributed


@dataclass(frozen=True)
class Ranks:
    """Where this process stands in the run: ``rank`` of ``world`` processes (1 without
    torchrun), and the device its collectives' tensors live on (nccl: the GPU; gloo: the CPU)."""

    rank: int = 0
    world: int = 1
    comm_device: torch.device = torch.device("cpu")

    @property
    def distributed(self) -> bool:
        return self.world > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str | torch.device | None) -> tuple[Ranks, torch.device, bool]:
    """Join the process group that ``torchrun`` describes in the environment, if any.

    Reads only torchrun's variables (``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK``,
    ``MASTER_ADDR``/``MASTER_PORT`` through the ``env://`` rendezvous), so the same command
    runs on one node or many. The device defaults to ``cuda:LOCAL_RANK`` where CUDA is
    available, else the CPU; the backend follows the device (nccl on CUDA, gloo otherwise).
    Returns the ranks, the device, and whether this call created the process group (and
    should destroy it at the end).
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if device is None:
        device = f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu"
    device = torch.device(device)
    if device.type == "cuda" and device.index is None:
        device = torch.device("cuda", local_rank)
    if world <= 1:
        return Ranks(), device, False
    import torch.distributed as dist

    if not dist.is_available():
        raise P2VError(f"WORLD_SIZE={world} asks for distributed training, but this PyTorch build has no torch.distributed")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    created = not dist.is_initialized()
    if created:
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    comm_device = device if dist.get_backend() == "nccl" else torch.device("cpu")
    return Ranks(dist.get_rank(), dist.get_world_size(), comm_device), device, created


def broadcast_object(obj: Any, ranks: Ranks) -> Any:
    """Rank 0's ``obj`` on every rank (pickled; tensors in it should be on the CPU)."""
    if not ranks.distributed:
        return obj
    import torch.distributed as dist

    box = [obj if ranks.is_main else None]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def broadcast_module_state(model: nn.Module, ranks: Ranks) -> None:
    """Copy rank 0's parameters and buffers into every rank's model, in place.

    Called before the weights go channels-last (collectives want contiguous tensors).
    """
    if not ranks.distributed:
        return
    import torch.distributed as dist

    with torch.no_grad():
        for t in model.state_dict().values():
            dist.broadcast(t, src=0)


def all_reduce_sum(values: list[float], ranks: Ranks) -> list[float]:
    """Element-wise sum over the ranks of a few numbers (float64)."""
    if not ranks.distributed:
        return list(values)
    import torch.distributed as dist

    t = torch.tensor(values, dtype=torch.float64, device=ranks.comm_device)
    dist.all_reduce(t)
    return t.cpu().tolist()


class _AllReduceSum(torch.autograd.Function):
    """Sum over the ranks whose backward sums the gradients over the ranks.

    Each rank's loss is a function of the sum; the gradient of the sum of all ranks' losses
    with respect to this rank's input is the sum of the ranks' output gradients. DDP then
    averages the parameter gradients, which makes the gradient of the global mean loss.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        import torch.distributed as dist

        x = x.clone(memory_format=torch.contiguous_format)
        dist.all_reduce(x)
        return x

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        return _AllReduceSum.apply(grad)


class GlobalBatchNorm(nn.modules.batchnorm._BatchNorm):
    """BatchNorm whose training statistics are those of the global batch, on any device.

    ``torch.nn.SyncBatchNorm`` runs on GPUs only (PyTorch rejects CPU input); this is the
    same computation for the CPU (gloo): per-channel sums and squared deviations are summed
    over the ranks by a differentiable all-reduce (two per layer), then the layer normalises
    and updates its running statistics (unbiased variance, ``momentum``) as
    ``nn.BatchNorm{1,2,3}d`` does over the whole batch. Statistics are computed in float32 (float64 for float64 input).
    In eval mode, or without a process group of several ranks, it is a plain BatchNorm.
    Parameter and buffer names match ``nn.BatchNorm*d``, so checkpoints load either way.
    """

    def _check_input_dim(self, x: torch.Tensor) -> None:
        if x.dim() < 2:
            raise ValueError(f"expected at least 2-D input (N, C, ...), got {x.dim()}-D")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        import torch.distributed as dist

        self._check_input_dim(x)
        if not self.training or not (dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1):
            return super().forward(x)  # evaluation, or a single process: nothing to share
        factor = 0.0
        if self.track_running_stats and self.num_batches_tracked is not None:
            self.num_batches_tracked.add_(1)
            factor = 1.0 / float(self.num_batches_tracked) if self.momentum is None else self.momentum
        dims = [0, *range(2, x.dim())]
        shape = [1, -1] + [1] * (x.dim() - 2)
        xf = x if x.dtype == torch.float64 else x.float()
        local = torch.cat([xf.sum(dims), xf.new_tensor([x.numel() / x.shape[1]])])
        total = _AllReduceSum.apply(local)
        count = total[-1]
        mean = total[:-1] / count
        dev = xf - mean.view(shape)
        var = _AllReduceSum.apply((dev * dev).sum(dims)) / count
        y = dev * torch.rsqrt(var + self.eps).view(shape)
        if self.weight is not None:
            y = y * self.weight.view(shape) + self.bias.view(shape)
        if self.track_running_stats and self.running_mean is not None:
            with torch.no_grad():
                n = float(count)
                self.running_mean.lerp_(mean.detach().to(self.running_mean.dtype), factor)
                self.running_var.lerp_((var.detach() * (n / max(n - 1.0, 1.0))).to(self.running_var.dtype), factor)
        return y.to(x.dtype)


def sync_batchnorm(model: nn.Module, device: torch.device) -> nn.Module:
    """Every BatchNorm of ``model`` normalising over the global batch of all ranks.

    ``torch.nn.SyncBatchNorm`` on CUDA, :class:`GlobalBatchNorm` elsewhere (the CPU, where
    SyncBatchNorm refuses to run). Returns the converted model (the root may be replaced).
    """
    if device.type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(model)
    return _to_global_batchnorm(model)


def _to_global_batchnorm(module: nn.Module) -> nn.Module:
    out = module
    if isinstance(module, nn.modules.batchnorm._BatchNorm) and not isinstance(module, GlobalBatchNorm):
        out = GlobalBatchNorm(module.num_features, module.eps, module.momentum, module.affine, module.track_running_stats)
        if module.affine:
            out.weight, out.bias = module.weight, module.bias
        out.running_mean, out.running_var, out.num_batches_tracked = module.running_mean, module.running_var, module.num_batches_tracked
        out.train(module.training)
    for name, child in module.named_children():
        out.add_module(name, _to_global_batchnorm(child))
    return out


def save_training_state(out: Path, global_epoch: int, model: nn.Module, meta: dict[str, Any], train_state: dict[str, Any]) -> None:
    """Write epoch-numbered weights + state, then commit them by atomically replacing ``last.json``.

    A run killed at any point leaves ``last.json`` naming a complete, earlier epoch.
    """
    from p2v.checkpoint import save_checkpoint, sha256_file
    from p2v.io import atomic_path, write_json

    stem = out / f"epoch-{global_epoch:04d}"
    state_path = stem.with_suffix(".state.pt")
    with atomic_path(state_path) as tmp:
        torch.save(train_state, tmp)
    save_checkpoint(stem, model, meta)
    full = __import__("json").loads(stem.with_suffix(".json").read_text())
    full.update(state=state_path.name, state_sha256=sha256_file(state_path))
    write_json(out / "last.json", full)
    stem.with_suffix(".json").unlink()
    for old in out.glob("epoch-*"):  # keep only the committed epoch
        if not old.name.startswith(stem.name):
            old.unlink(missing_ok=True)


def init_from_checkpoint(model: nn.Module, stem: str, verbose: bool = True) -> list[str]:
    """Copy every tensor of another checkpoint whose name and shape match; returns the names not copied."""
    from p2v.checkpoint import load_state, resolve_model

    state, _ = load_state(resolve_model(stem, "uncalibrated"))
    own = model.state_dict()
    usable = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
    model.load_state_dict(usable, strict=False)
    skipped = sorted(set(own) - set(usable))
    if verbose:
        print(f"initialised {len(usable)}/{len(own)} tensors from {stem}" + (f"; kept fresh: {len(skipped)} (e.g. {skipped[:2]})" if skipped else ""))
    return skipped


# ----------------------------------------------------------------------------- datasets


def make_dataset(cfg: TrainConfig, split: str, n_views: int, train: bool, augment: bool = True):
    from p2v.data.augment import Preprocess
    from p2v.data.r2n2 import R2N2Dataset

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

    from p2v.data.r2n2 import collate

    if not distributed:
        ranks = Ranks()
    elif ranks is None:
        import torch.distributed as dist

        ranks = Ranks(dist.get_rank(), dist.get_world_size())
    sampler = GlobalBatchSampler(len(dataset), batch_size, ranks.rank, ranks.world, shuffle, seed, drop_last)
    return DataLoader(
        dataset,
        batch_sampler=sampler,
        num_workers=workers,
        collate_fn=collate,
        generator=torch.Generator().manual_seed(seed),
        worker_init_fn=_worker_init,
        persistent_workers=False,
    )


# ----------------------------------------------------------------------------- validation


@torch.inference_mode()
def validate(model: nn.Module, route, loader, views: int, device: torch.device, use_bf16: bool, threshold: float = 0.3) -> float:
    from p2v.metrics import iou

    model.eval()
    scores = []
    for batch in loader:
        batch = as_model_dtype(to_device(batch, device), model)
        with autocast(device, use_bf16):
            out = route.forward(model, batch, views)
        scores.append(iou(out.volume.float(), batch["voxels"], thresholds=(threshold,))[:, 0].cpu())
    return float(torch.cat(scores).mean()) if scores else float("nan")


def validate_sharded(
    model: nn.Module, route, dataset, batch_size: int, workers: int, views: int, device: torch.device, use_bf16: bool, ranks: Ranks
) -> float:
    """Mean validation IoU over ``dataset``, each rank scoring every ``world``-th sample.

    In eval mode a sample's IoU does not depend on its batch, so the reduced mean equals a
    single process's; all ranks take part, none waits idle on the others.
    """
    from torch.utils.data import Subset

    shard = Subset(dataset, range(ranks.rank, len(dataset), ranks.world)) if ranks.distributed else dataset
    n = len(shard)
    mean = 0.0
    if n:
        loader = make_loader(shard, max(batch_size // ranks.world, 1), workers, False, 0, False, False)
        mean = validate(model, route, loader, views, device, use_bf16)
    total, count = all_reduce_sum([mean * n, float(n)], ranks)
    return total / count if count else float("nan")


def _load_resume(cfg: TrainConfig, out: Path, model: nn.Module) -> dict[str, Any]:
    """Rank 0's view of where the run stands: resume point (``last.json``) or a fresh start.

    Loads the checkpoint's weights into ``model``; returns the counters and the optimizer and
    scheduler states (CPU tensors) for every rank.
    """
    from p2v.checkpoint import load_state, sha256_file

    found: dict[str, Any] = dict(start_stage=0, start_epoch=0, best_iou=-1.0, best_epoch=-1, resumed=False)
    found.update(opt_state=None, sched_state=None)
    if not (cfg.resume and (out / "last.json").exists()):
        return found
    state, meta = load_state(out / "last")
    _unwrap(model).load_state_dict(state)
    state_file = out / str(meta.get("state", ""))
    if not state_file.is_file() or sha256_file(state_file) != meta.get("state_sha256"):
        raise P2VError(
            "training state named by last.json is missing or does not match its sha256; use --no-resume to start over", state_file
        )
    train_state = torch.load(state_file, map_location="cpu", weights_only=True)
    found.update(
        start_stage=meta["stage_index"],
        start_epoch=meta["epoch_in_stage"] + 1,
        best_iou=meta.get("best_val_iou", -1.0),
        best_epoch=meta.get("best_epoch", -1),
        opt_state=train_state["optimizer"],
        sched_state=train_state["scheduler"],
        resumed=True,
    )
    return found


# ----------------------------------------------------------------------------- the loop


def train(cfg: TrainConfig, device: str | torch.device | None = None, progress: bool = True, backbone_weights: str | None = None) -> dict[str, Any]:
    """Run (or resume) the schedule in ``cfg``; returns a summary with the best validation IoU.

    Under ``torchrun`` (``WORLD_SIZE`` > 1) every rank calls this with the same config; see
    the module docstring for what makes the ranks' run equal to a single process's.
    """
    from tqdm import tqdm

    from p2v.checkpoint import save_checkpoint
    from p2v.routes import get_route

    if not cfg.stages:
        raise P2VError("the training config has no stages")
    if cfg.batch_size < 1:
        raise P2VError(f"the batch size must be at least 1, got {cfg.batch_size}")
    route = get_route(cfg.route)
    ranks, device, owns_group = init_distributed(device)
    if cfg.batch_size % ranks.world:
        raise P2VError(f"the batch size ({cfg.batch_size}, the global batch) must be a multiple of the number of processes ({ranks.world})")
    dtype = model_dtype(cfg)
    use_bf16 = cfg.bf16 and dtype == torch.float32 and bf16_supported(device)
    out = Path(cfg.out)
    is_main = ranks.is_main
    if is_main:
        out.mkdir(parents=True, exist_ok=True)

    seed_everything(cfg.seed)
    model = route.build(cfg.model).to(device=device, dtype=dtype)
    model_config = route.model_config(model)

    max_views = max(s.max_views for s in cfg.stages)
    # Each stage loads as many views per sample as it draws (the single-view stage decodes one
    # image, not max_views); the set is rebuilt when that changes. Its hash does not depend on it.
    train_set = make_dataset(cfg, "train", cfg.stages[0].max_views, train=True, augment=cfg.augment)
    val_views_all = cfg.val_views or max_views
    try:
        val_set = make_dataset(cfg, "val", val_views_all, train=False)
    except P2VError as e:
        if "no models" not in str(e):
            raise
        val_set = None  # no validation split: the last epoch counts as the best
        if is_main:
            print(f"note: {e}; validation skipped")
    if len(train_set) == 0:
        raise P2VError("the training split is empty", cfg.data)
    if ranks.distributed and len(train_set) < cfg.batch_size:
        raise P2VError(
            f"the training split has {len(train_set)} samples, fewer than one global batch ({cfg.batch_size}); lower --batch-size", cfg.data
        )
    data_hash = train_set.hash()
    main_hash = broadcast_object(data_hash, ranks)
    if main_hash != data_hash:
        raise P2VError(
            f"rank {ranks.rank} sees other training data than rank 0 (data set hash {data_hash[:12]} vs {main_hash[:12]});"
            " every node needs the same data",
            cfg.data,
        )

    # Rank 0 loads whatever the run starts from (resume, init_from, backbone weights), then
    # every rank takes its weights and the resume point: other nodes need no run folder.
    loaded: dict[str, Any] | None = None
    failure: P2VError | None = None
    if is_main:
        try:
            if cfg.init_from and not (cfg.resume and (out / "last.json").exists()):
                init_from_checkpoint(model, cfg.init_from)
            if backbone_weights:
                from p2v.models.encoder import load_backbone_weights

                load_backbone_weights(model.encoder, backbone_weights)
            loaded = _load_resume(cfg, out, model)
        except P2VError as e:
            if not ranks.distributed:
                raise
            failure, loaded = e, {"error": str(e)}  # tell the other ranks, then fail on all
    loaded = broadcast_object(loaded, ranks)
    if failure is not None:
        raise failure
    if "error" in loaded:
        raise P2VError(f"rank 0 could not start the run: {loaded['error']}")
    start_stage, start_epoch = loaded["start_stage"], loaded["start_epoch"]
    best_iou, best_epoch = loaded["best_iou"], loaded["best_epoch"]
    opt_state, sched_state = loaded["opt_state"], loaded["sched_state"]
    if start_epoch >= cfg.stages[start_stage].epochs:
        start_stage, start_epoch, opt_state, sched_state = start_stage + 1, 0, None, None
    if is_main and loaded["resumed"]:
        print(f"resuming from {out / 'last'}.json: stage {start_stage}, epoch {start_epoch}")
    if ranks.distributed:
        model = sync_batchnorm(model, device)
        broadcast_module_state(model, ranks)
    if cfg.channels_last:
        to_channels_last(model)

    log_path = out / "log.csv"
    fields = ["stage", "epoch", "global_epoch", "loss", "val_iou", "lr", "samples_per_s", "seconds"]
    if is_main and not log_path.exists():
        with open(log_path, "w", newline="") as f:
            csv.writer(f).writerow(fields)

    history = []
    global_epoch = sum(s.epochs for s in cfg.stages[:start_stage]) + start_epoch
    for si in range(start_stage, len(cfg.stages)):
        stage = cfg.stages[si]
        params = set_stage_mode(model, stage)
        # A DDP wrapper per stage: it registers the parameters that train in this stage.
        net = model
        if ranks.distributed:
            from torch.nn.parallel import DistributedDataParallel as DDP

            net = DDP(model, device_ids=[device.index] if device.type == "cuda" else None, find_unused_parameters=True)
        opt = torch.optim.Adam(params, lr=stage.lr, betas=(0.9, 0.999))
        milestones = [stage.milestone] if stage.milestone else []
        sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=milestones, gamma=0.5)
        if opt_state is not None and si == start_stage:
            opt.load_state_dict(opt_state)
            sched.load_state_dict(sched_state)
        first = start_epoch if si == start_stage else 0
        if train_set.n_views != stage.max_views:
            train_set = make_dataset(cfg, "train", stage.max_views, train=True, augment=cfg.augment)
        for epoch in range(first, stage.epochs):
            seed_everything(_epoch_seed(cfg.seed, global_epoch, ranks.rank))  # what is not tied to a sample
            shared_seed = _epoch_seed(cfg.seed, global_epoch)  # data order, samples, views: alike on all ranks
            set_stage_mode(model, stage)
            samples = SampleSeeded(train_set, shared_seed)
            drop_last = len(train_set) >= cfg.batch_size
            loader = make_loader(samples, cfg.batch_size, cfg.workers, True, shared_seed, ranks.distributed, drop_last, ranks)
            views_gen = views_generator(cfg.seed, global_epoch)
            n_steps = len(loader) if cfg.steps_per_epoch is None else min(len(loader), cfg.steps_per_epoch)
            bar = tqdm(total=n_steps, desc=f"{stage.name} {epoch + 1}/{stage.epochs}", disable=not (progress and is_main), leave=False)
            t0, seen, loss_sum = time.perf_counter(), 0, 0.0
            for step, batch in enumerate(loader):
                if step >= n_steps:
                    break
                views = 1 if stage.max_views == 1 else int(torch.randint(1, stage.max_views + 1, (1,), generator=views_gen))
                batch = as_model_dtype(to_device(batch, device), model)
                if cfg.random_yaw and route.needs_cameras:
                    batch = yaw_augment(batch, shared_seed)
                with autocast(device, use_bf16):
                    res = route.forward(net, batch, views, with_loss=True)
                opt.zero_grad(set_to_none=True)
                res.loss.backward()
                opt.step()
                b = batch["voxels"].shape[0]
                seen += b
                loss_sum += float(res.loss.detach()) * b
                bar.update(1)
                bar.set_postfix(loss=f"{float(res.loss.detach()):.4f}", views=views)
            bar.close()
            sched.step()
            loss_sum, seen = all_reduce_sum([loss_sum, float(seen)], ranks)
            seconds = time.perf_counter() - t0
            val_iou = float("nan")
            if val_set is not None and ((epoch + 1) % cfg.val_every == 0 or epoch + 1 == stage.epochs):
                val_views = cfg.val_views or stage.max_views
                val_iou = validate_sharded(model, route, val_set, cfg.batch_size, cfg.workers, val_views, device, use_bf16, ranks)
            row = {
                "stage": stage.name,
                "epoch": epoch,
                "global_epoch": global_epoch,
                "loss": loss_sum / max(seen, 1.0),
                "val_iou": val_iou,
                "lr": opt.param_groups[0]["lr"],
                "samples_per_s": seen / seconds if seconds > 0 else float("nan"),
                "seconds": seconds,
            }
            history.append(row)
            # The deployed model is the last stage's: only its epochs compete for "best".
            is_best = si == len(cfg.stages) - 1 and (val_set is None or (not math.isnan(val_iou) and val_iou > best_iou))
            if is_best:
                best_iou, best_epoch = val_iou, global_epoch
            if is_main:
                with open(log_path, "a", newline="") as f:
                    csv.writer(f).writerow([row[k] for k in fields])
                tqdm.write(f"[{stage.name} {epoch + 1}/{stage.epochs}] loss {row['loss']:.4f}  val IoU@0.3 {val_iou:.4f}  {row['samples_per_s']:.1f} samples/s")
                meta = {
                    "route": cfg.route,
                    "model_config": model_config,
                    "train_config": cfg.to_dict(),
                    "stage_index": si,
                    "stage": stage.name,
                    "epoch_in_stage": epoch,
                    "global_epoch": global_epoch,
                    "metrics": {"val_iou@0.3": val_iou, "loss": row["loss"]},
                    "dataset_hash": data_hash,
                    "seed": cfg.seed,
                    "best_val_iou": best_iou,
                    "best_epoch": best_epoch,
                }
                if (epoch + 1) % cfg.checkpoint_every == 0 or epoch + 1 == stage.epochs:
                    save_training_state(out, global_epoch, model, meta, {"optimizer": opt.state_dict(), "scheduler": sched.state_dict()})
                if is_best:
                    save_checkpoint(out / "best", model, meta)
            global_epoch += 1
        opt_state = sched_state = None
    if ranks.distributed:
        import torch.distributed as dist

        dist.barrier()  # rank 0's last checkpoint is written before any rank returns
        if owns_group:
            dist.destroy_process_group()
    return {"best_val_iou": best_iou, "best_epoch": best_epoch, "history": history, "out": str(out)}
