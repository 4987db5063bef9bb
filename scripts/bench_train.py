"""Training benchmark: throughput, data-loader headroom and peak memory, in one run.

1. Training throughput of Pix2Vox++/F 32³, batch 32, samples/s, for the paper's two stages
   as ``p2v train`` runs them: ``single-view`` (everything but the fusion trains, one view)
   and ``multi-view`` (encoder/decoder frozen, fusion trains, 1…5 views per batch; the
   timed steps cycle through 1, 2, 3, 4, 5 views so the rate is the stage's mean). Variants,
   timed interleaved step by step in one process:

   * ``reference``: the official code's way: fp32, eager, NCHW, a Python loop over views.
   * ``auto``: what ``p2v train`` does on this CPU (:mod:`p2v.cpu`'s row: bf16 where it pays,
     channels-last per convolution family; the multi-view stage on the stage-2 cache).
   * ``fp32``: views folded into the batch, channels-last, fp32 (``p2v train --precision fp32``).
   * ``fp32_cl3d``, ``fp32_nchw``: fp32 with the 2-D convolutions in NCHW (3-D ones
     channels-last), and with both in NCHW: the layout choices of the table, measured.
   * ``bf16_all``: plus bf16 autocast everywhere: what :func:`p2v.train.train` does by
     default on a CPU with AVX-512/AMX (or a GPU).
   * ``bf16_encoder``: plus bf16 autocast on the 2-D encoder only (its output is cast back
     to float32; decoder, fusion, refiner and loss stay fp32).
   * ``bf16_frozen``: multi-view stage only: bf16 autocast on the frozen encoder + decoder
     (they take no gradient there, so only their forward runs).

   Synthetic batches (random images and voxels) isolate the model from the loader. Where the
   table says bf16 does not pay (AVX2: 17x slower), the bf16 variants are left out of the
   defaults (named with ``--variants`` they run). Each stage reports its fastest setting.
2. Data loader: samples/s of the real R2N2 training split (``--data``) through the
   project's augmentation, image cache and DataLoader, with 1 and 2 workers, for 1 and 5
   views per sample: a cold epoch, a second epoch the way :func:`p2v.train.train` makes it
   (a fresh DataLoader, so fresh worker processes), and a second epoch with persistent
   workers (their image caches survive). Compared with the training rates above.
3. Peak RSS of one training step (forward, backward, Adam) at 128³, batch 1, for /F and /A,
   each in a fresh subprocess (peak RSS: ``VmHWM``), beside the paper's 2,227 MB and
   3,997 MB.

    python scripts/bench_train.py --data data/r2n2           # docs/results/bench_train_<cpu kind>.json
    python scripts/bench_train.py --skip loader rss --batch-size 16   # training rates only, a few minutes
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from benchlib import CLOCKS, load, machine, set_threads_and_clock
from torch import Tensor, nn

PAPER_MEMORY_MB = {"F": 2227, "A": 3997}
CLOCK = CLOCKS["wall"]
MULTI_VIEW_CYCLE = (1, 2, 3, 4, 5)


def rss_mb() -> float:
    """Peak resident set size of this process so far, MB.

    ``VmHWM`` from ``/proc/self/status`` where it exists: ``getrusage``'s ``ru_maxrss`` keeps
    the high-water mark of the process image an ``exec`` replaced, so a subprocess started
    from a big parent would report the parent's peak. Elsewhere ``ru_maxrss`` (KiB on Linux).
    """
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def current_rss_mb() -> float:
    """Current resident set size, MB (from /proc; peak RSS where /proc is missing)."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        return rss_mb()


# ----------------------------------------------------------------------------- variants


