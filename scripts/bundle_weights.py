"""Turn a training checkpoint into the weights shipped in the package (fp16 safetensors + JSON).

    python scripts/bundle_weights.py runs/f32/best --route uncalibrated --eval eval/f32/eval.json
    python scripts/bundle_weights.py runs/lsm/best --route calibrated --eval compare/compare.json

The metadata keeps the model config, the training config, the training data (its hash and
seed), the test IoU the evaluation measured and the learning curve with its legs, so a user
can see what the default is and ``p2v train --init`` from it continues the curve.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint")
    ap.add_argument("--route", required=True, choices=["uncalibrated", "calibrated"])
    ap.add_argument("--test-iou", type=json.loads, default=None, help='JSON {"views": iou}, e.g. \'{"1": 0.41}\'')
    ap.add_argument("--note", default="")
    ap.add_argument("--prior-gate", type=float, default=None, help="calibrated: LSMConfig.prior_gate of the shipped model (scripts/bench_prior_gate.py chooses it)")
    ap.add_argument("--prior-blend", type=float, nargs="+", default=None, metavar="W", help="calibrated: LSMConfig.prior_blend, the prior's weight in the output at 1, 2, … views (scripts/bench_prior_gate.py chooses it)")
    ap.add_argument("--prior-blend-containment", type=float, default=None, help="calibrated: LSMConfig.prior_blend_containment (scripts/bench_prior_gate.py chooses it)")
    ap.add_argument("--hull-blend", type=float, nargs="+", default=None, metavar="W", help="calibrated: LSMConfig.hull_blend, the visual hull's weight in the output at 1, 2, … views (scripts/bench_prior_gate.py chooses it)")
    ap.add_argument("--hull-blend-level", type=float, default=None, help="calibrated: LSMConfig.hull_blend_level (default 0.25, what scripts/bench_prior_gate.py measures)")
    ap.add_argument("--prior-blend-logit", type=float, nargs="+", default=None, metavar="W", help="calibrated: LSMConfig.prior_blend_logit, the prior's weight in an average of logits at 1, 2, … views (scripts/bench_prior_gate.py chooses it)")
    ap.add_argument("--aligned-prior-blend-logit", type=float, default=None, help="calibrated: LSMConfig.aligned_prior_blend_logit, the prior's least logit weight where the cameras were aligned to it (shape-prior poses)")
    ap.add_argument("--hull-clip", type=float, nargs="+", default=None, metavar="C", help="calibrated: LSMConfig.hull_clip, the hull's weight as a factor of the output at 1, 2, … views (scripts/bench_prior_gate.py chooses it)")
    ap.add_argument("--silhouette-fill", type=int, nargs="+", default=None, choices=(0, 1), metavar="0|1", help="calibrated: LSMConfig.silhouette_fill, whether the output is made to explain every silhouette at 1, 2, … views (scripts/bench_prior_gate.py chooses it)")
    ap.add_argument("--prior-views", type=int, default=None, help="calibrated: LSMConfig.prior_views, the most views the prior is computed from where it is computed for the model alone (0: all)")
    args = ap.parse_args()

    from p2v.checkpoint import BUNDLED, WEIGHTS_DIR, load_checkpoint, save_checkpoint

    model, meta = load_checkpoint(args.checkpoint)
    if meta["route"] != args.route:
        raise SystemExit(f"checkpoint is of the {meta['route']} route, not {args.route}")
    from lsm_fusion.model import INFERENCE_CHOICES

    # each inference choice has its option (dest = the LSMConfig field); lists become tuples, LSMConfig turns 0/1 fills into bools
    changes = {k: tuple(v) if isinstance(v, list) else v for k in INFERENCE_CHOICES if (v := getattr(args, k)) is not None}
    if changes:
        import dataclasses

        if args.route != "calibrated":
            raise SystemExit("--prior-gate, --prior-blend… and --hull-blend… are for calibrated models")
        model.config = dataclasses.replace(model.config, **changes)  # validated by LSMConfig
        meta["model_config"] = model.config.to_dict()
    train_cfg = dict(meta.get("train_config", {}))
    for key in ("data", "out", "init_from"):  # keep no paths of the training machine
        if train_cfg.get(key):
            train_cfg[key] = Path(train_cfg[key]).name
    out = {
        "route": meta["route"],
        "name": BUNDLED[args.route],
        "model_config": meta["model_config"],
        "train_config": train_cfg,
        "training_data": {"preset": "p2v render --preset r2n2", "data_set_hash": meta.get("dataset_hash"), "seed": meta.get("seed"), "epoch": meta.get("global_epoch")},
        "metrics": {"val_iou@0.3": meta.get("metrics", {}).get("val_iou@0.3"), "test_iou@0.3": args.test_iou},
        "note": args.note,
        "dtype": "float16",
        # the learning curve across legs (samples seen, val IoU, lr, seconds) and what trained each leg
        "samples_seen": meta.get("samples_seen"),
        "legs": meta.get("legs", []),
        "curve": meta.get("curve", []),
        "best_val_iou": meta.get("best_val_iou"),
    }
    stem = WEIGHTS_DIR / BUNDLED[args.route]
    save_checkpoint(stem, model, out, dtype=torch.float16)
    size = stem.with_suffix(".safetensors").stat().st_size
    print(f"wrote {stem}.safetensors ({size / 1e6:.1f} MB) and {stem}.json")
    from p2v.models import quantized

    if quantized.has_int8_form(getattr(model, "encoder", None)):
        # the int8 forms' activation ranges for the weights as shipped (fp16): the encoder's, and the
        # fusion's / the calibrated route's 3-D convolutions' (scripts/calibrate_int8.py)
        import calibrate_int8

        calibrate_int8.main(["--checkpoint", str(stem), "--route", args.route])


if __name__ == "__main__":
    main()
