"""Evaluation as the paper and the official code do it, for either route.

For each test sample the first n views are used (n in ``view_counts``); IoU at thresholds
0.2/0.3/0.4/0.5 and F-Score@1 % are accumulated per category, reported as the mean over
samples (the official code) and the mean over categories. The high-resolution protocol
upsamples 64³/128³ predictions to 256³ before the IoU, against 256³ ground truth.

Pix2Vox++ is evaluated efficiently: each sample's views go through encoder and decoder once
(as many as the largest view count), and the fusion + refiner run per view count on the
first n coarse volumes, which gives exactly the result of a separate forward pass. The
model runs through the inference fast path (``EvalConfig.fast``, see
:mod:`p2v.models.inference`); ``scripts/bench.py`` checks that its IoU matches fp32.
"""

from __future__ import annotations

import contextlib

import time
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from p2v.errors import P2VError

VIEW_COUNTS = (1, 2, 3, 4, 5, 8, 12, 16, 20)
THRESHOLDS = (0.2, 0.3, 0.4, 0.5)


@dataclass
class EvalConfig:
    view_counts: tuple[int, ...] = VIEW_COUNTS
    thresholds: tuple[float, ...] = THRESHOLDS
    fscore: bool = True
    fscore_threshold: float = 0.3  # iso-level for the predicted surface
    hires: int | None = None  # 256: the high-resolution protocol
    batch_size: int = 8
    workers: int = 2
    bf16: bool = True  # bf16 weights + autocast where the device has bf16 (fast path only)
    fast: bool = True  # p2v.models.inference fast path on a copy of the model; False: the model as it is, fp32


def predict_view_counts(model: nn.Module, route, batch: dict[str, Any], view_counts: tuple[int, ...]) -> dict[int, torch.Tensor]:
    """Occupancy (B,R,R,R) for each view count, using the first n views of the batch."""
    images = batch["images"]
    out: dict[int, torch.Tensor] = {}
    if route.name == "uncalibrated" and hasattr(model, "encode_decode"):
        b, v = images.shape[:2]
        coarse, context = model.encode_decode(images.flatten(0, 1))
        coarse = coarse.unflatten(0, (b, v))
        context = context.unflatten(0, (b, v))
        for n in view_counts:
            res = model.fuse_and_refine(coarse[:, :n].flatten(0, 1), context[:, :n].flatten(0, 1), n)
            out[n] = res.volume.float()
        return out
    for n in view_counts:
        out[n] = route.forward(model, batch, n).volume.float()
    return out


@torch.inference_mode()
def evaluate(model: nn.Module, route, dataset, cfg: EvalConfig, device: torch.device | str = "cpu", gt_hires=None, progress: bool = True) -> dict[str, Any]:
    """Evaluate ``model`` on ``dataset`` (which must yield at least max(view_counts) views).

    ``gt_hires(model_id, taxonomy_id) -> (256,256,256) array`` provides ground truth for the
    high-resolution protocol.
    """
    from torch.utils.data import DataLoader
    from tqdm import tqdm

    from p2v.data.r2n2 import collate, skip_bad_samples
    from p2v.metrics import MetricAccumulator, fscore, iou, upsample_volume
    from p2v.models.inference import inference_autocast, inference_model
    from p2v.train import to_device

    device = torch.device(device)
    model = None if model is None else inference_model(model, device, cfg.bf16, cfg.fast)  # None: a route without a network (the visual hull)
    loader = skip_bad_samples(DataLoader(dataset, batch_size=cfg.batch_size, shuffle=False, num_workers=cfg.workers, collate_fn=collate), dataset)
    from p2v.synth.categories import TAXONOMY_NAMES  # the 13, the held-out categories, the shape families

    acc = MetricAccumulator(taxonomy_names=TAXONOMY_NAMES)
    counts = tuple(sorted(set(cfg.view_counts)))
    seconds = 0.0
    n_samples = 0
    for batch in tqdm(loader, desc="evaluating", disable=not progress):
        if batch["images"].shape[1] < counts[-1]:
            raise P2VError(f"evaluation needs {counts[-1]} views per sample, the data set yields {batch['images'].shape[1]}")
        batch = to_device(batch, device)
        t0 = time.perf_counter()
        with inference_autocast(model, device) if model is not None else contextlib.nullcontext():
            preds = predict_view_counts(model, route, batch, counts)
        seconds += time.perf_counter() - t0
        n_samples += batch["images"].shape[0]
        gt = batch["voxels"].float()
        for n, pred in preds.items():
            if cfg.hires:
                if gt_hires is None:
                    raise P2VError("the high-resolution protocol needs 256³ ground truth (ShapeNetVox256)")
                pred_eval = upsample_volume(pred, cfg.hires)
                gt_eval = torch.stack([torch.as_tensor(gt_hires(m, c)).float() for m, c in zip(batch["model_id"], batch["taxonomy_id"])]).to(pred.device)
            else:
                pred_eval, gt_eval = pred, gt
            # F-Score on the network's own grid (marching cubes of a 256³ upsampling adds nothing but cost).
            extra = {"fscore@1%": fscore(pred.cpu(), gt.cpu(), level=cfg.fscore_threshold)} if cfg.fscore else None
            acc.add_iou(batch["taxonomy_id"], iou(pred_eval, gt_eval, thresholds=cfg.thresholds).cpu(), cfg.thresholds, key=n, sample_ids=batch["model_id"], extra=extra)
    return {
        "view_counts": list(counts),
        "thresholds": list(cfg.thresholds),
        "samples": n_samples,
        "seconds_per_sample": seconds / max(n_samples, 1),
        "results": acc.summary(),
    }


def summary_table(summary: dict[str, Any], threshold: float = 0.3) -> tuple[list[str], list[list[str]]]:
    """Rows of the Markdown table: one per view count, IoU@t (samples / categories) and F-Score."""
    headers = ["views", f"IoU@{threshold:g} (mean over samples)", f"IoU@{threshold:g} (mean over categories)", "F-Score@1%"]
    rows = []
    for n in summary["view_counts"]:
        r = summary["results"][str(n)]
        f = r["mean_over_samples"].get("fscore@1%")
        rows.append([str(n), f"{r['mean_over_samples'][f'iou@{threshold:g}']:.4f}", f"{r['mean_over_categories'][f'iou@{threshold:g}']:.4f}", "–" if f is None else f"{f:.4f}"])
    return headers, rows


def per_category_table(summary: dict[str, Any], threshold: float = 0.3) -> tuple[list[str], list[list[str]]]:
    """Rows of the per-category table: IoU@t at each view count, and the category-mean floor if present."""
    key = f"iou@{threshold:g}"
    counts = summary["view_counts"]
    floor = summary.get("baseline", {}).get("category-mean")
    floor = None if not floor or "skipped" in floor else floor
    headers = ["category", "n"] + [f"{n} view{'s' if n > 1 else ''}" for n in counts] + (["floor"] if floor else [])
    first = summary["results"][str(counts[0])]["per_category"]
    rows = []
    for tax, entry in first.items():
        row = [f"{entry['name']} ({tax})", str(entry["n"])]
        row += [f"{summary['results'][str(n)]['per_category'][tax][key]:.4f}" for n in counts]
        if floor:
            f = floor["per_category"].get(tax)
            row.append("–" if f is None else f"{f['iou@0.3']:.4f}")
        rows.append(row)
    return headers, rows