@dataclass(frozen=True)
class Variant:
    """How a training step runs.

    Attributes:
        name: label in the output.
        channels_last: channels-last weights (and so activations) of the 2-D convolutions (and
            of the 3-D ones unless ``channels_last_3d`` says otherwise), as ``TrainConfig.channels_last``.
        bf16: ``"none"``, ``"all"`` (autocast around the whole step's forward, as
            ``TrainConfig.bf16``), ``"encoder"`` (autocast inside the 2-D encoder only) or
            ``"frozen"`` (autocast inside the encoder and decoder, for a stage that freezes them).
        loop_views: the reference's Python loop over views.
        fused_adam: ``torch.optim.Adam(..., fused=True)`` (one kernel for all parameters).
        cached: multi-view stage on the stage-2 cache (:mod:`p2v.train.cache`): the step
            reads decoded context grids instead of images and runs fusion + refiner only
            (what ``p2v train`` does in a frozen stage; the one-off decoding is not timed).
        keep_freed_memory: glibc's malloc keeps freed memory for the next step
            (:func:`p2v.cpu.keep_freed_memory`, as ``p2v train`` on CPUs); set around each of
            the variant's steps, so variants with and without it interleave in one process
            (switching back gives the kept memory back, so a kept variant first runs an untimed
            step after each such switch: its timed steps are the steady state of training).
        batch_split: the batch in this many slices, forward and backward side by side on
            threads (:mod:`p2v.train.split`, ``p2v train --batch-split``; BatchNorm per slice).
    """

    name: str
    channels_last: bool = True
    channels_last_3d: bool | None = None  # None: as channels_last
    bf16: str = "none"
    loop_views: bool = False
    fused_adam: bool = False
    cached: bool = False
    keep_freed_memory: bool = False
    batch_split: int = 1


VARIANTS = {
    "reference": Variant("reference", channels_last=False, loop_views=True),
    "fp32": Variant("fp32"),
    "fp32_keep": Variant("fp32_keep", keep_freed_memory=True),
    "fp32_keep_split2": Variant("fp32_keep_split2", keep_freed_memory=True, batch_split=2),
    "fp32_cached_keep": Variant("fp32_cached_keep", cached=True, keep_freed_memory=True),
    "fp32_cached_keep_split2": Variant("fp32_cached_keep_split2", cached=True, keep_freed_memory=True, batch_split=2),
    "fp32_cl3d": Variant("fp32_cl3d", channels_last=False, channels_last_3d=True),
    "fp32_nchw": Variant("fp32_nchw", channels_last=False),
    "fp32_cached": Variant("fp32_cached", cached=True),
    "bf16_all": Variant("bf16_all", bf16="all"),
    "bf16_encoder": Variant("bf16_encoder", bf16="encoder"),
    "bf16_frozen": Variant("bf16_frozen", bf16="frozen"),
    "bf16_encoder_fused_adam": Variant("bf16_encoder_fused_adam", bf16="encoder", fused_adam=True),
    "bf16_frozen_fused_adam": Variant("bf16_frozen_fused_adam", bf16="frozen", fused_adam=True),
    "bf16_cached": Variant("bf16_cached", bf16="all", cached=True),
    "bf16_keep_split2": Variant("bf16_keep_split2", bf16="all", keep_freed_memory=True, batch_split=2),
    "bf16_cached_keep_split2": Variant("bf16_cached_keep_split2", bf16="all", cached=True, keep_freed_memory=True, batch_split=2),
}


def auto_variant(stage_name: str) -> Variant:
    """What ``p2v train`` runs in this stage on this CPU (:mod:`p2v.cpu`): the multi-view stage on the cache."""
    from p2v.cpu import choices, use_bf16

    device = "cuda" if torch.cuda.is_available() else "cpu"
    row = choices(device)
    bf16 = "all" if use_bf16(device, training=True) else "none"
    keep = device == "cpu" and row.keep_freed_memory_training
    return Variant("auto", row.channels_last_2d_training, row.channels_last_3d_training, bf16, cached=stage_name == "multi-view", keep_freed_memory=keep)


VARIANTS["auto"] = Variant("auto")  # replaced per stage by auto_variant()


def _autocast_forward(forward: Callable[..., Any], device_type: str, *args: Any, **kwargs: Any) -> Any:
    """Run ``forward`` under bf16 autocast and return its tensors in float32."""
    with torch.autocast(device_type, dtype=torch.bfloat16):
        out = forward(*args, **kwargs)
    if isinstance(out, Tensor):
        return out.float()
    return type(out)(o.float() if isinstance(o, Tensor) else o for o in out)


