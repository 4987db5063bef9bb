"""Inference benchmark: the fast path against a naive reference, measured in one run.

Reference (how the official code runs): fp32, eager, NCHW, a Python loop over views through
the per-view part (Pix2Vox++: encoder + decoder; LSM: encoder + unprojection + per-view 3-D
block), then fusion (and refiner / 3-D U-Net) once. Fast path (``p2v.models.inference``):
views folded into the batch, ``inference_mode``, BatchNorm folded into the convolutions,
channels-last, bf16 autocast with bf16-stored weights where the CPU has AVX-512-BF16/AMX
(or a GPU), the decoder's 2³-input transposed convolution as a matrix product, and the
concatenation-free multi-scale context-aware fusion. ``--compile`` adds ``torch.compile``
(inductor, weight freezing) of that fast path and reports its compile time per view count.

Rows: Pix2Vox++/F 32³ (``F32``), /A 32³ (``A32``), /F 128³ (``F128``) with random weights,
and LSM-Ctx-Fusion 32³ (``LSM32``) with random weights, at 1/2/4/8 views. All timings of a
row are interleaved (reference, fast, compiled, reference, ...) so that a change in machine
load hits them alike; min/median/max are reported with the load average. F32 also gets a
thread sweep of the fast path. The accuracy guard runs the bundled (or ``--model``)
Pix2Vox++/F 32³ weights over the test split of ``--data`` and compares the mean IoU@0.3 of
the fast (and compiled) path with fp32. The eval guard does the same through
``p2v.evaluate.evaluate`` for both routes (bundled Pix2Vox++/F and LSM-Ctx-Fusion, or
``--model`` / ``--lsm-model``): the numbers ``p2v eval`` prints, fp32 against its default.

``--ablate`` (F32) times the parts of the fast path (encoder, decoder, fusion) and the fast
path with each of this CPU's choices (:mod:`p2v.cpu`) undone in turn, interleaved: the
measurements the decision table rests on. The JSON records the CPU model, ISA and kind.

    python scripts/bench.py --data data/r2n2 [--compile]          # docs/results/bench_inference_<kind>.json
    python scripts/bench.py --configs F32 LSM32 --views 1 2 4 8 --ablate   # a few minutes
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from benchlib import CLOCKS, load, machine, set_threads_and_clock
from torch import Tensor, nn

LARGE = ("A32", "F128")


def summary(ts: list[float]) -> dict[str, Any]:
    """min/median/max of milliseconds."""
    return {"min_ms": min(ts), "median_ms": statistics.median(ts), "max_ms": max(ts), "repeats": len(ts)}


def sync() -> None:
    if torch.cuda.is_available():
        torch.cuda.synchronize()


CLOCK = CLOCKS["wall"]


def time_interleaved(fns: dict[str, Callable[[], Any]], repeats: int, warmup: int = 1) -> dict[str, dict[str, Any]]:
    """Time every function ``repeats`` times, round-robin, after ``warmup`` untimed calls each."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    sync()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = CLOCK()
            fn()
            sync()
            times[k].append((CLOCK() - t0) * 1000)
    return {k: summary(v) for k, v in times.items()}


# ----------------------------------------------------------------------------- reference forwards


def naive_forward(model: nn.Module, images: Tensor) -> Tensor:
    """Pix2Vox++ the official code's way: a Python loop over views through encoder and decoder."""
    v = images.shape[1]
    coarse, context = [], []
    for i in range(v):
        c, ctx = model.encode_decode(images[:, i])
        coarse.append(c)
        context.append(ctx)
    coarse_t = torch.stack(coarse, 1).flatten(0, 1)
    context_t = torch.stack(context, 1).flatten(0, 1)
    return model.fuse_and_refine(coarse_t, context_t, v).volume


