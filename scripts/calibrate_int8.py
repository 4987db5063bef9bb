"""Measure the int8 encoder's (and Pix2Vox++'s fusion's) activation ranges of a checkpoint and store them in it.

Static int8 quantization (:mod:`p2v.models.quantized`) needs the range of every activation
of the image encoder. This measures them once, on the bundled example's views or on
``--data ROOT[:SPLIT]`` (its first views), and writes them into the checkpoint's JSON under
``"int8_encoder"`` (the weights file is not touched), so that the fast path builds the int8
encoder without a calibration pass. It then reports, on the same images, how far the int8
features are from the float ones. For Pix2Vox++ with the multi-scale context fusion, the same
for the fusion's 3-D convolutions (``"int8_fusion"``, on the decoder's contexts of the same views)
and the decoder's transposed convolutions (``"int8_decoder"``).
For the calibrated route, the per-view block's and the 3-D U-Net's 3³ convolutions
(``"int8_conv3d"``) and its fusion's (``"int8_fusion"``), measured by running the whole model on
the same objects with their cameras, masks and prior at 1, 2, 4 and 8 views.

    python scripts/calibrate_int8.py --checkpoint p2v/weights/pix2voxpp-F-32
    python scripts/calibrate_int8.py --route calibrated   # the bundled LSM-Ctx-Fusion's ResNet stem

The calibrated route's encoder takes the silhouette as a fourth channel where its checkpoint
says so; it is calibrated on the same views with their masks.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=None, help="checkpoint stem (default: the route's bundled one)")
    ap.add_argument("--route", choices=("uncalibrated", "calibrated"), default="uncalibrated", help="whose bundled checkpoint is the default")
    ap.add_argument("--data", default=None, help="ROOT[:SPLIT] whose views calibrate (default: the bundled example objects)")
    ap.add_argument("--views", type=int, default=8, help="views per object")
    ap.add_argument("--max-objects", type=int, default=64)
    args = ap.parse_args(argv)

    import torch

    from p2v.checkpoint import _paths, load_checkpoint, resolve_model
    from p2v.errors import P2VError
    from p2v.io import write_json
    from p2v.models import quantized as Q
    from p2v.models.inference import inference_model

    try:
        stem = resolve_model(args.checkpoint, args.route)
        net, meta = load_checkpoint(stem)
    except P2VError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if not Q.has_int8_form(getattr(net, "encoder", None)):
        print(f"error: {stem}: its image encoder has no int8 form (Pix2Vox++'s or the calibrated route's ResNet stem)", file=sys.stderr)
        return 2
    channels = Q.input_channels(net.encoder)
    if args.data:
        from p2v.data.augment import Preprocess
        from p2v.data.r2n2 import R2N2Dataset

        root, _, split = args.data.rpartition(":") if ":" in args.data else (args.data, "", "test")
        ds = R2N2Dataset(root, split=split, n_views=args.views, preprocess=Preprocess(train=False), random_views=False)
        items = [ds[i] for i in range(min(len(ds), args.max_objects))]
        images = torch.cat([torch.cat([it["images"]] + ([2.0 * it["masks"].float() - 1.0] if channels == 4 else []), dim=1) for it in items])
        source = f"{Path(root).name}:{split}, {len(images)} views"
    else:
        images = Q.example_images(args.views, channels)
        source = f"the bundled example objects, {len(images)} views"
    torch.manual_seed(0)
    net.encoder.__dict__.pop("int8_scales", None)  # measure afresh
    scales = Q.calibrate(net.encoder, images)
    with torch.no_grad():
        ref = net.encoder(images)
        out = Q.int8_encoder(net.encoder, scales)(images)
    err = float((out - ref).norm() / ref.norm())
    json_path = _paths(stem)[1]
    data = json.loads(json_path.read_text())
    data["int8_encoder"] = {"calibration": source, "relative_error": round(err, 5), "scales": scales}
    print(f"{json_path.name}: int8 encoder calibrated on {source}; feature error {100 * err:.2f} % (relative L2)")
    if args.route == "calibrated" or meta.get("route") == "calibrated":
        grid = _calibrated_ranges(net, args.data or str(Q.CALIBRATION_ROOT), args.views, args.max_objects)
        data["int8_conv3d"] = {"calibration": grid["source"], "agreement": grid["agreement"], "ranges": grid["conv3d"]}
        print(f"{json_path.name}: int8 3-D convolutions calibrated on {grid['source']}; occupancy at 0.3 agrees with float on {100 * grid['agreement']:.2f} % of voxels")
        if grid["fusion"] is not None:
            data["int8_fusion"] = {"calibration": grid["source"], "ranges": grid["fusion"]}
    fast = inference_model(net, "cpu", bf16="fp32") if hasattr(net, "encode_decode") else None  # float throughout: what int8 is measured against
    decoder = _decoder_ranges(net, fast, images) if fast is not None else None
    if decoder is not None:
        data["int8_decoder"] = {"calibration": source, **decoder}
        print(f"{json_path.name}: int8 decoder calibrated on {source}; context error {100 * decoder['relative_error']:.2f} % (relative L2)")
    fusion = _fusion_ranges(fast, images) if fast is not None else None
    if fusion is not None:
        data["int8_fusion"] = {"calibration": source, **fusion}
        print(f"{json_path.name}: int8 fusion calibrated on {source}; score error {100 * fusion['relative_error']:.2f} % (relative L2)")
    write_json(json_path, data)
    return 0


def _fusion_ranges(fast, images):
    """Pix2Vox++'s multi-scale context fusion: the activation ranges of its int8 form
    (:class:`p2v.models.quantized.Int8FusionScore`) on the decoder's contexts of ``images`` (from
    ``fast``, its float inference form), and the scores' relative error there; None for a model without one."""
    import torch

    from p2v.models import quantized as Q
    from p2v.models.inference import FastMultiScaleContextFusion

    if not isinstance(getattr(fast, "fusion", None), FastMultiScaleContextFusion):
        return None
    ranges = Q.calibrate_fusion(fast, images[:, :3])
    with torch.inference_mode():
        _, context = fast.encode_decode(images[:, :3])
        ref = fast.fusion.score(context)
        out = Q.Int8FusionScore(fast.fusion, ranges)(context)
    return {"relative_error": round(float((out - ref).norm() / ref.norm()), 5), "ranges": ranges}