def autocast_submodule(module: nn.Module, device_type: str) -> None:
    """Make ``module`` run its forward under bf16 autocast, returning float32 (in place).

    The override is an instance attribute, so parameters, state-dict keys and
    DistributedDataParallel are unaffected.
    """
    module.forward = functools.partial(_autocast_forward, module.forward, device_type)


def build(variant: Variant, resolution: int, model_variant: str, device: torch.device, seed: int = 0) -> nn.Module:
    """The Pix2Vox++ model for a variant (same initial weights for every variant)."""
    from p2v.models import build_model
    from p2v.train import to_channels_last

    torch.manual_seed(seed)
    model = build_model(model_variant, resolution).to(device)
    cl3d = variant.channels_last if variant.channels_last_3d is None else variant.channels_last_3d
    to_channels_last(model, variant.channels_last, cl3d)
    if variant.bf16 == "encoder":
        autocast_submodule(model.encoder, device.type)
    elif variant.bf16 == "frozen":
        autocast_submodule(model.encoder, device.type)
        autocast_submodule(model.decoder, device.type)
    return model


def _bce(prob: Tensor, gt: Tensor) -> Tensor:
    return F.binary_cross_entropy(prob.float().clamp(1e-7, 1 - 1e-7), gt.float())


def loop_forward_loss(model: nn.Module, images: Tensor, gt: Tensor, views: int) -> Tensor:
    """The reference: encoder + decoder per view in a Python loop, then fusion; the route's loss."""
    coarse, context = [], []
    for i in range(views):
        c, ctx = model.encode_decode(images[:, i])
        coarse.append(c)
        context.append(ctx)
    out = model.fuse_and_refine(torch.stack(coarse, 1).flatten(0, 1), torch.stack(context, 1).flatten(0, 1), views)
    loss = _bce(out.fused, gt)
    if out.volume is not out.fused:
        loss = loss + _bce(out.volume, gt)
    return loss


class Trainer:
    """One model + optimiser in one stage; :meth:`step` is one training step as ``p2v.train.train`` runs it."""

    def __init__(self, variant: Variant, stage_name: str, resolution: int, model_variant: str, device: torch.device, max_views: int):
        from p2v.routes import get_route
        from p2v.train import Stage, set_stage_mode

        if variant.name == "auto":
            variant = auto_variant(stage_name)
        self.variant = variant
        self.device = device
        self.route = get_route("uncalibrated")
        self.model = build(variant, resolution, model_variant, device)
        if stage_name == "single-view":
            self.stage = Stage("single-view", 1, 1, fusion=False)
        else:
            self.stage = Stage("multi-view", 1, max_views, fusion=True, freeze_encoder_decoder=True)
        params = set_stage_mode(self.model, self.stage)
        self.opt = torch.optim.Adam(params, lr=1e-3, betas=(0.9, 0.999), fused=True if variant.fused_adam else None)
        self.splitter = None
        if variant.batch_split > 1:
            from p2v.train.split import BatchSplitter

            self.splitter = BatchSplitter(variant.batch_split)

    def step(self, batch: dict[str, Tensor], views: int) -> float:
        from p2v.train import autocast

        if self.variant.cached:
            if getattr(self, "_context", None) is None:  # decoded once, as the cache is built once per stage
                with torch.inference_mode(), autocast(self.device, self.variant.bf16 != "none"):
                    b, v = batch["images"].shape[:2]
                    self._context = self.model.encode_decode(batch["images"].flatten(0, 1))[1].float().unflatten(0, (b, v)).half()
            batch = {"context": self._context.float(), "voxels": batch["voxels"]}  # read back per step, as CachedViews does
        use_all = self.variant.bf16 == "all"
        if self.splitter is not None:
            self.opt.zero_grad(set_to_none=True)
            loss = self.splitter.forward_backward(self.route, self.model, batch, views, self.device, use_all)
            self.opt.step()
            return float(loss)
        with autocast(self.device, use_all):
            if self.variant.loop_views:
                loss = loop_forward_loss(self.model, batch["images"], batch["voxels"], views)
            else:
                loss = self.route.forward(self.model, batch, views, with_loss=True).loss
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        return float(loss.detach())