def naive_lsm_forward(
    model: nn.Module, images: Tensor, K: Tensor, R: Tensor, t: Tensor, size: Tensor, translate: Tensor, scale: Tensor
) -> Tensor:
    """LSM with a Python loop over views through encoder, unprojection and per-view 3-D block."""
    from lsm_fusion.unproject import grid_centers, unproject_features

    cfg = model.config
    v = images.shape[1]
    centers = grid_centers(translate.float(), scale.float(), cfg.resolution)
    grids = []
    for i in range(v):
        feats = model.encoder(images[:, i])
        g = unproject_features(
            feats, K[:, i], R[:, i], t[:, i], size[:, i], centers, depth_channel=cfg.depth_channel, validity_channel=cfg.validity_channel
        )
        grids.append(model.view_block(g))
    fused, _ = model.fuse(torch.stack(grids, 1).flatten(0, 1), v)
    return torch.sigmoid(model.unet3d(fused))


# ----------------------------------------------------------------------------- rows


def lsm_inputs(views: int, device: torch.device) -> tuple[Tensor, ...]:
    """Random images and R2N2 cameras of ``views`` views around the object, one sample."""
    import numpy as np

    from calib.cameras import r2n2_cameras

    meta = np.array([[360.0 * i / views, 27, 0, 0.8, 25] for i in range(views)])
    c = r2n2_cameras(meta, 224)
    return (
        torch.randn(1, views, 3, 224, 224, device=device),
        c.K[None].float().to(device),
        c.R[None].float().to(device),
        c.t[None].float().to(device),
        c.size[None].float().to(device),
        torch.full((1, 3), -0.5, device=device),
        torch.ones(1, device=device),
    )


def agreement(a: Tensor, b: Tensor, threshold: float = 0.3) -> dict[str, float]:
    """Max |a - b| and the IoU of the two occupancy masks at ``threshold``."""
    a, b = a.float(), b.float()
    ma, mb = a >= threshold, b >= threshold
    inter, union = (ma & mb).sum(), (ma | mb).sum()
    return {"max_abs_diff": float((a - b).abs().max()), "iou@0.3_agreement": float(inter / union.clamp(min=1)) if union else 1.0}


def prepare_fast(model: nn.Module, use_bf16: bool, device: torch.device, **overrides: Any) -> nn.Module:
    """The fast path as the commands build it (this CPU's layouts and fusion form, :mod:`p2v.cpu`), on a copy;
    ``overrides``: arguments of :func:`~p2v.models.inference.prepare_for_inference` to change."""
    from p2v.cpu import choices, use_int8
    from p2v.models.inference import prepare_for_inference, use_int8_encoder

    row = choices(device)
    kw: dict[str, Any] = {
        "bf16": use_bf16,
        "channels_last": (row.channels_last_2d_inference, row.channels_last_3d_inference),
        "fusion_channel_block": row.fusion_channel_block,
    }
    # the int8 encoder where this CPU's row takes it (the bundled Pix2Vox++/F carries its ranges; the random
    # weights here are calibrated on the example's views)
    int8 = overrides.pop("int8", use_int8(device) and not use_bf16)
    int8_fusion = overrides.pop("int8_fusion", use_int8(device) and not use_bf16)
    kw.update(overrides)
    fast = prepare_for_inference(copy.deepcopy(model), **kw)
    from p2v.models import quantized as Q

    example = Q.example_images(2).to(device) if (int8 or int8_fusion) and hasattr(fast, "encode_decode") else None
    if int8:
        use_int8_encoder(fast, model)
        if example is not None and Q.int8_decoder_names(fast):
            # and the decoder's transposed convolutions, their ranges measured on the example's views
            from p2v.models.inference import use_int8_decoder

            use_int8_decoder(fast, Q.decoder_ranges(fast, example))
    if int8_fusion and example is not None:
        # Pix2Vox++'s fusion in int8 too, its ranges measured on the example's views (the bundled
        # checkpoint stores them: scripts/calibrate_int8.py)
        from p2v.models.inference import FastMultiScaleContextFusion, use_int8_fusion

        if isinstance(getattr(fast, "fusion", None), FastMultiScaleContextFusion):
            use_int8_fusion(fast, Q.calibrate_fusion(fast, example))
    elif int8_fusion and hasattr(fast, "unet3d"):
        # the calibrated route's fusion and 3³ convolutions (per-view block, 3-D U-Net) in int8, as the
        # bundled checkpoint has them; these random weights' ranges measured on the benchmark's own inputs
        from p2v.models.inference import use_int8_conv3d, use_int8_fusion

        keys = ("images", "K", "R", "t", "image_size", "grid_translate", "grid_scale")
        ranges = Q.calibrated_ranges(fast, [dict(zip(keys, lsm_inputs(v, device))) for v in (1, 2, 4, 8)])
        use_int8_conv3d(fast, ranges["conv3d"])
        if ranges["fusion"] is not None:
            use_int8_fusion(fast, ranges["fusion"])
    return fast