def _decoder_ranges(net, fast, images):
    """Pix2Vox++'s decoder: the ranges of its transposed convolutions' int8 form
    (:class:`p2v.models.quantized.Int8ConvTranspose3d`) on ``images`` (``fast``: ``net``'s float
    inference form), and the contexts' relative error there; None for a model without them."""
    import torch

    from p2v.models import quantized as Q
    from p2v.models.inference import inference_model, use_int8_decoder

    if not Q.int8_decoder_names(fast):
        return None
    ranges = Q.decoder_ranges(fast, images[:, :3])
    q = inference_model(net, "cpu", bf16="fp32")
    use_int8_decoder(q, ranges)
    with torch.inference_mode():
        ref, out = fast.encode_decode(images[:, :3])[1], q.encode_decode(images[:, :3])[1]
    return {"relative_error": round(float((out - ref).norm() / ref.norm()), 5), "ranges": ranges}


def _calibrated_ranges(net, spec: str, views: int, max_objects: int) -> dict:
    """The calibrated route's 3-D convolutions and fusion: their int8 ranges
    (:func:`p2v.models.quantized.calibrated_ranges`) over the objects of ``spec`` (``ROOT[:SPLIT]``)
    with their cameras, masks and (where the model takes it) the uncalibrated prior, at 1, 2, 4, …
    up to ``views`` views; and the share of voxels whose occupancy at 0.3 the int8 form gives as
    the float one does there."""
    import torch
    from torch.utils.data import DataLoader

    from p2v.data.augment import Preprocess
    from p2v.data.r2n2 import R2N2Dataset, collate
    from p2v.models import quantized as Q
    from p2v.models.inference import inference_model, use_int8_conv3d, use_int8_fusion
    from p2v.routes import UncalibratedPrior

    root, _, split = spec.rpartition(":") if ":" in spec and not Path(spec).exists() else (spec, "", "test")
    counts = sorted({v for v in (1, 2, 4, 8) if v <= views} | {views})
    cfg = net.config
    prior = UncalibratedPrior() if cfg.prior_input else None
    keys = ("images", "masks", "K", "R", "t", "image_size", "grid_translate", "grid_scale")
    batches = []
    for v in counts:
        ds = R2N2Dataset(root, split=split, n_views=v, resolution=cfg.resolution, preprocess=Preprocess(train=False), random_views=False)
        for i, b in enumerate(DataLoader(ds, batch_size=1, collate_fn=collate)):
            if i >= max_objects:
                break
            batch = {k: b[k].float() for k in keys}
            if prior is not None:
                batch["prior"] = prior(batch["images"], cfg.prior_views)
            batches.append(batch)
    fast = inference_model(net, "cpu", bf16="fp32")
    ranges = Q.calibrated_ranges(fast, batches)
    q = inference_model(net, "cpu", bf16="fp32")
    use_int8_conv3d(q, ranges["conv3d"])
    if ranges["fusion"] is not None:
        use_int8_fusion(q, ranges["fusion"])
    agree = []
    with torch.inference_mode():
        for b in batches:
            args = [b[k] for k in ("images", "K", "R", "t", "image_size", "grid_translate", "grid_scale")]
            p, r = (m(*args, masks=b["masks"], prior=b.get("prior")).volume for m in (q, fast))
            agree.append(float(((p >= 0.3) == (r >= 0.3)).float().mean()))
    objects = len(batches) // len(counts)
    source = f"{Path(root).name}:{split}, {objects} objects at {'/'.join(map(str, counts))} views"
    return {**ranges, "source": source, "agreement": round(sum(agree) / len(agree), 5)}


if __name__ == "__main__":
    sys.exit(main())
