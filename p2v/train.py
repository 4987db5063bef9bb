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
Runs under ``torchrun`` with DistributedDataParallel (gloo on CPU, nccl on GPU): each rank
sees its shard of every epoch, rank 0 writes checkpoints and logs.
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
    bf16: bool = False  # bf16 autocast: measured slower than fp32 for 3-D conv backward on these CPUs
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


def bf16_supported(device: torch.device) -> bool:
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    cap = torch.backends.cpu.get_cpu_capability()
    return "AVX512" in cap or "AMX" in cap


def autocast(device: torch.device, enabled: bool):
    if not enabled:
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


def to_channels_last(model: nn.Module) -> nn.Module:
    """Channels-last weights for every 2-D and 3-D convolution (in place).

    On this project's CPUs oneDNN runs the small-channel 3-D (transposed) convolutions of the
    decoder, fusion and refiner 2–3× faster in channels-last-3d than in NCDHW, backward
    included; activations follow the weights' layout. State dicts stay loadable either way.
    """
    for m in model.modules():
        w = getattr(m, "weight", None)
        if isinstance(m, (nn.Conv3d, nn.ConvTranspose3d)) and w is not None:
            w.data = w.data.contiguous(memory_format=torch.channels_last_3d)
        elif isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)) and w is not None:
            w.data = w.data.contiguous(memory_format=torch.channels_last)
    return model


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _epoch_seed(seed: int, epoch: int, rank: int = 0) -> int:
    return (seed * 1_000_003 + epoch * 9_176 + rank * 7_919) % 2**31


def _worker_init(_: int) -> None:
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


def yaw_augment(batch: dict[str, Any], generator: torch.Generator) -> dict[str, Any]:
    from lsm_fusion.augment import random_yaw

    K, R, t, vox = random_yaw(batch["K"], batch["R"], batch["t"], batch["voxels"], batch["grid_translate"], batch["grid_scale"], generator)
    return {**batch, "K": K, "R": R, "t": t, "voxels": vox}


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


def make_loader(dataset, batch_size: int, workers: int, shuffle: bool, seed: int, distributed: bool, drop_last: bool):
    from torch.utils.data import DataLoader, DistributedSampler

    from p2v.data.r2n2 import collate

    sampler = None
    g = torch.Generator().manual_seed(seed)
    if distributed:
        sampler = DistributedSampler(dataset, shuffle=shuffle, seed=seed, drop_last=drop_last)
        shuffle = False
    return DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=shuffle,
        sampler=sampler,
        num_workers=workers,
        collate_fn=collate,
        drop_last=drop_last,
        generator=g,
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
        batch = to_device(batch, device)
        with autocast(device, use_bf16):
            out = route.forward(model, batch, views)
        scores.append(iou(out.volume.float(), batch["voxels"], thresholds=(threshold,))[:, 0].cpu())
    return float(torch.cat(scores).mean()) if scores else float("nan")


# ----------------------------------------------------------------------------- the loop


