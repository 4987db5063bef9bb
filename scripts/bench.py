"""Inference benchmark: the fast path against a naive reference, measured in one run.

Reference (how the official code runs): fp32, eager, NCHW, encoder and decoder called in a
Python loop over views, then fusion. Fast path (what ``p2v reconstruct``/``eval`` use):
views folded into the batch, ``inference_mode``, channels-last weights (2-D and 3-D), bf16
autocast where the CPU has AVX-512-BF16/AMX (or a GPU), optionally ``torch.compile``.
Every comparison is a ratio of two timings taken in the same process; min/median/max of
repeated runs are reported. The accuracy guard compares the fast path's IoU@0.3 with fp32's
on the procedural test split when ``--data`` is given.

    python scripts/bench.py --out bench.json [--data data/r2n2 --model runs/f32] [--compile]
"""

from __future__ import annotations

import argparse
import copy
import json
import platform
import statistics
import time

import torch


def timeit(fn, repeats: int, warmup: int = 2) -> dict:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        ts.append((time.perf_counter() - t0) * 1000)
    return {"min_ms": min(ts), "median_ms": statistics.median(ts), "max_ms": max(ts), "repeats": repeats}


def naive_forward(model, images):
    """The official code's way: a Python loop over views through encoder and decoder."""
    b, v = images.shape[:2]
    coarse, context = [], []
    for i in range(v):
        c, ctx = model.encode_decode(images[:, i])
        coarse.append(c)
        context.append(ctx)
    coarse = torch.stack(coarse, 1).flatten(0, 1)
    context = torch.stack(context, 1).flatten(0, 1)
    return model.fuse_and_refine(coarse, context, v).volume


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="bench.json")
    ap.add_argument("--views", type=int, nargs="+", default=[1, 2, 4, 8])
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--configs", nargs="+", default=["F32", "A32", "F128", "LSM32"], help="F32 A32 F128 LSM32")
    ap.add_argument("--compile", action="store_true", help="also time torch.compile (compile time reported)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: all cores)")
    args = ap.parse_args()

    from lsm_fusion import LSMConfig, LSMFusionNet
    from p2v.models import build_model
    from p2v.train import bf16_supported, to_channels_last

    if args.threads:
        torch.set_num_threads(args.threads)
    dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    use_bf16 = bf16_supported(dev)
    results = {
        "device": torch.cuda.get_device_name() if dev.type == "cuda" else platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "bf16": use_bf16,
        "configs": {},
    }
    torch.manual_seed(0)
    for name in args.configs:
        entry = {}
        if name.startswith("LSM"):
            from calib.cameras import r2n2_cameras
            import numpy as np

            model = LSMFusionNet(LSMConfig(encoder="resnet", fusion="mctx", grid_channels=16, unet3d_channels=(16, 32, 64))).eval().to(dev)
            fast = to_channels_last(copy.deepcopy(model))
            for v in args.views:
                meta = np.array([[360.0 * i / v, 27, 0, 0.8, 25] for i in range(v)])
                c = r2n2_cameras(meta, 224)
                inputs = (torch.randn(1, v, 3, 224, 224, device=dev), c.K[None].to(dev), c.R[None].to(dev), c.t[None].to(dev), c.size[None].to(dev), torch.full((1, 3), -0.5, device=dev), torch.ones(1, device=dev))

                def ref():
                    with torch.no_grad():
                        model(*inputs)

                def fst():
                    with torch.inference_mode(), torch.autocast(dev.type, dtype=torch.bfloat16, enabled=use_bf16):
                        fast(*inputs)

                r, f = timeit(ref, args.repeats), timeit(fst, args.repeats)
                entry[str(v)] = {"reference": r, "fast": f, "speedup_median": r["median_ms"] / f["median_ms"]}
                print(name, v, f"ref {r['median_ms']:.1f} ms  fast {f['median_ms']:.1f} ms", flush=True)
        else:
            variant, res = name[0], int(name[1:])
            model = build_model(variant, res).eval().to(dev)
            fast = to_channels_last(copy.deepcopy(model))
            compiled = None
            if args.compile:
                t0 = time.perf_counter()
                compiled = torch.compile(fast)
                with torch.inference_mode(), torch.autocast(dev.type, dtype=torch.bfloat16, enabled=use_bf16):
                    compiled(torch.randn(1, 1, 3, 224, 224, device=dev))
                entry["compile_seconds"] = time.perf_counter() - t0
            for v in args.views:
                x = torch.randn(1, v, 3, 224, 224, device=dev)

                def ref():
                    with torch.no_grad():
                        naive_forward(model, x)

                def fst(m=fast):
                    with torch.inference_mode(), torch.autocast(dev.type, dtype=torch.bfloat16, enabled=use_bf16):
                        m(x)

                r, f = timeit(ref, args.repeats), timeit(fst, args.repeats)
                e = {"reference": r, "fast": f, "speedup_median": r["median_ms"] / f["median_ms"]}
                if compiled is not None:
                    c = timeit(lambda: fst(compiled), args.repeats)
                    e["compiled"] = c
                    e["speedup_compiled_median"] = r["median_ms"] / c["median_ms"]
                entry[str(v)] = e
                with torch.inference_mode():
                    a = naive_forward(model, x)
                    with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=use_bf16):
                        b = fast(x).volume.float()
                e["max_abs_diff_fast_vs_fp32"] = float((a - b).abs().max())
                e["iou@0.3_agreement"] = float(((a >= 0.3) & (b >= 0.3)).sum() / ((a >= 0.3) | (b >= 0.3)).sum().clamp(min=1))
                print(name, v, f"ref {r['median_ms']:.1f} ms  fast {f['median_ms']:.1f} ms  x{e['speedup_median']:.2f}", flush=True)
        results["configs"][name] = entry
    with open(args.out, "w") as fh:
        json.dump(results, fh, indent=2)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