def _volume(m: nn.Module, inputs: tuple[Tensor, ...], bf16: bool) -> Tensor:
    with torch.inference_mode(), torch.autocast(inputs[0].device.type, dtype=torch.bfloat16, enabled=bf16):
        out = m(*inputs)
        return out if isinstance(out, Tensor) else out.volume


def bench_row(
    name: str, views: list[int], repeats: int, use_bf16: bool, device: torch.device, do_compile: bool, compile_mode: str | None
) -> dict[str, Any]:
    """Reference vs fast (vs compiled) of one configuration at every view count."""
    from lsm_fusion import LSMConfig, LSMFusionNet
    from p2v.models import build_model
    from p2v.models.inference import compile_for_inference

    entry: dict[str, Any] = {"load_before": load()}
    lsm = name.startswith("LSM")
    if lsm:
        cfg = LSMConfig(encoder="resnet", fusion="mctx", grid_channels=16, unet3d_channels=(16, 32, 64))
        model = LSMFusionNet(cfg).eval().to(device)
        entry["model"] = "LSM-Ctx-Fusion " + json.dumps(cfg.to_dict())
    else:
        model = build_model(name[0], int(name[1:])).eval().to(device)
        entry["model"] = f"Pix2Vox++/{name[0]} {name[1:]}^3"
    entry["parameters"] = sum(p.numel() for p in model.parameters())
    from p2v.cpu import int8_available, int8_over_bf16, use_int8

    # what the commands run: Pix2Vox++ at a resolution where the table prefers int8 to bf16 takes its int8 forms
    over = not lsm and use_bf16 and int8_over_bf16(device, int(name[1:]))
    fast_bf16 = use_bf16 and not over
    entry["fast_form"] = "bf16" if fast_bf16 else "int8" if over or (use_int8(device) and not use_bf16) else "fp32"
    t0 = time.perf_counter()
    fast = prepare_fast(model, fast_bf16, device, **({"int8": True, "int8_fusion": True} if over else {}))
    entry["prepare_seconds"] = time.perf_counter() - t0
    compiled = compile_for_inference(fast, compile_mode) if do_compile else None
    # where bf16 pays, the other form too, interleaved: the int8 forms (as P2V_PRECISION=int8 runs them,
    # float32 around them) beside a bf16 fast path, bf16 beside an int8 one
    other, other_form = None, None
    if use_bf16 and device.type == "cpu" and int8_available():
        other_form = "bf16" if over else "int8"
        other = prepare_fast(model, True, device) if over else prepare_fast(model, False, device, int8=True, int8_fusion=True)
    entry["other_form"] = other_form
    for v in views:
        inputs = lsm_inputs(v, device) if lsm else (torch.randn(1, v, 3, 224, 224, device=device),)

        def ref(inputs: tuple[Tensor, ...] = inputs) -> Tensor:
            with torch.no_grad():
                return naive_lsm_forward(model, *inputs) if lsm else naive_forward(model, *inputs)

        def fst(m: nn.Module = fast, inputs: tuple[Tensor, ...] = inputs) -> Tensor:
            return _volume(m, inputs, fast_bf16)

        e: dict[str, Any] = {}
        fns: dict[str, Callable[[], Any]] = {"reference": ref, "fast": fst}
        if other is not None:
            fns[other_form] = lambda m=other, inputs=inputs: _volume(m, inputs, other_form == "bf16")
        if compiled is not None:
            t0 = time.perf_counter()
            fst(compiled)
            e["compile_seconds"] = time.perf_counter() - t0
            fns["compiled"] = lambda: fst(compiled)
        e.update(time_interleaved(fns, repeats))
        e["speedup_median"] = e["reference"]["median_ms"] / e["fast"]["median_ms"]
        e["speedup_min"] = e["reference"]["min_ms"] / e["fast"]["min_ms"]
        if compiled is not None:
            e["speedup_compiled_median"] = e["reference"]["median_ms"] / e["compiled"]["median_ms"]
        a = ref()
        e["fast_vs_fp32"] = agreement(a, fst())
        if compiled is not None:
            e["compiled_vs_fp32"] = agreement(a, fst(compiled))
        if other is not None:
            e[f"speedup_{other_form}_median"] = e["reference"]["median_ms"] / e[other_form]["median_ms"]
            e[f"{other_form}_vs_fp32"] = agreement(a, _volume(other, inputs, other_form == "bf16"))
        e["load"] = load()
        entry[str(v)] = e
        line = f"{name} {v} views: ref {e['reference']['median_ms']:.1f} ms  fast {e['fast']['median_ms']:.1f} ms"
        line += f"  x{e['speedup_median']:.2f}"
        if compiled is not None:
            line += f"  compiled {e['compiled']['median_ms']:.1f} ms x{e['speedup_compiled_median']:.2f}"
            line += f" (compile {e['compile_seconds']:.1f} s)"
        if other is not None:
            line += f"  ({entry['fast_form']}; {other_form} {e[other_form]['median_ms']:.1f} ms x{e[f'speedup_{other_form}_median']:.2f})"
        print(line + f"  load {e['load'][0]}", flush=True)
    return entry


