"""Inference cost per view of calibrated checkpoints, measured interleaved in one run.

Each ``LABEL=CHECKPOINT`` runs the calibrated route in its fast inference form on the same
synthetic views (224², R2N2-like cameras around the object) at every view count, the
checkpoints taking turns within each repetition so that a busy machine slows all alike.
What a checkpoint needs is included in its time: the silhouettes' hull when it takes masks,
and the uncalibrated reconstruction (the bundled Pix2Vox++/F) when it takes the prior.

    python scripts/bench_calibrated_cost.py old=OLD_CHECKPOINT new=NEW_CHECKPOINT --out docs/results/bench_calibrated_cost.json

The views are synthetic by default (noise images, a box for every silhouette: nothing the model
recognises, so the parts of the work that depend on the output, such as the rays
``LSMConfig.silhouette_fill`` has to march, are near their worst); ``--data ROOT[:SPLIT]`` takes
the first views of a data set's objects instead, one object after the other (e.g. the bundled
example objects, ``p2v/examples/sample``), with their masks, cameras and grids.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch


def _inputs(views: int):
    from calib.cameras import r2n2_cameras

    meta = np.array([[360.0 * i / views + 15, 27.0, 0.0, 0.8, 25.0] for i in range(views)])
    cams = r2n2_cameras(meta, 224, 224)
    g = torch.Generator().manual_seed(views)
    images = torch.randn(1, views, 3, 224, 224, generator=g)
    masks = torch.zeros(1, views, 1, 224, 224)
    masks[..., 60:170, 70:160] = 1.0
    return images, masks, cams


def _objects(spec: str, views: int) -> tuple[str, list[tuple]]:
    """The name of data set ``ROOT[:SPLIT]`` and the model inputs of every object of it at ``views`` views (fixed, the first ones)."""
    from torch.utils.data import DataLoader

    from p2v.data.augment import Preprocess
    from p2v.data.r2n2 import R2N2Dataset, collate

    root, _, split = spec.partition(":") if ":" in spec and not Path(spec).exists() else (spec, "", "")
    ds = R2N2Dataset(root, split=split or "test", n_views=views, resolution=32, preprocess=Preprocess(train=False), random_views=False)
    keys = ("images", "masks", "K", "R", "t", "image_size", "grid_translate", "grid_scale")
    return Path(root).name, [tuple(b[k].float() for k in keys) for b in DataLoader(ds, batch_size=1, collate_fn=collate)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models", nargs="+", help="LABEL=CHECKPOINT")
    ap.add_argument("--views", type=int, nargs="+", default=[1, 4, 8])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--data", default=None, metavar="ROOT[:SPLIT]", help="views of this data set's objects (default split: test) instead of synthetic ones")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    from p2v.checkpoint import load_checkpoint, resolve_model
    from p2v.cpu import describe
    from p2v.io import write_json
    from p2v.models.inference import inference_autocast, inference_model
    from p2v.routes import UncalibratedPrior

    prior = UncalibratedPrior()
    nets = {}
    for item in args.models:
        label, _, spec = item.partition("=")
        model, meta = load_checkpoint(resolve_model(spec, "calibrated"))
        nets[label] = (inference_model(model), meta)
    times: dict[str, dict[int, list[float]]] = {label: {v: [] for v in args.views} for label in nets}

    data_name, objects = _objects(args.data, max(args.views)) if args.data else ("", None)
    turn = {"k": 0}

    def inputs(v: int) -> tuple:
        """``(images, masks, K, R, t, image_size, grid_translate, grid_scale)`` of ``v`` views."""
        if objects is None:
            images, masks, cams = _inputs(v)
            return images, masks, cams.K[None].float(), cams.R[None].float(), cams.t[None].float(), cams.size[None].float(), torch.full((1, 3), -0.5), torch.ones(1)
        o = objects[turn["k"] % len(objects)]
        return tuple(x[:, :v] if i < 6 else x for i, x in enumerate(o))

    def run(net, v: int) -> None:
        images, masks, *geometry = inputs(v)
        cfg = net.config
        extra = {}
        with torch.inference_mode():
            if getattr(cfg, "needs_masks", False):
                extra["masks"] = masks
            if getattr(cfg, "prior_input", False):
                extra["prior"] = prior(images, cfg.prior_views)
            with inference_autocast(net, "cpu"):
                net(images, *geometry, **extra)

    for v in args.views:
        for net, _ in nets.values():
            run(net, v)  # warm-up
    prior_times: dict[int, list[float]] = {v: [] for v in args.views}
    for rep in range(args.repeats):
        turn["k"] = rep
        for v in args.views:
            for label, (net, _) in nets.items():
                t0 = time.perf_counter()
                run(net, v)
                times[label][v].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            with torch.inference_mode():
                prior(inputs(v)[0])
            prior_times[v].append(time.perf_counter() - t0)
    result = {
        "machine": describe(),
        "views": f"the first views of the objects of {data_name} ({len(objects)}), one per repeat" if objects else "synthetic (noise images, box silhouettes)",
        "note": "median seconds per object over repeats, checkpoints interleaved; includes the hull and the Pix2Vox++ prior (from LSMConfig.prior_views of the views) where the checkpoint takes them; prior_ms_per_object: Pix2Vox++ on all views",
        "models": {
            label: {
                "checkpoint": spec.partition("=")[2],
                "model_config": nets[label][1]["model_config"],
                "ms_per_object": {v: 1000 * float(np.median(t)) for v, t in times[label].items()},
                "ms_per_view": {v: 1000 * float(np.median(t)) / v for v, t in times[label].items()},
            }
            for label, spec in zip(nets, args.models)
        },
    }
    # The prior is the uncalibrated route's own reconstruction: a command that also reports the
    # uncalibrated result (p2v compare, --poses shape) has it already.
    result["prior_ms_per_object"] = {v: 1000 * float(np.median(t)) for v, t in prior_times.items()}
    labels = list(nets)
    if len(labels) >= 2:
        a, b = labels[0], labels[-1]
        result["ratio_last_over_first"] = {v: result["models"][b]["ms_per_object"][v] / result["models"][a]["ms_per_object"][v] for v in args.views}
    write_json(Path(args.out), result)
    for label in labels:
        print(label, "  ".join(f"{v}v {result['models'][label]['ms_per_view'][v]:.1f} ms/view" for v in args.views))
    print("prior alone", "  ".join(f"{v}v {ms / v:.1f} ms/view" for v, ms in result["prior_ms_per_object"].items()))
    if "ratio_last_over_first" in result:
        print("ratio", "  ".join(f"{v}v {r:.2f}" for v, r in result["ratio_last_over_first"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
