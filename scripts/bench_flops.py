"""Training FLOPs per sample, and what a samples/s target asks of the machine.

A throughput target only means something beside the work it implies. For one training step
(forward, backward; Adam is negligible) of each setting below, this counts the
floating-point operations with :class:`torch.utils.flop_counter.FlopCounterMode` (convolutions
and matrix products; the unprojection's ``grid_sample`` and element-wise ops are not
counted, so the counts are lower bounds), per sample and per top-level module:

* ``F stage 1``: Pix2Vox++/F 32³, one view, everything but the fusion trains;
* ``F stage 2 (cache)``: the multi-view stage on the stage-2 cache (:mod:`p2v.train.cache`):
  fusion (+ refiner) on decoded contexts, 1…``--max-views`` views;
* ``calibrated``: LSM-Ctx-Fusion at the bundled size, 1…4 views, the whole network trains.

With ``--time-steps N`` (0: counts only) it also times N steps of each setting (dtype and
layouts as ``p2v train`` chooses them on this CPU, :mod:`p2v.cpu`; ``--precision`` overrides;
synthetic batches, after one warm-up step) and reports the achieved GFLOP/s, the samples/s,
and the GFLOP/s a ``--target`` of samples/s would need, beside the machine's measured peak
for convolutions (``peak``: the best GFLOP/s of a large 3×3 Conv2d and a 3×3×3 Conv3d, forward
and backward, in the same dtype and layout): a target far above the achieved rate times the
machine's headroom cannot be met by removing waste.

    python scripts/bench_flops.py --time-steps 3 --threads 1     # docs/results/bench_flops_<cpu kind>.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchlib import load, machine

WEIGHTS = Path(__file__).resolve().parents[1] / "p2v" / "weights"


def training_layout() -> tuple[bool, bool]:
    """Channels-last of the 2-D and the 3-D convolutions, as ``p2v train`` chooses them here (:mod:`p2v.cpu`)."""
    from p2v.cpu import choices

    row = choices("cpu")
    return row.channels_last_2d_training, row.channels_last_3d_training


def peak(use_bf16: bool, repeats: int = 3) -> dict[str, Any]:
    """GFLOP/s of forward + backward of two large convolutions in the training dtype and layout:
    a 3×3 Conv2d 64 -> 64 on 8 × 56² (the ResNet's layer1) and a 3×3×3 Conv3d 32 -> 32 on 4 × 32³."""
    from p2v.train import autocast

    cl2d, cl3d = training_layout()
    out: dict[str, Any] = {}
    cases = {
        "conv2d_64x64_3x3_56": (torch.nn.Conv2d(64, 64, 3, padding=1), (8, 64, 56, 56), torch.channels_last if cl2d else None),
        "conv3d_32x32_3x3x3_32": (torch.nn.Conv3d(32, 32, 3, padding=1), (4, 32, 32, 32, 32), torch.channels_last_3d if cl3d else None),
    }
    device = torch.device("cpu")
    for name, (conv, shape, fmt) in cases.items():
        x = torch.randn(*shape)
        if fmt is not None:
            conv = conv.to(memory_format=fmt)
            x = x.contiguous(memory_format=fmt)
        x.requires_grad_(True)

        def step(conv: torch.nn.Module = conv, x: torch.Tensor = x) -> None:
            with autocast(device, use_bf16):
                y = conv(x)
            y.float().sum().backward()

        with FlopCounterMode(display=False) as counter:
            step()
        flops = counter.get_total_flops()
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            step()
            times.append(time.perf_counter() - t0)
        out[name] = {"gflop": flops / 1e9, "gflop_per_s": flops / 1e9 / min(times), "channels_last": fmt is not None}
    out["gflop_per_s"] = max(v["gflop_per_s"] for v in out.values() if isinstance(v, dict))
    return out


def model_config(name: str) -> dict[str, Any]:
    """The bundled checkpoint's model configuration (``p2v/weights/NAME.json``)."""
    return json.loads((WEIGHTS / f"{name}.json").read_text())["model_config"]


def uncalibrated_setting(stage: str, batch_size: int, views: int) -> tuple[torch.nn.Module, Callable[[], torch.Tensor]]:
    """The Pix2Vox++/F model in ``stage`` and a function that runs one forward and returns the loss."""
    from p2v.routes import get_route
    from p2v.train import Stage, set_stage_mode, to_channels_last

    route = get_route("uncalibrated")
    model = to_channels_last(route.build(model_config("pix2voxpp-F-32")), *training_layout())  # as p2v train
    g = torch.Generator().manual_seed(0)
    voxels = (torch.rand(batch_size, 32, 32, 32, generator=g) < 0.2).float()
    if stage == "single-view":
        set_stage_mode(model, Stage("single-view", 1, 1, fusion=False))
        batch = {"images": torch.randn(batch_size, 1, 3, 224, 224, generator=g), "voxels": voxels}
    else:
        set_stage_mode(model, Stage("multi-view", 1, views, fusion=True, freeze_encoder_decoder=True))
        channels = model.decoder.context_channels
        batch = {"context": torch.rand(batch_size, views, channels, 32, 32, 32, generator=g), "voxels": voxels}
    return model, lambda: route.forward(model, batch, views, with_loss=True).loss


def calibrated_setting(batch_size: int, views: int) -> tuple[torch.nn.Module, Callable[[], torch.Tensor]]:
    """The bundled-size LSM-Ctx-Fusion, training, and its one-step loss on R2N2-style cameras."""
    from calib import r2n2_cameras
    from p2v.routes import get_route
    from p2v.train import to_channels_last

    route = get_route("calibrated")
    cfg = model_config("lsm-ctx-fusion-32")
    model = to_channels_last(route.build(cfg), *training_layout()).train()
    size = cfg["image_size"]
    g = torch.Generator().manual_seed(0)
    meta = np.array([[(37 + 71 * i) % 360, 25 + 4 * (i % 2), 0.0, 0.8, 25.0] for i in range(batch_size * views)])
    cams = r2n2_cameras(meta, size)

    def per_view(x: torch.Tensor) -> torch.Tensor:
        return x.reshape(batch_size, views, *x.shape[1:])

    batch = {
        "images": torch.randn(batch_size, views, 3, size, size, generator=g),
        "K": per_view(cams.K),
        "R": per_view(cams.R),
        "t": per_view(cams.t),
        "image_size": per_view(cams.size),
        "grid_translate": torch.full((batch_size, 3), -0.5),
        "grid_scale": torch.ones(batch_size),
        "voxels": (torch.rand(batch_size, 32, 32, 32, generator=g) < 0.2).float(),
    }
    if cfg.get("silhouette_input") or cfg.get("hull_input"):  # the bundled model takes the views' silhouettes
        yy, xx = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
        disc = (((yy - size / 2) ** 2 + (xx - size / 2) ** 2) < (size / 3) ** 2).float()
        batch["masks"] = disc.expand(batch_size, views, 1, size, size).contiguous()
    if cfg.get("prior_input"):  # and the uncalibrated prior (made outside the step, as p2v train's PriorRoute does)
        batch["prior"] = torch.rand(batch_size, 32, 32, 32, generator=g)
    return model, lambda: route.forward(model, batch, views, with_loss=True).loss


def count(model: torch.nn.Module, loss_fn: Callable[[], torch.Tensor], batch_size: int) -> dict[str, Any]:
    """GFLOP per sample of one forward + backward, in total and per top-level module."""
    with FlopCounterMode(display=False, depth=2) as counter:
        loss_fn().backward()
    model.zero_grad(set_to_none=True)
    counts = {name: sum(ops.values()) / batch_size / 1e9 for name, ops in counter.get_flop_counts().items() if name != "Global"}
    root = type(model).__name__
    if root in counts:  # the model's forward ran: its children ("Model.child")
        per_module = {k.split(".", 1)[1]: round(v, 4) for k, v in counts.items() if k.count(".") == 1 and k.startswith(root + ".")}
    else:  # a stage-2 step calls the fusion (and refiner) directly: they are the roots
        per_module = {k: round(v, 4) for k, v in counts.items() if "." not in k}
    return {"gflop_per_sample": counter.get_total_flops() / batch_size / 1e9, "gflop_per_sample_by_module": per_module}


def time_steps(model: torch.nn.Module, loss_fn: Callable[[], torch.Tensor], steps: int, batch_size: int) -> dict[str, Any]:
    """Median seconds of a training step (bf16 autocast where the CPU has it, Adam; freed memory
    kept where ``p2v train`` keeps it), after a warm-up step."""
    from p2v.train import autocast, bf16_supported

    device = torch.device("cpu")
    use_bf16 = bf16_supported(device, training=True)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    times = []
    for i in range(steps + 1):
        t0 = time.perf_counter()
        with autocast(device, use_bf16):
            loss = loss_fn()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if i:
            times.append(time.perf_counter() - t0)
    step = statistics.median(times)
    return {"bf16": use_bf16, "step_s": step, "samples_per_s": batch_size / step}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch-size", type=int, default=4, help="samples per counted/timed step (counts are per sample)")
    ap.add_argument("--max-views", type=int, default=5, help="stage 2 view counts 1..N (calibrated: 1..min(N, 4))")
    ap.add_argument("--time-steps", type=int, default=0, help="time this many steps per setting (0: FLOP counts only)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument(
        "--target",
        type=float,
        nargs=3,
        default=[40.0, 40.0, 20.0],
        metavar=("F1", "F2", "CAL"),
        help="samples/s targets of stage 1, stage 2 and the calibrated route (default: %(default)s)",
    )
    ap.add_argument("--out", default=None, help="JSON file (default: docs/results/bench_flops_<cpu kind>.json)")
    ap.add_argument("--precision", choices=["auto", "fp32", "bf16"], default="auto", help="timed steps' dtype (auto: p2v.cpu's choice)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    from p2v.cpu import cpu_kind, set_precision
    from p2v.train import bf16_supported

    set_precision(args.precision)
    if args.out is None:
        args.out = str(Path(__file__).resolve().parents[1] / "docs" / "results" / f"bench_flops_{cpu_kind()}.json")

    settings: list[tuple[str, int, float, Callable[[], tuple[torch.nn.Module, Callable[[], torch.Tensor]]]]] = [
        ("F stage 1", 1, args.target[0], lambda: uncalibrated_setting("single-view", args.batch_size, 1))
    ]
    for v in range(1, args.max_views + 1):
        settings.append(("F stage 2 (cache)", v, args.target[1], lambda v=v: uncalibrated_setting("multi-view", args.batch_size, v)))
    for v in range(1, min(args.max_views, 4) + 1):
        settings.append(("calibrated", v, args.target[2], lambda v=v: calibrated_setting(args.batch_size, v)))

    result: dict[str, Any] = {
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "batch_size": args.batch_size,
        "machine": machine("cpu"),
        "precision": args.precision,
        "training_layout_channels_last_2d_3d": list(training_layout()),
        "load_before": load(),
        "note": "conv/matmul FLOPs of forward + backward per training sample (lower bounds: grid_sample and element-wise ops are not counted)",
        "settings": [],
    }
    if args.time_steps:
        from p2v.cpu import choices, keep_freed_memory

        # freed memory kept where p2v train keeps it (p2v.cpu)
        result["keep_freed_memory"] = choices("cpu").keep_freed_memory_training and keep_freed_memory(True)
        result["peak"] = peak(bf16_supported(torch.device("cpu"), training=True))
        print(f"peak convolution GFLOP/s (forward + backward): {result['peak']['gflop_per_s']:.1f}", flush=True)
    for name, views, target, make in settings:
        model, loss_fn = make()
        row: dict[str, Any] = {"setting": name, "views": views, **count(model, loss_fn, args.batch_size)}
        row["target_samples_per_s"] = target
        row["gflop_per_s_for_target"] = target * row["gflop_per_sample"]
        if args.time_steps:
            row.update(time_steps(model, loss_fn, args.time_steps, args.batch_size))
            row["achieved_gflop_per_s"] = row["samples_per_s"] * row["gflop_per_sample"]
            row["target_over_achieved"] = target / row["samples_per_s"]
            row["achieved_over_peak"] = row["achieved_gflop_per_s"] / result["peak"]["gflop_per_s"]
        result["settings"].append(row)
        print(
            f"{name:<18} views {views}: {row['gflop_per_sample']:7.2f} GFLOP/sample"
            + (f", {row['samples_per_s']:6.1f} samples/s = {row['achieved_gflop_per_s']:6.1f} GFLOP/s achieved" if args.time_steps else "")
            + f"; {target:g} samples/s needs {row['gflop_per_s_for_target']:6.1f} GFLOP/s",
            flush=True,
        )
    result["load_after"] = load()
    from p2v.io import write_json

    write_json(Path(args.out), result)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
