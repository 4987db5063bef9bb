"""Self-assessment benchmark: silhouette agreement of good and failed reconstructions.

For every object of a rendered root: the bundled models reconstruct from clean inputs and
from corrupted ones (a mask that keeps a table, an inflated mask, a shifted mask, another
object's mask, a wrong camera); per case the agreement of each view (p2v's self-assessment)
and the IoU@0.3 with the ground truth are recorded.

    python scripts/bench_self_assessment.py DATA docs/results/self_assessment.json [--max-objects N]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from PIL import Image

import p2v
from calib.cameras import r2n2_cameras
from p2v.data.binvox import read_binvox
from p2v.data.r2n2 import read_metadata, read_split
from p2v.io import write_text


def objects(root: Path):
    for e in read_split(root / "split.json"):
        for part in ("train", "val", "test"):
            for m in e[part]:
                yield e["taxonomy_id"], e["taxonomy_name"], m


def load(root: Path, tax: str, mid: str, views: list[int]):
    folder = root / "ShapeNetRendering" / tax / mid / "rendering"
    rgba = [np.asarray(Image.open(folder / f"{v:02d}.png").convert("RGBA")).copy() for v in views]
    meta = read_metadata(folder / "rendering_metadata.txt")[views]
    cams = r2n2_cameras(meta, rgba[0].shape[1])
    gt = read_binvox(root / "ShapeNetVox32" / tax / mid / "model.binvox")[0].astype(np.float32)
    return rgba, cams, gt


RNG = np.random.default_rng(0)


def table_colour(shape):
    """A wood-like texture (H, W, 3)."""
    h, w = shape
    base = np.array([150, 105, 60], np.float32)
    stripes = 20 * np.sin(np.arange(w)[None, :] / 3.0 + RNG.uniform(0, 6))
    noise = RNG.normal(0, 8, (h, w, 1))
    return np.clip(base[None, None] + stripes[..., None] + noise, 0, 255).astype(np.uint8)


def corrupt(rgba: np.ndarray, kind: str, other: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(image RGBA with the RGB of what the bad mask keeps, bad mask uint8)."""
    a = rgba[..., 3] >= 128
    h, w = a.shape
    ys, xs = np.nonzero(a)
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    side = max(x1 - x0, y1 - y0)
    if kind == "table":
        # the mask keeps the object and the table top it stands on: a band from below its middle down to 25 % of the image
        # below it, over the image's whole width (a table reaches past the frame)
        m = a.copy()
        top = int(y0 + 0.6 * (y1 - y0))
        m[top : min(h, y1 + int(0.25 * h)), :] = True
    elif kind == "inflated":
        r = max(2, int(0.15 * side))
        m = cv2.dilate(a.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))).astype(bool)
    elif kind == "shifted":
        dx = int(0.3 * side)
        m = np.zeros_like(a)
        m[:, dx:] = a[:, :-dx]
        m |= False
    elif kind == "other":
        m = other[..., 3] >= 128
    else:
        raise ValueError(kind)
    out = rgba.copy()
    bg = table_colour((h, w))
    extra = m & ~a
    out[..., :3][extra] = bg[extra]
    if kind == "other":  # the other object's pixels, this object's mask: the network sees the other object's silhouette filled with this one's texture
        out[..., :3][m & a] = rgba[..., :3][m & a]
    out[..., 3] = np.where(m, 255, 0).astype(np.uint8)
    return out, out[..., 3].copy()


def wrong_camera(cams, index: int, deg: float = 90.0):
    """cams with view ``index`` turned by ``deg`` of azimuth about +Y (the object's up)."""
    from calib.cameras import Cameras

    th = np.deg2rad(deg)
    Ry = torch.tensor([[np.cos(th), 0, np.sin(th)], [0, 1, 0], [-np.sin(th), 0, np.cos(th)]], dtype=cams.R.dtype)
    R = cams.R.clone()
    R[index] = cams.R[index] @ Ry  # x_cam = R Ry X: the camera sees the object turned
    return Cameras(cams.K, R, cams.t, cams.size)


def gt_iou(prob: np.ndarray, gt: np.ndarray) -> float:
    p = prob >= 0.3
    g = gt >= 0.5
    return float((p & g).sum() / max((p | g).sum(), 1))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("data")
    ap.add_argument("out")
    ap.add_argument("--max-objects", type=int)
    ap.add_argument("--per-category", type=int)
    args = ap.parse_args()
    root = Path(args.data)
    unc = p2v.load_model("pix2voxpp-F-32")
    lsm = p2v.load_model("lsm-ctx-fusion-32")
    objs = list(objects(root))
    if args.per_category:
        seen: dict[str, int] = {}
        keep = []
        for o in objs:
            seen[o[0]] = seen.get(o[0], 0) + 1
            if seen[o[0]] <= args.per_category:
                keep.append(o)
        objs = keep
    objs = objs[: args.max_objects]
    rows = []
    t_start = time.perf_counter()
    for k, (tax, name, mid) in enumerate(objs):
        other_tax, _, other_mid = objs[(k + len(objs) // 2) % len(objs)]
        rgba, cams, gt = load(root, tax, mid, [0, 2, 4, 6])
        other, _, _ = load(root, other_tax, other_mid, [0, 2, 4, 6])

        def run(case: str, route: str, imgs, masks=None, poses=None, bad: int | None = None):
            t0 = time.perf_counter()
            rec = p2v.reconstruct(imgs, poses=poses, masks=masks, model=unc, lsm_model=lsm, names=[f"{i:02d}.png" for i in range(len(imgs))])
            sa = rec.report["self_assessment"]
            ag = [v["agreement"] for v in sa["views"]]
            rows.append({
                "object": f"{tax}/{mid}", "category": name, "route": route, "views": len(imgs), "case": case, "bad_view": bad,  # noqa: B023 (run() is called within its iteration)
                "agreement": ag, "mask_area_fraction": [v["mask_area_fraction"] for v in sa["views"]],
                "touches_border": [v["touches_border"] for v in sa["views"]],
                "gt_iou": gt_iou(rec.probabilities, gt), "assess_seconds": sa["seconds"], "seconds": time.perf_counter() - t0,  # noqa: B023
            })

        # uncalibrated, 1 view: clean and four bad masks
        run("clean", "uncalibrated", rgba[:1])
        for kind in ("table", "inflated", "shifted", "other"):
            im, m = corrupt(rgba[0], kind, other[0])
            run(kind, "uncalibrated", [im], masks=[m], bad=0)
        # uncalibrated, 3 views: one bad (shifted / table) among good ones
        run("clean", "uncalibrated", rgba[:3])
        im, m = corrupt(rgba[1], "shifted", other[1])
        run("shifted", "uncalibrated", [rgba[0], im, rgba[2]], masks=[rgba[0][..., 3], m, rgba[2][..., 3]], bad=1)
        # calibrated, 4 views with the true cameras: clean, one wrong camera, one bad mask
        run("clean", "calibrated", rgba, poses=cams)
        run("wrong-camera", "calibrated", rgba, poses=wrong_camera(cams, 1), bad=1)
        for kind in ("shifted", "inflated", "table"):
            im, m = corrupt(rgba[1], kind, other[1])
            imgs = [rgba[0], im, rgba[2], rgba[3]]
            run(kind, "calibrated", imgs, masks=[x[..., 3] for x in imgs], poses=cams, bad=1)
        print(f"{k + 1}/{len(objs)} {name} {time.perf_counter() - t_start:.0f} s", file=sys.stderr, flush=True)
        write_text(args.out, json.dumps(rows))
    write_text(args.out, json.dumps(rows))


if __name__ == "__main__":
    main()
