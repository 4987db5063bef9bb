"""``p2v train``: train either route on a data root in the ShapeNet/R2N2 layout."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train Pix2Vox++ (uncalibrated) or LSM-Ctx-Fusion (calibrated)", description=__doc__)
    p.add_argument("--data", required=True, help="data root (ShapeNetRendering/, ShapeNetVox32/, split.json)")
    p.add_argument("--out", required=True, help="run folder: checkpoints (last, best), log.csv")
    p.add_argument("--split", dest="split_file", help="split JSON (default DATA/split.json), e.g. the official ShapeNet.json")
    p.add_argument("--route", choices=["uncalibrated", "calibrated"], default="uncalibrated")
    p.add_argument("--variant", choices=["F", "A"], default="F", help="Pix2Vox++/F or /A (uncalibrated route)")
    p.add_argument("--resolution", type=int, choices=[32, 64, 128], default=32)
    p.add_argument("--fusion", choices=["mctx", "ctx", "avg", "gru"], default="mctx", help="gru only for the calibrated route (LSM's baseline)")
    p.add_argument("--refiner", action=argparse.BooleanOptionalAction, default=None, help="default: on for A, off for F (the paper)")
    p.add_argument("--encoder", choices=["unet", "resnet"], default="unet", help="calibrated route's image encoder")
    p.add_argument("--grid-channels", type=int, default=32, help="calibrated route: channels of the per-view feature grids (LSM: 32)")
    p.add_argument("--unet3d-channels", type=int, nargs="+", help="calibrated route: channels per level of the 3D U-Net (default 32 64 128)")
    p.add_argument("--feature-channels", type=int, default=32, help="calibrated route: channels of the 2D feature maps (LSM: 32)")
    p.add_argument("--mctx-hidden", type=int, default=9, help="calibrated route: channels of the mctx scoring layers (the paper's 9; 8 runs 1.4x faster on CPUs)")
    p.add_argument("--silhouette-input", action="store_true", help="calibrated route: the views' silhouettes as input (a 4th image channel and an unprojected channel per view)")
    p.add_argument("--hull-input", action="store_true", help="calibrated route: the soft visual hull of the silhouettes as 3D U-Net input and logit skip")
    p.add_argument("--hull-footprint", action="store_true", help="calibrated route with --hull-input/--silhouette-input: a voxel is inside a silhouette when its projection touches it (not only its centre)")
    p.add_argument(
        "--hull-levels", type=float, nargs="*", default=[], metavar="F",
        help="calibrated route with --hull-input/--silhouette-input: also sample the silhouettes grown by these fractions of a voxel's footprint "
        "(0: as they are; e.g. 0 0.25), as more per-view and hull channels",
    )
    p.add_argument("--prior-input", action="store_true", help="calibrated route: the uncalibrated reconstruction (Pix2Vox++) as a grid input, dropped at random in training")
    p.add_argument(
        "--inference-choices", metavar="CHECKPOINT",
        help="calibrated route: train through the inference choices of CHECKPOINT (e.g. bundled): its prior gate, averages with the prior and "
        "the hull, factor with the hull, fill and prior views, so that the loss is on the output as it is used",
    )
    p.add_argument("--prior-model", default="bundled", help="calibrated route with --prior-input: the uncalibrated checkpoint that makes the prior (default: the bundled Pix2Vox++/F)")
    p.add_argument("--prior-dropout", type=float, default=0.3, help="calibrated route with --prior-input: fraction of training samples that get no prior (default: %(default)s)")
    p.add_argument("--freeze-per-view", action="store_true", help="calibrated route: train only the 3D part (3D U-Net, hull/prior inputs); image encoder, view block and fusion frozen")
    p.add_argument("--backbone-weights", help="torchvision ImageNet state dict file for the ResNet (no downloads)")
    p.add_argument("--stage1-epochs", type=int, default=20, help="single-view epochs (calibrated: added to stage 2)")
    p.add_argument("--stage2-epochs", type=int, default=10, help="multi-view epochs")
    p.add_argument("--max-views", type=int, default=5, help="stage 2 draws 1..max-views views per batch")
    p.add_argument(
        "--view-weights", type=float, nargs="+", metavar="W",
        help="relative weights of drawing 1, 2, ..., max-views views per batch (default: uniform), e.g. 2 2 2 2 1 1 1 1 with --max-views 8",
    )
    p.add_argument("--freeze", action=argparse.BooleanOptionalAction, default=True, help="freeze encoder/decoder in stage 2 (the author's prescription)")
    p.add_argument("--batch-size", type=int, default=32, help="global batch: under torchrun split evenly across the processes (a multiple of their number)")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument(
        "--ema", type=float, default=0.0, metavar="DECAY",
        help="validate and save as best an exponential moving average of the weights with this decay per step (e.g. 0.99; default 0: off)",
    )
    p.add_argument("--schedule", choices=["milestone", "plateau"], default="milestone", help="lr halved at 60%% of each stage (the paper's shape), or at plateaus of the val IoU; a stage then ends at its plateau (epochs are a cap)")
    p.add_argument("--patience", type=int, default=4, help="plateau schedule: epochs without a better val IoU before lr is halved")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--precision", choices=["auto", "fp32", "bf16"], default=None,
        help="auto (default): bf16 autocast where this CPU kind measured it to pay (AVX-512-BF16/AMX: 2.5x fp32; AVX2: fp32,"
        " bf16 is 17x slower there), or a GPU with bf16; fp32; bf16 (forced, with a warning where it is slower). See docs/performance.md",
    )
    p.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=None, help="--bf16 = --precision auto, --no-bf16 = --precision fp32")
    p.add_argument(
        "--batch-split", type=int, default=1, metavar="N",
        help="each step's batch in N slices, forward and backward side by side on threads of cores/N torch threads each (faster on few-core CPUs; "
        "BatchNorm then normalises over each slice, as DataParallel does; default 1). See docs/performance.md",
    )
    p.add_argument(
        "--keep-freed-memory", action=argparse.BooleanOptionalAction, default=None,
        help="CPU: the C allocator keeps freed memory for the next step instead of returning it (no page faults on fresh activations; "
        "default: the CPU kind's measured choice). See docs/performance.md",
    )
    p.add_argument("--random-yaw", action="store_true", help="calibrated route: rotate each scene by a random yaw (cameras + voxels)")
    p.add_argument("--categories", help="comma-separated synset ids to train on")
    p.add_argument("--max-objects-per-category", type=int)
    p.add_argument("--steps-per-epoch", type=int, help="cap steps per epoch (quick runs)")
    p.add_argument("--val-views", type=int, default=0)
    p.add_argument("--resume", action=argparse.BooleanOptionalAction, default=True, help="resume from OUT/last.json if present")
    p.add_argument("--init", dest="init_from", help="start from another checkpoint's matching tensors (e.g. a stage-1 run)")
    add_bad_sample_options(p)
    p.add_argument("--print-config", action="store_true", help="print the config as JSON and exit")
    p.set_defaults(func=run)


def add_bad_sample_options(p: argparse.ArgumentParser) -> None:
    """``--on-bad-sample`` and ``--max-bad-fraction`` (p2v train and p2v eval)."""
    p.add_argument(
        "--on-bad-sample", choices=["error", "skip"], default="error",
        help="a sample whose files cannot be read: stop with its error (default), or skip it, count it and list it (train: OUT/bad_samples.json, eval: eval.json)",
    )
    p.add_argument("--max-bad-fraction", type=float, default=0.01, help="with --on-bad-sample skip: stop once more than this fraction of a split is bad (default 0.01)")


def config_from_args(args: argparse.Namespace):
    from p2v.errors import P2VError
    from p2v.train import TrainConfig, default_stages

    if args.route == "uncalibrated":
        if args.fusion == "gru":
            raise P2VError("--fusion gru belongs to the calibrated route (LSM); Pix2Vox++ takes mctx, ctx or avg")
        from p2v.models import ModelConfig

        model = ModelConfig(variant=args.variant, resolution=args.resolution, fusion=args.fusion, refiner=args.variant == "A" if args.refiner is None else args.refiner).to_dict()
    else:
        if args.fusion == "ctx":
            raise P2VError("--fusion ctx is Pix2Vox v1's; the calibrated route takes gru, avg or mctx")
        from lsm_fusion import LSMConfig

        model = LSMConfig(
            encoder=args.encoder,
            fusion=args.fusion,
            resolution=args.resolution,
            grid_channels=args.grid_channels,
            feature_channels=args.feature_channels,
            unet3d_channels=tuple(args.unet3d_channels) if args.unet3d_channels else None,
            mctx_hidden=args.mctx_hidden,
            silhouette_input=args.silhouette_input,
            hull_input=args.hull_input,
            prior_input=args.prior_input,
            hull_footprint=args.hull_footprint,
            hull_levels=tuple(args.hull_levels),
            **(inference_choices(args.inference_choices) if args.inference_choices else {}),
        ).to_dict()
    if args.max_views < 1 or args.batch_size < 1 or args.batch_split < 1:
        raise P2VError("--max-views, --batch-size and --batch-split must be at least 1")
    if args.view_weights is not None and (len(args.view_weights) != args.max_views or min(args.view_weights) < 0 or sum(args.view_weights) <= 0):
        raise P2VError(f"--view-weights: give {args.max_views} non-negative weights, one per view count 1..{args.max_views} (--max-views), not all zero")
    if not 0.0 <= args.ema < 1.0:
        raise P2VError(f"--ema is the weight average's decay per step, in [0, 1) (e.g. 0.99; 0: off), got {args.ema}")
    return TrainConfig(
        data=args.data,
        out=args.out,
        route=args.route,
        model=model,
        split_file=args.split_file,
        categories=args.categories.split(",") if args.categories else None,
        resolution=args.resolution,
        stages=default_stages(
            args.route, args.stage1_epochs, args.stage2_epochs, args.max_views, args.freeze, args.lr, args.schedule, args.patience, args.freeze_per_view
        ),
        batch_size=args.batch_size,
        workers=args.workers,
        seed=args.seed,
        bf16=precision(args) != "fp32",
        random_yaw=args.random_yaw,
        view_weights=list(args.view_weights) if args.view_weights else None,
        val_views=args.val_views,
        max_objects_per_category=args.max_objects_per_category,
        steps_per_epoch=args.steps_per_epoch,
        resume=args.resume,
        init_from=args.init_from,
        on_bad_sample=args.on_bad_sample,
        max_bad_fraction=args.max_bad_fraction,
        prior_model=args.prior_model if args.route == "calibrated" and args.prior_input else None,
        prior_dropout=args.prior_dropout,
        ema_decay=args.ema,
        keep_freed_memory=args.keep_freed_memory,
        batch_split=args.batch_split,
    )


def inference_choices(checkpoint: str) -> dict:
    """The inference choices (:data:`lsm_fusion.model.INFERENCE_CHOICES`) of a calibrated checkpoint's model config."""
    from lsm_fusion.model import INFERENCE_CHOICES
    from p2v.checkpoint import read_metadata, resolve_model
    from p2v.errors import P2VError

    meta = read_metadata(resolve_model(None if checkpoint == "bundled" else checkpoint, "calibrated"))
    if meta.get("route") != "calibrated":
        raise P2VError(f"--inference-choices needs a calibrated checkpoint, {checkpoint} is {meta.get('route')}")
    config = meta.get("model_config", {})
    return {k: tuple(v) if isinstance(v, list) else v for k, v in config.items() if k in INFERENCE_CHOICES}


def precision(args: argparse.Namespace) -> str:
    """``--precision``, else ``--bf16`` (auto) / ``--no-bf16`` (fp32), else auto."""
    if args.precision is not None:
        return args.precision
    return "fp32" if args.bf16 is False else "auto"


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    from p2v.cpu import set_precision

    set_precision(precision(args))  # "bf16" forces it where the CPU table says it does not pay
    if args.print_config:
        print(json.dumps(cfg.to_dict(), indent=2))
        return 0
    from p2v.train import train

    summary = train(cfg, backbone_weights=args.backbone_weights)
    if int(os.environ.get("RANK", "0")) == 0:  # under torchrun, once
        print(f"best validation IoU@0.3 {summary['best_val_iou']:.4f} (epoch {summary['best_epoch']}); checkpoints in {summary['out']}")
    bad = Path(cfg.out) / "bad_samples.json"
    if cfg.on_bad_sample == "skip" and bad.is_file():
        counts = {split: len(v.get("samples", {})) for split, v in json.loads(bad.read_text()).items()}
        print(f"skipped bad samples: {', '.join(f'{n} {split}' for split, n in counts.items())} (listed in {bad})")
    return 0