def train(cfg: TrainConfig, device: str | torch.device | None = None, progress: bool = True, backbone_weights: str | None = None) -> dict[str, Any]:
    """Run (or resume) the schedule in ``cfg``; returns a summary with the best validation IoU."""
    from tqdm import tqdm

    from p2v.checkpoint import load_state, save_checkpoint
    from p2v.routes import get_route

    if not cfg.stages:
        raise P2VError("the training config has no stages")
    route = get_route(cfg.route)
    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
    rank, world = 0, 1
    if distributed:
        import torch.distributed as dist

        backend = "nccl" if torch.cuda.is_available() else "gloo"
        if not dist.is_initialized():
            dist.init_process_group(backend)
        rank, world = dist.get_rank(), dist.get_world_size()
    if device is None:
        device = torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if torch.cuda.is_available() else "cpu")
    device = torch.device(device)
    use_bf16 = cfg.bf16 and bf16_supported(device)
    out = Path(cfg.out)
    is_main = rank == 0
    if is_main:
        out.mkdir(parents=True, exist_ok=True)

    seed_everything(cfg.seed)
    model = route.build(cfg.model).to(device)
    model_config = route.model_config(model)
    if cfg.init_from and not (cfg.resume and (out / "last.json").exists()):
        init_from_checkpoint(_unwrap(model), cfg.init_from, verbose=is_main)
    if backbone_weights:
        from p2v.models.encoder import load_backbone_weights

        load_backbone_weights(_unwrap(model).encoder, backbone_weights)
    if cfg.channels_last:
        to_channels_last(model)

    max_views = max(s.max_views for s in cfg.stages)
    train_set = make_dataset(cfg, "train", max_views, train=True, augment=cfg.augment)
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
    data_hash = train_set.hash()

    # Resume.
    start_stage, start_epoch, best_iou, best_epoch = 0, 0, -1.0, -1
    opt_state = sched_state = None
    last = out / "last"
    if cfg.resume and (out / "last.json").exists():
        state, meta = load_state(last)
        _unwrap(model).load_state_dict(state)
        start_stage, start_epoch = meta["stage_index"], meta["epoch_in_stage"] + 1
        best_iou, best_epoch = meta.get("best_val_iou", -1.0), meta.get("best_epoch", -1)
        from p2v.checkpoint import sha256_file

        state_file = out / str(meta.get("state", ""))
        if not state_file.is_file() or sha256_file(state_file) != meta.get("state_sha256"):
            raise P2VError("training state named by last.json is missing or does not match its sha256; use --no-resume to start over", state_file)
        train_state = torch.load(state_file, weights_only=True)
        opt_state, sched_state = train_state["optimizer"], train_state["scheduler"]
        if start_epoch >= cfg.stages[start_stage].epochs:
            start_stage, start_epoch, opt_state, sched_state = start_stage + 1, 0, None, None
        if is_main:
            print(f"resuming from {last}.json: stage {start_stage}, epoch {start_epoch}")

    if distributed:
        from torch.nn.parallel import DistributedDataParallel as DDP

        model = DDP(model, device_ids=[device.index] if device.type == "cuda" else None, find_unused_parameters=True)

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
        opt = torch.optim.Adam(params, lr=stage.lr, betas=(0.9, 0.999))
        milestones = [stage.milestone] if stage.milestone else []
        sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=milestones, gamma=0.5)
        if opt_state is not None and si == start_stage:
            opt.load_state_dict(opt_state)
            sched.load_state_dict(sched_state)
        first = start_epoch if si == start_stage else 0
        for epoch in range(first, stage.epochs):
            eseed = _epoch_seed(cfg.seed, global_epoch, rank)
            seed_everything(eseed)
            set_stage_mode(model, stage)
            loader = make_loader(train_set, cfg.batch_size, cfg.workers, True, _epoch_seed(cfg.seed, global_epoch), distributed, drop_last=len(train_set) >= cfg.batch_size * world)
            if distributed:
                loader.sampler.set_epoch(global_epoch)
            views_gen = torch.Generator().manual_seed(_epoch_seed(cfg.seed, global_epoch) + 1)
            yaw_gen = torch.Generator().manual_seed(eseed + 2)
            n_steps = len(loader) if cfg.steps_per_epoch is None else min(len(loader), cfg.steps_per_epoch)
            bar = tqdm(total=n_steps, desc=f"{stage.name} {epoch + 1}/{stage.epochs}", disable=not (progress and is_main), leave=False)
            t0, seen, loss_sum = time.perf_counter(), 0, 0.0
            for step, batch in enumerate(loader):
                if step >= n_steps:
                    break
                views = 1 if stage.max_views == 1 else int(torch.randint(1, stage.max_views + 1, (1,), generator=views_gen))
                batch = to_device(batch, device)
                if cfg.random_yaw and route.needs_cameras:
                    batch = yaw_augment(batch, yaw_gen)
                with autocast(device, use_bf16):
                    res = route.forward(model, batch, views, with_loss=True)
                opt.zero_grad(set_to_none=True)
                res.loss.backward()
                opt.step()
                b = batch["voxels"].shape[0]
                seen += b * world
                loss_sum += float(res.loss.detach()) * b
                bar.update(1)
                bar.set_postfix(loss=f"{float(res.loss.detach()):.4f}", views=views)
            bar.close()
            sched.step()
            seconds = time.perf_counter() - t0
            val_iou = float("nan")
            if is_main and val_set is not None and ((epoch + 1) % cfg.val_every == 0 or epoch + 1 == stage.epochs):
                vloader = make_loader(val_set, cfg.batch_size, cfg.workers, False, 0, False, False)
                val_iou = validate(_unwrap(model), route, vloader, cfg.val_views or stage.max_views, device, use_bf16)
            row = {
                "stage": stage.name,
                "epoch": epoch,
                "global_epoch": global_epoch,
                "loss": loss_sum / max(seen // world, 1),
                "val_iou": val_iou,
                "lr": opt.param_groups[0]["lr"],
                "samples_per_s": seen / seconds if seconds > 0 else float("nan"),
                "seconds": seconds,
            }
            history.append(row)
            if is_main:
                with open(log_path, "a", newline="") as f:
                    csv.writer(f).writerow([row[k] for k in fields])
                tqdm.write(f"[{stage.name} {epoch + 1}/{stage.epochs}] loss {row['loss']:.4f}  val IoU@0.3 {val_iou:.4f}  {row['samples_per_s']:.1f} samples/s")
                # The deployed model is the last stage's: only its epochs compete for "best".
                is_best = si == len(cfg.stages) - 1 and (val_set is None or (not math.isnan(val_iou) and val_iou > best_iou))
                if is_best:
                    best_iou, best_epoch = val_iou, global_epoch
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
                    save_training_state(out, global_epoch, _unwrap(model), meta, {"optimizer": opt.state_dict(), "scheduler": sched.state_dict()})
                if is_best:
                    save_checkpoint(out / "best", _unwrap(model), meta)
            global_epoch += 1
        opt_state = sched_state = None
    if distributed:
        import torch.distributed as dist

        dist.barrier()
    return {"best_val_iou": best_iou, "best_epoch": best_epoch, "history": history, "out": str(out)}