def synthetic_batch(batch_size: int, views: int, resolution: int, device: torch.device, seed: int = 0) -> dict[str, Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "images": torch.randn(batch_size, views, 3, 224, 224, generator=g).to(device),
        "voxels": (torch.rand(batch_size, resolution, resolution, resolution, generator=g) < 0.2).float().to(device),
    }


def bench_throughput(
    variants: list[str], stage_name: str, batch_size: int, steps: int, device: torch.device, max_views: int, progress: bool
) -> dict[str, Any]:
    """samples/s of each variant in one stage, timed step by step in turn (interleaved).

    ``steps``: timed steps (single-view) or cycles of 1..``max_views`` views (multi-view).
    """
    from tqdm import tqdm

    from p2v.cpu import keep_freed_memory

    trainers = {v: Trainer(VARIANTS[v], stage_name, 32, "F", device, max_views) for v in variants}
    cycle = (1,) if stage_name == "single-view" else MULTI_VIEW_CYCLE[:max_views]
    batch = synthetic_batch(batch_size, max(cycle), 32, device)
    for tr in trainers.values():  # warm-up: oneDNN primitive creation, allocator
        keep_freed_memory(tr.variant.keep_freed_memory)
        for v in sorted({cycle[0], cycle[-1]}):
            tr.step(batch, v)
    times: dict[str, list[float]] = {v: [] for v in variants}
    views_seen: dict[str, int] = {v: 0 for v in variants}
    n = steps * len(cycle) if len(cycle) > 1 else steps
    keep_freed_memory(False)
    kept, warm = False, set()
    for i in tqdm(range(n), desc=f"train {stage_name}", disable=not progress, leave=False):
        views = cycle[i % len(cycle)]
        for v, tr in trainers.items():
            if kept and not tr.variant.keep_freed_memory:
                keep_freed_memory(False)  # gives back what every kept variant kept (all threads' heaps)
                warm.clear()
            elif tr.variant.keep_freed_memory and not kept:
                keep_freed_memory(True)
            kept = tr.variant.keep_freed_memory
            if kept and v not in warm:  # steady state: its kept memory was given back since its last step
                tr.step(batch, views)  # untimed: grows the heap(s) again
                warm.add(v)
            t0 = CLOCK()
            tr.step(batch, views)
            times[v].append(CLOCK() - t0)
            views_seen[v] += views
    keep_freed_memory(False)
    out: dict[str, Any] = {"batch_size": batch_size, "views_per_step": list(cycle), "timed_steps": n}
    out["auto_variant"] = vars(auto_variant(stage_name))
    for v in variants:
        ts = times[v]
        out[v] = {
            "samples_per_s": batch_size * len(ts) / sum(ts),
            "step_s_min": min(ts),
            "step_s_median": statistics.median(ts),
            "step_s_max": max(ts),
            "images_per_s": batch_size * views_seen[v] / sum(ts),
        }
    candidates = [v for v in variants if v != "reference"]
    if candidates:
        out["fastest"] = max(candidates, key=lambda v: out[v]["samples_per_s"])
    ref = out.get("reference", {}).get("samples_per_s")
    for v in variants:
        if ref:
            out[v]["speedup_vs_reference"] = out[v]["samples_per_s"] / ref
        if "fp32" in out and v != "fp32":
            out[v]["speedup_vs_fp32"] = out[v]["samples_per_s"] / out["fp32"]["samples_per_s"]
    out["load"] = load()
    return out


# ----------------------------------------------------------------------------- data loader


