"""The training loop: a run is its stages, a stage its epochs, an epoch its steps (see :mod:`p2v.train`)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from p2v.cpu import choices as cpu_choices
from p2v.cpu import keep_freed_memory
from p2v.errors import P2VError
from p2v.models.inference import bf16_supported, to_channels_last
from p2v.train.config import Stage, TrainConfig
from p2v.train.data import (
    SampleSeeded,
    _epoch_seed,
    draw_views,
    make_dataset,
    make_loader,
    seed_everything,
    to_device,
    views_generator,
    yaw_augment,
)
from p2v.train.distributed import (
    Ranks,
    all_reduce_sum,
    broadcast_module_state,
    broadcast_object,
    init_distributed,
    sync_batchnorm,
    unwrap,
    wrap_ddp,
)
from p2v.train.precision import autocast
from p2v.train.schedule import LRSchedule
from p2v.train.state import LOG_FIELDS, _load_resume, _write_curve, describe_machine, init_from_checkpoint, read_curve, save_training_state

DTYPES = {"float32": torch.float32, "float64": torch.float64}


def model_dtype(cfg: TrainConfig) -> torch.dtype:
    try:
        return DTYPES[cfg.dtype]
    except KeyError:
        raise P2VError(f"unknown training dtype {cfg.dtype!r} (choose from {', '.join(DTYPES)})") from None


def as_model_dtype(batch: dict[str, Any], model: nn.Module) -> dict[str, Any]:
    """The batch's floating-point tensors in the model's dtype, when that is not float32."""
    dtype = next(unwrap(model).parameters()).dtype
    if dtype == torch.float32:
        return batch
    return {k: v.to(dtype) if isinstance(v, torch.Tensor) and v.is_floating_point() else v for k, v in batch.items()}


def set_stage_mode(model: nn.Module, stage: Stage) -> list[nn.Parameter]:
    """Apply a stage to the model (fusion on/off, freezing) and return the trainable parameters."""
    m = unwrap(model)
    if hasattr(m, "fusion_enabled"):
        m.fusion_enabled = stage.fusion
    frozen: list[nn.Module] = []
    if stage.freeze_encoder_decoder:
        frozen = [getattr(m, name) for name in getattr(m, "frozen_parts", ("encoder", "decoder")) if hasattr(m, name)]
    frozen_ids = {id(p) for mod in frozen for p in mod.parameters()}
    for p in m.parameters():
        p.requires_grad_(id(p) not in frozen_ids)
    m.train()
    for mod in frozen:
        mod.eval()  # frozen BatchNorm statistics too
    return [p for p in m.parameters() if p.requires_grad]


def _bypassed_parameters(model: nn.Module, stage: Stage) -> bool:
    """Whether a stage leaves trainable parameters without gradient: a fusion with weights, switched off."""
    m = unwrap(model)
    fusion = getattr(m, "fusion", None)
    return not stage.fusion and hasattr(m, "fusion_enabled") and fusion is not None and any(p.requires_grad for p in fusion.parameters())


def uses_cache(cfg: TrainConfig, route, stage: Stage, ranks: Ranks) -> bool:
    """Whether a stage trains on the stage-2 cache: a frozen Pix2Vox++ stage, one process
    (under torchrun every rank would decode the whole set: the stage runs uncached)."""
    return cfg.stage2_cache and stage.freeze_encoder_decoder and route.name == "uncalibrated" and not ranks.distributed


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


@dataclass
class _Run:
    """What one invocation of :func:`train` carries from stage to stage."""

    cfg: TrainConfig
    route: Any
    ranks: Ranks
    device: torch.device
    owns_group: bool
    use_bf16: bool
    out: Path
    model: nn.Module
    meta_base: dict[str, Any]  # route, configs, data hash, seed: the unchanging part of checkpoint metadata
    train_set: Any
    val_set: Any
    best_iou: float
    best_epoch: int
    samples_seen: int
    legs: list[dict[str, Any]]
    curve: list[dict[str, Any]]
    history: list[dict[str, Any]] = field(default_factory=list)
    global_epoch: int = 0
    splitter: Any = None  # p2v.train.split.BatchSplitter with cfg.batch_split > 1

    @property
    def leg(self) -> int:
        return len(self.legs) - 1


def train(
    cfg: TrainConfig, device: str | torch.device | None = None, progress: bool = True, backbone_weights: str | None = None
) -> dict[str, Any]:
    """Run (or resume) the schedule in ``cfg``; returns a summary with the best validation IoU.

    Under ``torchrun`` (``WORLD_SIZE`` > 1) every rank calls this with the same config; see
    :mod:`p2v.train` for what makes the ranks' run equal to a single process's.
    """
    run, loaded = _start(cfg, device, backbone_weights)
    start_stage, start_epoch = loaded["start_stage"], loaded["start_epoch"]
    resume_state = {k: loaded[k] for k in ("opt_state", "sched_state", "ema_state")} if loaded["opt_state"] is not None else None
    if start_epoch >= cfg.stages[start_stage].epochs:
        start_stage, start_epoch, resume_state = start_stage + 1, 0, None
    run.global_epoch = sum(s.epochs for s in cfg.stages[:start_stage]) + start_epoch
    keep = run.device.type == "cpu" and (cpu_choices(run.device).keep_freed_memory_training if cfg.keep_freed_memory is None else cfg.keep_freed_memory)
    kept = keep and keep_freed_memory(True)  # no page faults on every step's fresh activations (p2v.cpu)
    if cfg.batch_split > 1:
        from p2v.train.split import BatchSplitter

        run.splitter = BatchSplitter(cfg.batch_split)
    try:
        for si in range(start_stage, len(cfg.stages)):
            resumed = si == start_stage
            _run_stage(run, si, start_epoch if resumed else 0, resume_state if resumed else None, progress)
    finally:
        if kept:
            keep_freed_memory(False)
        if run.splitter is not None:
            run.splitter.close()
    if run.ranks.distributed:
        import torch.distributed as dist

        dist.barrier()  # rank 0's last checkpoint is written before any rank returns
        if run.owns_group:
            dist.destroy_process_group()
    return {
        "best_val_iou": run.best_iou,
        "best_epoch": run.best_epoch,
        "history": run.history,
        "out": str(run.out),
        "samples_seen": run.samples_seen,
    }


def _start(cfg: TrainConfig, device, backbone_weights: str | None) -> tuple[_Run, dict[str, Any]]:
    """Check the config, join the process group, build the model and data sets, load what the run starts from."""
    from p2v.routes import get_route

    if not cfg.stages:
        raise P2VError("the training config has no stages")
    if cfg.batch_size < 1:
        raise P2VError(f"the batch size must be at least 1, got {cfg.batch_size}")
    route = get_route(cfg.route)
    ranks, device, owns_group = init_distributed(device)
    if cfg.prior_model and cfg.route == "calibrated" and cfg.model.get("prior_input"):
        from p2v.routes import PriorRoute, UncalibratedPrior

        route = PriorRoute(route, UncalibratedPrior(cfg.prior_model, device), cfg.prior_dropout)
    if cfg.batch_size % ranks.world:
        raise P2VError(f"the batch size ({cfg.batch_size}, the global batch) must be a multiple of the number of processes ({ranks.world})")
    dtype = model_dtype(cfg)
    use_bf16 = cfg.bf16 and dtype == torch.float32 and bf16_supported(device, training=True)  # p2v.cpu's choice (or --precision)
    out = Path(cfg.out)
    if ranks.is_main:
        out.mkdir(parents=True, exist_ok=True)

    seed_everything(cfg.seed)
    model = route.build(cfg.model).to(device=device, dtype=dtype)
    train_set, val_set, data_hash = _datasets(cfg, ranks)
    loaded = _load_start(cfg, out, model, ranks, backbone_weights)
    if ranks.is_main and loaded["resumed"]:
        print(f"resuming from {out / 'last'}.json: stage {loaded['start_stage']}, epoch {loaded['start_epoch']}")
    if cfg.batch_split > 1 and ranks.distributed:
        raise P2VError("--batch-split is for one process (threads of one CPU); under torchrun every rank takes its share of the batch already")
    if cfg.batch_split > 1 and cfg.batch_size < cfg.batch_split:
        raise P2VError(f"--batch-split {cfg.batch_split} needs a batch of at least as many samples (--batch-size {cfg.batch_size})")
    if ranks.distributed:
        model = sync_batchnorm(model, device)
        broadcast_module_state(model, ranks)
    if cfg.channels_last:  # per convolution family, as measured on this CPU kind (p2v.cpu)
        row = cpu_choices(device)
        to_channels_last(model, row.channels_last_2d_training, row.channels_last_3d_training)

    # The learning curve across legs: every invocation (a fresh start, a resume, an --init
    # from other weights) is one leg; samples_seen counts on from the weights it starts from.
    legs = list(loaded["legs"])
    legs.append(
        {
            "leg": len(legs),
            "run": out.name,
            "machine": describe_machine(device),
            "world": ranks.world,
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "samples_at_start": int(loaded["samples_seen"]),
        }
    )
    meta_base = {
        "route": cfg.route,
        "model_config": route.model_config(model),
        "train_config": cfg.to_dict(),
        "dataset_hash": data_hash,
        "seed": cfg.seed,
    }
    run = _Run(
        cfg,
        route,
        ranks,
        device,
        owns_group,
        use_bf16,
        out,
        model,
        meta_base,
        train_set,
        val_set,
        loaded["best_iou"],
        loaded["best_epoch"],
        int(loaded["samples_seen"]),
        legs,
        list(loaded["curve"]),
    )
    if ranks.is_main and not (out / "log.csv").exists():
        _write_curve(out / "log.csv", run.curve)
    return run, loaded


def _datasets(cfg: TrainConfig, ranks: Ranks):
    """The first stage's training set, the validation set (None without a val split), the training data's hash."""
    # Each stage loads as many views per sample as it draws (the single-view stage decodes one
    # image, not max_views); the set is rebuilt when that changes. Its hash does not depend on it.
    train_set = make_dataset(cfg, "train", cfg.stages[0].max_views, train=True, augment=cfg.augment)
    try:
        val_set = make_dataset(cfg, "val", cfg.val_views or max(s.max_views for s in cfg.stages), train=False)
    except P2VError as e:
        if "no models" not in str(e):
            raise
        val_set = None  # no validation split: the last epoch counts as the best
        if ranks.is_main:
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
    return train_set, val_set, data_hash


def _load_start(cfg: TrainConfig, out: Path, model: nn.Module, ranks: Ranks, backbone_weights: str | None) -> dict[str, Any]:
    """Rank 0 loads whatever the run starts from (resume, init_from, backbone weights); every
    rank takes its weights and the resume point, so other nodes need no run folder."""
    loaded: dict[str, Any] | None = None
    failure: P2VError | None = None
    if ranks.is_main:
        try:
            init_meta: dict[str, Any] = {}
            if cfg.init_from and not (cfg.resume and (out / "last.json").exists()):
                _, init_meta = init_from_checkpoint(model, cfg.init_from, route=cfg.route)
            if backbone_weights:
                from p2v.models.encoder import load_backbone_weights

                load_backbone_weights(model.encoder, backbone_weights)
            loaded = _load_resume(cfg, out, model)
            if loaded["resumed"]:
                loaded["curve"] = read_curve(out / "log.csv")
            else:  # a new run continues the curve of the weights it starts from
                loaded.update(
                    samples_seen=int(init_meta.get("samples_seen", 0)),
                    legs=list(init_meta.get("legs", [])),
                    curve=list(init_meta.get("curve", [])),
                )
        except P2VError as e:
            if not ranks.distributed:
                raise
            failure, loaded = e, {"error": str(e)}  # tell the other ranks, then fail on all
    loaded = broadcast_object(loaded, ranks)
    if failure is not None:
        raise failure
    if "error" in loaded:
        raise P2VError(f"rank 0 could not start the run: {loaded['error']}")
    return loaded


def _stage_data(run: _Run, si: int, stage: Stage, progress: bool):
    """The samples a stage trains on: the decoded-view cache of a frozen stage, else the image set."""
    cfg = run.cfg
    if uses_cache(cfg, run.route, stage, run.ranks):
        from p2v.train.cache import CachedViews, build_cache

        draws = cfg.cache_draws or stage.max_views + 1
        cache_set = make_dataset(cfg, "train", draws, train=True, augment=cfg.augment)
        start_seed = _epoch_seed(cfg.seed, sum(s.epochs for s in cfg.stages[:si]))  # the stage's first epoch: same draws on resume
        folder = build_cache(
            run.model,
            cache_set,
            run.out / "stage2_cache",
            draws,
            start_seed,
            run.device,
            run.use_bf16,
            cfg.cache_dtype,
            cfg.batch_size,
            cfg.workers,
            progress and run.ranks.is_main,
            run.meta_base["dataset_hash"],
        ).folder
        return CachedViews(folder, stage.max_views, shuffle=draws > stage.max_views)
    if run.train_set.n_views != stage.max_views:
        run.train_set = make_dataset(cfg, "train", stage.max_views, train=True, augment=cfg.augment)
    return run.train_set


def make_ema(model: nn.Module, decay: float):
    """The exponential moving average of ``model``'s weights and BatchNorm statistics
    (``torch.optim.swa_utils.AveragedModel``; its first update copies the weights), or None for ``decay`` 0."""
    if not decay:
        return None
    if not 0.0 < decay < 1.0:
        raise P2VError(f"the weight average's decay must lie in (0, 1), got {decay}")
    from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

    return AveragedModel(unwrap(model), multi_avg_fn=get_ema_multi_avg_fn(decay), use_buffers=True)


def _run_stage(run: _Run, si: int, first_epoch: int, resume_state: dict[str, Any] | None, progress: bool) -> None:
    """One stage of the schedule from ``first_epoch``: optimizer, learning rate, weight average, epochs, checkpoints.

    With ``cfg.ema_decay`` the model that is validated and saved as ``best`` is the running
    average of the weights (one per stage, from the stage's first step); ``last`` keeps the
    trained weights with the average beside them in the training state, so a resume goes on
    with both.
    """
    from tqdm import tqdm

    cfg, stage = run.cfg, run.cfg.stages[si]
    params = set_stage_mode(run.model, stage)
    # A DDP wrapper per stage: it registers the parameters that train in this stage.
    net = run.model
    if run.ranks.distributed:
        # Only a stage that bypasses the fusion leaves trainable parameters unused (Pix2Vox++'s
        # stage 1); elsewhere the search for them is a wasted graph traversal per step. The
        # gradients are the buckets' views, in the layout the backward makes (no copies).
        net = wrap_ddp(run.model, run.device, _bypassed_parameters(run.model, stage), torch.bfloat16 if run.use_bf16 else None)
    opt = torch.optim.Adam(params, lr=stage.lr, betas=(0.9, 0.999))
    sched = LRSchedule(opt, stage)
    ema = make_ema(run.model, cfg.ema_decay)
    if resume_state is not None:
        opt.load_state_dict(resume_state["opt_state"])
        sched.load_state_dict(resume_state["sched_state"])
        if ema is not None and resume_state.get("ema_state") is not None:
            ema.load_state_dict(resume_state["ema_state"])
    scored = run.model if ema is None else ema.module
    data = _stage_data(run, si, stage, progress)
    is_last_stage = si == len(cfg.stages) - 1
    for epoch in range(first_epoch, stage.epochs):
        loss, seen, seconds = _run_epoch(run, net, opt, stage, data, epoch, progress, ema)
        run.samples_seen += int(seen)
        val_iou = float("nan")
        if run.val_set is not None and ((epoch + 1) % cfg.val_every == 0 or epoch + 1 == stage.epochs):
            val_iou = validate_sharded(
                scored,
                run.route,
                run.val_set,
                cfg.batch_size,
                cfg.workers,
                cfg.val_views or stage.max_views,
                run.device,
                run.use_bf16,
                run.ranks,
            )
        lr_used = opt.param_groups[0]["lr"]
        sched.step(val_iou)
        row = {
            "leg": run.leg,
            "samples_seen": run.samples_seen,
            "stage": stage.name,
            "epoch": epoch,
            "global_epoch": run.global_epoch,
            "loss": loss,
            "val_iou": val_iou,
            "lr": lr_used,
            "samples_per_s": seen / seconds if seconds > 0 else float("nan"),
            "seconds": seconds,
        }
        run.history.append(row)
        run.curve.append(row)
        # The deployed model is the last stage's: only its epochs compete for "best".
        is_best = is_last_stage and (run.val_set is None or (not math.isnan(val_iou) and val_iou > run.best_iou))
        if is_best:
            run.best_iou, run.best_epoch = val_iou, run.global_epoch
        ends = sched.done and epoch + 1 < stage.epochs  # the plateau schedule ends the stage early
        if run.ranks.is_main:
            tqdm.write(
                f"[{stage.name} {epoch + 1}/{stage.epochs}] loss {loss:.4f}  val IoU@0.3 {val_iou:.4f}  {row['samples_per_s']:.1f} samples/s"
            )
            if ends:
                tqdm.write(f"[{stage.name}] validation IoU at its plateau with lr {lr_used:.2e}: the stage ends after epoch {epoch + 1}")
            _record_epoch(run, si, stage, epoch, row, opt, sched, ema, is_best, ends)
        run.global_epoch += 1
        if ends:
            run.global_epoch += stage.epochs - epoch - 1
            break


def _run_epoch(
    run: _Run, net: nn.Module, opt: torch.optim.Optimizer, stage: Stage, data, epoch: int, progress: bool, ema=None
) -> tuple[float, float, float]:
    """The steps of one epoch; returns the mean loss and the samples seen (over all ranks) and the seconds."""
    from tqdm import tqdm

    cfg, ranks = run.cfg, run.ranks
    seed_everything(_epoch_seed(cfg.seed, run.global_epoch, ranks.rank))  # what is not tied to a sample
    shared_seed = _epoch_seed(cfg.seed, run.global_epoch)  # data order, samples, views: alike on all ranks
    set_stage_mode(run.model, stage)
    samples = SampleSeeded(data, shared_seed)
    drop_last = len(samples) >= cfg.batch_size
    loader = make_loader(samples, cfg.batch_size, cfg.workers, True, shared_seed, ranks.distributed, drop_last, ranks)
    views_gen = views_generator(cfg.seed, run.global_epoch)
    n_steps = len(loader) if cfg.steps_per_epoch is None else min(len(loader), cfg.steps_per_epoch)
    bar = tqdm(total=n_steps, desc=f"{stage.name} {epoch + 1}/{stage.epochs}", disable=not (progress and ranks.is_main), leave=False)
    t0, seen, loss_sum = time.perf_counter(), 0, 0.0
    for step, batch in enumerate(loader):
        if step >= n_steps:
            break
        views = draw_views(stage.max_views, cfg.view_weights, views_gen)
        batch = as_model_dtype(to_device(batch, run.device), run.model)
        if cfg.random_yaw and run.route.needs_cameras:
            batch = yaw_augment(batch, shared_seed)
        opt.zero_grad(set_to_none=True)
        if run.splitter is not None:  # the batch in slices, one thread each (p2v.train.split)
            loss = run.splitter.forward_backward(run.route, net, batch, views, run.device, run.use_bf16)
        else:
            with autocast(run.device, run.use_bf16):
                res = run.route.forward(net, batch, views, with_loss=True)
            res.loss.backward()
            loss = res.loss.detach()
        opt.step()
        if ema is not None:
            ema.update_parameters(unwrap(run.model))
        b = batch["voxels"].shape[0]
        seen += b
        loss_sum += float(loss) * b
        bar.update(1)
        bar.set_postfix(loss=f"{float(loss):.4f}", views=views)
    bar.close()
    loss_sum, seen = all_reduce_sum([loss_sum, float(seen)], ranks)
    return loss_sum / max(seen, 1.0), seen, time.perf_counter() - t0


def _record_epoch(
    run: _Run, si: int, stage: Stage, epoch: int, row: dict[str, Any], opt, sched: LRSchedule, ema, is_best: bool, ends: bool
) -> None:
    """Rank 0: the log row, the resumable checkpoint, and ``best`` (the weight average, with one) when the epoch is the best."""
    import csv

    from p2v.checkpoint import save_checkpoint

    with open(run.out / "log.csv", "a", newline="") as f:
        csv.writer(f).writerow([row[k] for k in LOG_FIELDS])
    meta = {
        **run.meta_base,
        "stage_index": si,
        "stage": stage.name,
        # A stage ended at its plateau is saved as complete: a resume goes on with the next stage.
        "epoch_in_stage": stage.epochs - 1 if ends else epoch,
        "global_epoch": run.global_epoch,
        "metrics": {"val_iou@0.3": row["val_iou"], "loss": row["loss"]},
        "best_val_iou": run.best_iou,
        "best_epoch": run.best_epoch,
        "samples_seen": run.samples_seen,
        "legs": run.legs,
        "curve": run.curve,
    }
    if (epoch + 1) % run.cfg.checkpoint_every == 0 or epoch + 1 == stage.epochs or ends:
        state = {"optimizer": opt.state_dict(), "scheduler": sched.state_dict()}
        if ema is not None:
            state["ema"] = ema.state_dict()
        save_training_state(run.out, run.global_epoch, run.model, meta, state)
    if is_best:
        best_meta = meta if ema is None else {**meta, "weights_average": {"kind": "ema", "decay": run.cfg.ema_decay, "steps": int(ema.n_averaged)}}
        save_checkpoint(run.out / "best", run.model if ema is None else ema.module, best_meta)