def thread_sweep(views: list[int], repeats: int, use_bf16: bool, device: torch.device) -> dict[str, Any]:
    """Fast path of F32 at each thread count from 1 to the default, interleaved per view count."""
    from p2v.models import build_model

    fast = prepare_fast(build_model("F", 32).eval().to(device), use_bf16, device)
    default = torch.get_num_threads()
    out: dict[str, Any] = {}
    for v in views:
        x = torch.randn(1, v, 3, 224, 224, device=device)
        fns = {}
        for n in range(1, default + 1):

            def run(n: int = n, x: Tensor = x) -> None:
                torch.set_num_threads(n)
                with torch.inference_mode(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=use_bf16):
                    fast(x)

            fns[f"threads_{n}"] = run
        out[str(v)] = time_interleaved(fns, repeats)
        torch.set_num_threads(default)
        print(f"F32 fast {v} views: " + "  ".join(f"{k} {r['median_ms']:.1f} ms" for k, r in out[str(v)].items()), flush=True)
    torch.set_num_threads(default)
    out["load"] = load()
    return out


def ablation(views: list[int], repeats: int, use_bf16: bool, device: torch.device) -> dict[str, Any]:
    """F32: where the fast path's time goes, and what each of this CPU's choices is worth.

    Per view count, interleaved: the parts of the fast path (encoder, decoder, fusion on the
    decoder's outputs) and the whole fast path as the commands build it (``fast``) and with
    one choice changed: the fusion's channel padding, channels-last of the 2-D or of the
    3-D convolutions, the int8 encoder, the int8 fusion, bf16 (where it does not pay, 1 view
    only: it is slow). Where bf16 is the row's choice, the int8 variants run as
    ``P2V_PRECISION=int8`` does (float32 around the int8 parts) and fp32 at every view count;
    where the table also prefers int8 for Pix2Vox++ 32³ (``int8_over_bf16_resolutions``: AMX),
    ``fast`` is the bf16 path and ``int8_encoder_fusion_True`` what the commands run.
    """
    from p2v.cpu import choices
    from p2v.models import build_model
    from p2v.models.inference import PREPARED

    row = choices(device)
    model = build_model("F", 32).eval().to(device)
    cl = (row.channels_last_2d_inference, row.channels_last_3d_inference)
    variants: dict[str, nn.Module] = {"fast": prepare_fast(model, use_bf16, device)}
    variants[f"fusion_channel_block_{8 if row.fusion_channel_block == 1 else 1}"] = prepare_fast(
        model, use_bf16, device, fusion_channel_block=8 if row.fusion_channel_block == 1 else 1
    )
    variants[f"channels_last_2d_{not cl[0]}"] = prepare_fast(model, use_bf16, device, channels_last=(not cl[0], cl[1]))
    variants[f"channels_last_3d_{not cl[1]}"] = prepare_fast(model, use_bf16, device, channels_last=(cl[0], not cl[1]))
    int8 = bool(getattr(variants["fast"], PREPARED, {}).get("int8_encoder"))
    int8_fusion = bool(getattr(variants["fast"], PREPARED, {}).get("int8_fusion"))
    fp32_variants: set[str] = set()
    if use_bf16 and not int8:
        # where bf16 is this row's choice, int8 as P2V_PRECISION=int8 runs it: float32 around the int8 parts, no autocast
        variants["int8_encoder_True"] = prepare_fast(model, False, device, int8=True, int8_fusion=False)
        variants["int8_encoder_fusion_True"] = prepare_fast(model, False, device, int8=True, int8_fusion=True)
        fp32_variants = {"int8_encoder_True", "int8_encoder_fusion_True"}
    else:
        variants[f"int8_encoder_{not int8}"] = prepare_fast(model, use_bf16, device, int8=not int8)
        variants[f"int8_fusion_{not int8_fusion}"] = prepare_fast(model, use_bf16, device, int8_fusion=not int8_fusion)
    bf16_variant = prepare_fast(model, not use_bf16, device)
    fast = variants["fast"]
    out: dict[str, Any] = {"choices": row.to_dict()}
    for v in views:
        x = torch.randn(1, v, 3, 224, 224, device=device)
        with torch.inference_mode(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=use_bf16):
            feats = fast.encoder(x[0])
            coarse, context = fast.decoder(feats)

        def run(m: nn.Module, bf16: bool = use_bf16, x: Tensor = x) -> None:
            with torch.inference_mode(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
                m(x)

        def part(fn: Callable[[], Any]) -> Callable[[], None]:
            def go() -> None:
                with torch.inference_mode(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=use_bf16):
                    fn()

            return go

        fns: dict[str, Callable[[], Any]] = {k: (lambda m=m, k=k: run(m, use_bf16 and k not in fp32_variants)) for k, m in variants.items()}
        fns["part_encoder"] = part(lambda x=x: fast.encoder(x[0]))
        fns["part_decoder"] = part(lambda feats=feats: fast.decoder(feats))
        fns["part_fusion"] = part(lambda c=context, k=coarse, v=v: fast.fusion(c, k, v))
        if v == 1 or use_bf16:  # fp32 beside bf16 at every view count; bf16 where it does not pay (slow) at 1 view only
            fns[f"bf16_{not use_bf16}"] = lambda: run(bf16_variant, not use_bf16)
        e = time_interleaved(fns, repeats)
        base = e["fast"]["median_ms"]
        for r in e.values():
            r["over_fast"] = r["median_ms"] / base
        out[str(v)] = e
        print(f"F32 ablation {v} views: " + "  ".join(f"{k} {r['median_ms']:.1f}" for k, r in e.items()) + " ms", flush=True)
    out["load"] = load()
    return out


# ----------------------------------------------------------------------------- accuracy guard


def _name(stem: Path, given: str | None) -> str:
    """What the JSON says of a checkpoint: "bundled NAME" or the checkpoint's own name (no machine paths)."""
    return f"bundled {Path(stem).name}" if given is None else Path(stem).name


def accuracy_guard(
    data: str,
    model_stem: str | None,
    views: list[int],
    use_bf16: bool,
    device: torch.device,
    do_compile: bool,
    compile_mode: str | None,
    limit: int | None,
) -> dict[str, Any]:
    """Mean IoU@0.3 on the test split: fp32 (eager, NCHW) vs the fast path (and compiled)."""
    from tqdm import tqdm

    from p2v.checkpoint import load_checkpoint, resolve_model
    from p2v.data.augment import Preprocess
    from p2v.data.r2n2 import R2N2Dataset
    from p2v.metrics import iou
    from p2v.models.inference import compile_for_inference

    stem = resolve_model(model_stem, "uncalibrated")
    model, meta = load_checkpoint(stem, map_location=device)
    fast = prepare_fast(model, use_bf16, device)
    compiled = compile_for_inference(fast, compile_mode) if do_compile else None
    res = model.config.resolution
    out: dict[str, Any] = {"model": _name(stem, model_stem), "model_config": meta.get("model_config"), "split": "test", "threshold": 0.3}
    for v in views:
        ds = R2N2Dataset(data, split="test", n_views=v, resolution=res, preprocess=Preprocess(train=False), random_views=False)
        n = len(ds) if limit is None else min(limit, len(ds))
        scores: dict[str, list[float]] = {"fp32": [], "fast": []}
        if compiled is not None:
            scores["compiled"] = []
        for i in tqdm(range(n), desc=f"accuracy guard, {v} views", leave=False):
            s = ds[i]
            x, gt = s["images"][None].to(device), s["voxels"][None].to(device)
            with torch.inference_mode():
                scores["fp32"].append(float(iou(model(x).volume.float(), gt, thresholds=(0.3,))[0, 0]))
                with torch.autocast(device.type, dtype=torch.bfloat16, enabled=use_bf16):
                    scores["fast"].append(float(iou(fast(x).volume.float(), gt, thresholds=(0.3,))[0, 0]))
                    if compiled is not None:
                        scores["compiled"].append(float(iou(compiled(x).float(), gt, thresholds=(0.3,))[0, 0]))
        e: dict[str, Any] = {"samples": n}
        for k, sc in scores.items():
            e[f"iou_{k}"] = statistics.fmean(sc)
        for k in scores:  # noqa: PLC0206 (the other runs against fp32)
            if k != "fp32":
                e[f"iou_diff_{k}"] = e[f"iou_{k}"] - e["iou_fp32"]
                e[f"iou_max_sample_diff_{k}"] = max(abs(a - b) for a, b in zip(scores[k], scores["fp32"], strict=True))
        e["within_0.002"] = all(abs(e[f"iou_diff_{k}"]) <= 0.002 for k in scores if k != "fp32")
        out[str(v)] = e
        ious = "  ".join(f"{k} {e[f'iou_{k}']:.4f}" for k in scores)
        print(f"accuracy guard {v} views ({n} samples): {ious}  within 0.002: {e['within_0.002']}", flush=True)
    return out


def eval_guard(data: str, route_name: str, model_stem: str | None, views: list[int], limit: int | None) -> dict[str, Any]:
    """What ``p2v eval`` reports (mean IoU@0.3 over the test samples), fp32 against the fast path.

    Both go through :func:`p2v.evaluate.evaluate`: ``fast=False, bf16=False`` runs the
    loaded model as it is in float32, the default config runs it the way ``p2v eval`` does.
    """
    from torch.utils.data import Subset

    from p2v.checkpoint import load_checkpoint, resolve_model
    from p2v.data.augment import Preprocess
    from p2v.data.r2n2 import R2N2Dataset
    from p2v.evaluate import EvalConfig, evaluate
    from p2v.routes import route_for_model

    stem = resolve_model(model_stem, route_name)
    model, meta = load_checkpoint(stem)
    ds = R2N2Dataset(data, split="test", n_views=max(views), resolution=meta["model_config"]["resolution"], preprocess=Preprocess(train=False), random_views=False)
    if limit is not None:
        ds = Subset(ds, range(min(limit, len(ds))))
    route = route_for_model(model, meta["route"])  # as p2v eval: with the uncalibrated prior where the model takes one
    out: dict[str, Any] = {"model": _name(stem, model_stem), "route": meta["route"], "samples": len(ds), "threshold": 0.3}
    summaries = {}
    for name, fast in (("fp32", False), ("fast", True)):
        cfg = EvalConfig(view_counts=tuple(views), fscore=False, workers=1, fast=fast, bf16=fast)
        summaries[name] = evaluate(model, route, ds, cfg, progress=False)
        out[f"seconds_per_sample_{name}"] = summaries[name]["seconds_per_sample"]
    for v in views:
        a, b = (summaries[k]["results"][str(v)]["mean_over_samples"]["iou@0.3"] for k in ("fp32", "fast"))
        out[str(v)] = {"iou_fp32": a, "iou_fast": b, "iou_diff_fast": b - a, "within_0.002": abs(b - a) <= 0.002}
        print(f"eval guard {meta['route']} {v} views ({len(ds)} samples): fp32 {a:.4f}  fast {b:.4f}  diff {b - a:+.5f}", flush=True)
    out["speedup_eval"] = out["seconds_per_sample_fp32"] / out["seconds_per_sample_fast"]
    return out


PAPER_GTX1080TI_MS = {1: 9.93, 2: 13.55, 4: 23.72, 8: 39.02}  # Pix2Vox++/F 32³, the paper's table


def plot_latency(results: dict[str, Any], path: Path) -> Path:
    """Median latency against views: one colour per row, reference dashed, fast solid,
    compiled dotted, and the paper's GPU figure for Pix2Vox++/F 32³; log-log axes."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from p2v.io import atomic_path

    fig = Figure(figsize=(8.0, 4.6), dpi=150)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    styles = {"reference": ("--", "o"), "fast": ("-", "s"), "compiled": (":", "^")}
    views: set[int] = set()
    for k, (name, row) in enumerate(results["configs"].items()):
        colour = f"C{k}"
        for kind, (ls, marker) in styles.items():
            pts = sorted((int(v), e[kind]["median_ms"]) for v, e in row.items() if v.isdigit() and kind in e)
            if pts:
                views.update(v for v, _ in pts)
                ax.plot(*zip(*pts), linestyle=ls, marker=marker, color=colour, markersize=4, label=f"{name} {kind}")
    if "F32" in results["configs"]:
        pts = sorted(PAPER_GTX1080TI_MS.items())
        ax.plot(*zip(*pts), linestyle="-", marker="*", color="black", linewidth=0.8, label="F32, paper (GTX 1080 Ti)")
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ticks = sorted(views)
    ax.set_xticks(ticks, [str(t) for t in ticks])
    ax.minorticks_off()
    ax.set_xlabel("number of views")
    ax.set_ylabel("median ms per object")
    ax.set_title(f"Inference latency, {results['threads']} thread(s), {results['clock']} clock")
    ax.grid(True, alpha=0.35)
    ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=7, frameon=False)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return path


# ----------------------------------------------------------------------------- main


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=None, help="JSON file to write (default: docs/results/bench_inference_<cpu kind>.json)")
    ap.add_argument(
        "--precision", choices=["auto", "fp32", "bf16"], default="auto", help="fast path dtype: auto = what p2v.cpu chose for this CPU"
    )
    ap.add_argument("--ablate", action="store_true", help="F32: time the fast path's parts and each CPU choice undone (p2v.cpu)")
    ap.add_argument("--views", type=int, nargs="+", default=[1, 2, 4, 8])
    ap.add_argument("--repeats", type=int, default=10, help="timed runs per view count (F32, LSM32)")
    ap.add_argument("--repeats-large", type=int, default=3, help="timed runs per view count for A32 and F128")
    ap.add_argument("--configs", nargs="+", default=["F32", "A32", "F128", "LSM32"], choices=["F32", "A32", "F128", "LSM32"])
    ap.add_argument("--compile", action="store_true", help="also time torch.compile of the fast path (compile time reported)")
    ap.add_argument("--compile-configs", nargs="+", default=["F32"], help="rows to compile with --compile (default F32)")
    ap.add_argument("--compile-mode", default=None, help="torch.compile mode, e.g. max-autotune-no-cudagraphs")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default, one per core)")
    ap.add_argument("--no-thread-sweep", action="store_true", help="skip the F32 thread sweep")
    ap.add_argument(
        "--clock",
        choices=sorted(CLOCKS),
        default="wall",
        help="wall: elapsed time (the number that matters, needs an idle machine); thread: CPU time of the"
        " calling thread, with --threads 1 a load-insensitive measure for a busy machine",
    )
    ap.add_argument("--data", default=None, help="R2N2-layout data root for the accuracy guard (test split)")
    ap.add_argument("--model", default=None, help="Pix2Vox++ checkpoint for the guard (default: the bundled F 32³ weights)")
    ap.add_argument("--guard-views", type=int, nargs="+", default=[1, 8])
    ap.add_argument("--guard-limit", type=int, default=None, help="first N test samples only")
    ap.add_argument("--lsm-model", default=None, help="LSM checkpoint for the calibrated guard (default: the bundled LSM-Ctx-Fusion)")
    ap.add_argument("--no-eval-guard", action="store_true", help="skip the p2v-eval guard of both routes")
    args = ap.parse_args()

    from p2v.cpu import cpu_kind
    from p2v.cpu import use_bf16 as resolve_bf16

    global CLOCK
    CLOCK = set_threads_and_clock(ap, args.threads, args.clock)
    dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    use_bf16 = resolve_bf16(dev, args.precision)
    if args.out is None:
        args.out = str(Path(__file__).resolve().parents[1] / "docs" / "results" / f"bench_inference_{cpu_kind()}.json")
    results: dict[str, Any] = {
        "machine": machine(dev),
        "precision": args.precision,
        "device": torch.cuda.get_device_name() if dev.type == "cuda" else platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "clock": args.clock,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "bf16": use_bf16,
        "load_start": load(),
        "fast_path": "p2v.models.inference.prepare_for_inference with p2v.cpu's choices: BN folded, channels-last per"
        " convolution family, bf16 weights + autocast where it pays, GEMM 2^3 deconv, concat-free mctx (channel-padded on AVX2)",
        "reference": "fp32 eager NCHW, Python loop over views (torch.no_grad)",
        "configs": {},
    }
    torch.manual_seed(0)
    for name in args.configs:
        repeats = args.repeats_large if name in LARGE else args.repeats
        do_compile = args.compile and name in args.compile_configs
        results["configs"][name] = bench_row(name, args.views, repeats, use_bf16, dev, do_compile, args.compile_mode)
        with open(args.out, "w") as fh:
            json.dump(results, fh, indent=2)
    if args.ablate:
        results["ablation_F32"] = ablation(args.views, args.repeats, use_bf16, dev)
        with open(args.out, "w") as fh:
            json.dump(results, fh, indent=2)
    if "F32" in args.configs and not args.no_thread_sweep and torch.get_num_threads() > 1:
        results["thread_sweep_F32_fast"] = thread_sweep([1, 8], args.repeats, use_bf16, dev)
    if args.data:
        results["accuracy_guard"] = accuracy_guard(
            args.data, args.model, args.guard_views, use_bf16, dev, args.compile, args.compile_mode, args.guard_limit
        )
        if not args.no_eval_guard:
            results["eval_guard"] = {
                "uncalibrated": eval_guard(args.data, "uncalibrated", args.model, args.guard_views, args.guard_limit),
                "calibrated": eval_guard(args.data, "calibrated", args.lsm_model, args.guard_views, args.guard_limit),
            }
    results["load_end"] = load()
    with open(args.out, "w") as fh:
        json.dump(results, fh, indent=2)
    plot = plot_latency(results, Path(args.out).with_suffix(".png"))
    print(f"wrote {args.out}, {plot}")


if __name__ == "__main__":
    main()