def bench_loader(
    data: str, views_list: list[int], workers_list: list[int], batch_size: int, max_batches: int | None, progress: bool
) -> dict[str, Any]:
    """samples/s of the training DataLoader: cold epoch, train.py's second epoch, persistent workers."""
    from torch.utils.data import DataLoader
    from tqdm import tqdm

    from p2v.data.r2n2 import collate
    from p2v.train import TrainConfig, _worker_init, make_dataset, make_loader

    out: dict[str, Any] = {}

    def drain(it: Iterator[Any], n: int, desc: str) -> float:
        t0 = time.perf_counter()
        seen = 0
        for b, batch in enumerate(tqdm(it, total=n, desc=desc, disable=not progress, leave=False)):
            seen += batch["images"].shape[0]
            if b + 1 >= n:
                break
        return seen / (time.perf_counter() - t0)

    for views in views_list:
        cfg = TrainConfig(data=data, out="", cache_images=True, batch_size=batch_size)
        ds = make_dataset(cfg, "train", views, train=True, augment=True)
        n = min(len(ds), (max_batches or len(ds) // batch_size) * batch_size)
        e = {}
        for label in ("cold", "warm"):  # the second pass finds the views it drew before in the cache
            torch.manual_seed(0)
            t0 = time.thread_time()
            for s0 in range(0, n - batch_size + 1, batch_size):
                collate([ds[i] for i in range(s0, s0 + batch_size)])
            e[f"{label}_cache_samples_per_cpu_s"] = (n // batch_size) * batch_size / (time.thread_time() - t0)
        e["note"] = "one process, no DataLoader: samples per second of CPU time (what one worker can deliver on an idle core)"
        e["cache_hit_rate"] = ds.cache.hits / max(ds.cache.hits + ds.cache.misses, 1) if ds.cache is not None else None
        out[f"views_{views}_in_process"] = e
        cold, warm = e["cold_cache_samples_per_cpu_s"], e["warm_cache_samples_per_cpu_s"]
        print(f"loader {views} views in process: cold {cold:.0f}  warm {warm:.0f} samples per CPU second", flush=True)
        for workers in workers_list:
            cfg = TrainConfig(data=data, out="", cache_images=True, workers=workers, batch_size=batch_size)
            ds = make_dataset(cfg, "train", views, train=True, augment=True)
            n = len(ds) // batch_size
            if max_batches:
                n = min(n, max_batches)
            e: dict[str, Any] = {"samples": n * batch_size, "dataset_size": len(ds)}
            # train.py: a fresh DataLoader every epoch (persistent_workers=False): each epoch's
            # workers start from the main process's (empty) cache.
            label = f"loader {views}v {workers}w"
            e["cold_epoch_samples_per_s"] = drain(iter(make_loader(ds, batch_size, workers, True, 0, False, True)), n, f"{label} cold")
            e["second_epoch_samples_per_s"] = drain(iter(make_loader(ds, batch_size, workers, True, 1, False, True)), n, f"{label} epoch 2")
            if workers > 0:
                pl = DataLoader(
                    ds,
                    batch_size=batch_size,
                    shuffle=True,
                    num_workers=workers,
                    collate_fn=collate,
                    drop_last=True,
                    generator=torch.Generator().manual_seed(2),
                    worker_init_fn=_worker_init,
                    persistent_workers=True,
                )
                drain(iter(pl), n, f"{label} persistent, fill")
                e["persistent_second_epoch_samples_per_s"] = drain(iter(pl), n, f"{label} persistent")
                del pl
            e["load"] = load()
            out[f"views_{views}_workers_{workers}"] = e
            rates = "  ".join(f"{k} {v:.0f}" for k, v in e.items() if k.endswith("per_s"))
            print(f"loader {views} views, {workers} workers: {rates}", flush=True)
    return out


def loader_ratios(train: dict[str, Any], loader: dict[str, Any], max_views: int) -> dict[str, Any]:
    """Each loader rate over the fastest training variant's rate, per stage.

    ``p2v train`` loads one view per sample in the single-view stage (``views_1`` rows) and
    ``max_views`` in the multi-view stage.
    """
    out: dict[str, Any] = {}
    for stage, views in (("single-view", (1,)), ("multi-view", (max_views,))):
        if stage not in train:
            continue
        rates = {v: r["samples_per_s"] for v, r in train[stage].items() if isinstance(r, dict) and "samples_per_s" in r}
        best = max(rates, key=rates.get)
        e: dict[str, Any] = {"fastest_variant": best, "training_samples_per_s": rates[best]}
        for key, row in loader.items():
            if any(key.startswith(f"views_{v}_") for v in views):
                for k, val in row.items():
                    if isinstance(val, float) and "samples_per" in k:
                        e[f"{key}/{k}"] = val / rates[best]
        out[stage] = e
    return out


# ----------------------------------------------------------------------------- peak memory


def rss_child(model_variant: str, resolution: int, variant_name: str) -> dict[str, Any]:
    """In this (fresh) process: one single-view training step at ``resolution``³, batch 1."""
    import gc

    device = torch.device("cpu")
    before_model = current_rss_mb()
    tr = Trainer(VARIANTS[variant_name], "single-view", resolution, model_variant, device, 1)
    batch = synthetic_batch(1, 1, resolution, device)
    gc.collect()
    after_model = current_rss_mb()
    t0 = time.perf_counter()
    tr.step(batch, 1)
    seconds = time.perf_counter() - t0
    return {
        "model": f"Pix2Vox++/{model_variant} {resolution}^3",
        "variant": variant_name,
        "batch_size": 1,
        "stage": "single-view (everything but the fusion trains)",
        "parameters": sum(p.numel() for p in tr.model.parameters()),
        "rss_before_model_mb": before_model,
        "rss_after_model_mb": after_model,
        "peak_rss_mb": rss_mb(),
        "step_seconds": seconds,
        "paper_mb": PAPER_MEMORY_MB[model_variant],
    }


def bench_rss(variants: list[str], model_variants: list[str], resolution: int) -> dict[str, Any]:
    """Peak RSS of one training step per model and variant, each in a fresh subprocess."""
    out: dict[str, Any] = {}
    for mv in model_variants:
        for vn in variants:
            threads = str(torch.get_num_threads())
            cmd = [sys.executable, os.path.abspath(__file__), "--rss-child", mv, str(resolution), vn, "--threads", threads]
            env = dict(os.environ)
            root = str(Path(__file__).resolve().parents[1])
            env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
            proc = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
            if proc.returncode != 0:
                out[f"{mv}_{vn}"] = {"error": proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else f"exit {proc.returncode}"}
            else:
                out[f"{mv}_{vn}"] = json.loads(proc.stdout.strip().splitlines()[-1])
            r = out[f"{mv}_{vn}"]
            if "peak_rss_mb" in r:
                msg = f"{r['peak_rss_mb']:.0f} MB (model built: {r['rss_after_model_mb']:.0f} MB; paper {r['paper_mb']} MB)"
            else:
                msg = r["error"]
            print(f"peak RSS {mv}{resolution} {vn}: {msg}", flush=True)
    out["load"] = load()
    return out


# ----------------------------------------------------------------------------- main


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=None, help="JSON file to write (default: docs/results/bench_train_<cpu kind>.json)")
    ap.add_argument("--data", default=None, help="R2N2-layout data root for the loader benchmark (train split); omitted: no loader rows")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--steps", type=int, default=3, help="timed single-view steps per variant")
    ap.add_argument("--cycles", type=int, default=1, help="timed multi-view cycles (of 1..max-views views, one step each) per variant")
    ap.add_argument("--max-views", type=int, default=5, help="multi-view stage: 1..max-views views per batch (p2v train's default 5)")
    single = ["reference", "auto", "fp32", "fp32_keep", "fp32_keep_split2", "fp32_cl3d", "fp32_nchw", "bf16_all", "bf16_encoder", "bf16_keep_split2"]
    multi = ["reference", "auto", "fp32", "fp32_cached", "fp32_cached_keep", "fp32_cached_keep_split2", "bf16_all", "bf16_frozen", "bf16_cached", "bf16_cached_keep_split2"]
    ap.add_argument("--variants", nargs="+", default=None, choices=sorted(VARIANTS), help=f"single-view stage variants (default {single})")
    ap.add_argument("--multi-view-variants", nargs="+", default=None, choices=sorted(VARIANTS), help=f"default {multi}")
    ap.add_argument("--stages", nargs="+", default=["single-view", "multi-view"], choices=["single-view", "multi-view"])
    ap.add_argument("--loader-views", type=int, nargs="+", default=[1, 5])
    ap.add_argument("--loader-workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--loader-batches", type=int, default=None, help="batches per loader epoch (default: the whole split)")
    ap.add_argument("--rss-models", nargs="+", default=["F", "A"], choices=["F", "A"])
    ap.add_argument("--rss-variants", nargs="+", default=None, choices=sorted(VARIANTS), help="default: fp32 and bf16_all")
    ap.add_argument("--rss-resolution", type=int, default=128, choices=[32, 64, 128])
    ap.add_argument("--skip", nargs="*", default=[], choices=["train", "loader", "rss"])
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default, one per core)")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument(
        "--clock",
        choices=sorted(CLOCKS),
        default="wall",
        help="training steps: wall (needs an idle machine) or thread (CPU time of the calling thread; with --threads 1"
        " a load-insensitive measure). Loader rates are always wall-clock, plus an in-process CPU-time row.",
    )
    ap.add_argument("--rss-child", nargs=3, metavar=("VARIANT", "RES", "HOW"), help=argparse.SUPPRESS)
    args = ap.parse_args()

    global CLOCK
    CLOCK = set_threads_and_clock(ap, args.threads, args.clock)
    if args.rss_child:
        mv, res, how = args.rss_child
        print(json.dumps(rss_child(mv, int(res), how)))
        return

    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    progress = not args.no_progress
    from p2v.cpu import cpu_kind, use_bf16

    # Where bf16 does not pay (p2v.cpu), its variants are left out unless named.
    slow_bf16 = not use_bf16(device, training=True)
    skipped: list[str] = []

    def defaults(given: list[str] | None, default: list[str]) -> list[str]:
        if given is not None:
            return given
        keep = [v for v in default if not (slow_bf16 and VARIANTS[v].bf16 != "none")]
        skipped.extend(v for v in default if v not in keep and v not in skipped)
        return keep

    args.variants = defaults(args.variants, single)
    args.multi_view_variants = defaults(args.multi_view_variants, multi)
    args.rss_variants = defaults(args.rss_variants, ["fp32", "bf16_all"])
    if args.out is None:
        args.out = str(Path(__file__).resolve().parents[1] / "docs" / "results" / f"bench_train_{cpu_kind()}.json")
    results: dict[str, Any] = {
        "machine": machine(device),
        "skipped_variants": {"variants": skipped, "why": "bf16 does not pay on this CPU kind (p2v.cpu); name them with --variants"} if skipped else None,
        "device": torch.cuda.get_device_name() if device.type == "cuda" else platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "clock": args.clock,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "load_start": load(),
        "variants": {k: vars(v) if hasattr(v, "__dict__") else str(v) for k, v in VARIANTS.items()},
    }

    def save() -> None:
        with open(args.out, "w") as fh:
            json.dump(results, fh, indent=2)

    if "train" not in args.skip:
        results["train"] = {}
        for stage in args.stages:
            variants = args.variants if stage == "single-view" else args.multi_view_variants
            steps = args.steps if stage == "single-view" else args.cycles
            r = bench_throughput(variants, stage, args.batch_size, steps, device, args.max_views, progress)
            results["train"][stage] = r
            parts = []
            for v in variants:
                x = r[v]
                ratio = f" (x{x['speedup_vs_reference']:.2f})" if "speedup_vs_reference" in x else ""
                parts.append(f"{v} {x['samples_per_s']:.1f}/s{ratio}")
            print(f"train {stage}: " + "  ".join(parts) + f"  fastest {r.get('fastest')}  load {r['load'][0]}", flush=True)
            save()
    if args.data and "loader" not in args.skip:
        results["loader"] = bench_loader(args.data, args.loader_views, args.loader_workers, args.batch_size, args.loader_batches, progress)
        results["loader_over_fastest_training"] = loader_ratios(results.get("train", {}), results["loader"], args.max_views)
        save()
    if "rss" not in args.skip:
        results["peak_rss_train_step"] = bench_rss(args.rss_variants, args.rss_models, args.rss_resolution)
    results["load_end"] = load()
    save()
    print(f"wrote {args.out}")


if __name__ == "__main__":
    with contextlib.suppress(KeyboardInterrupt):
        main()
