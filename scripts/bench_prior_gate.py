"""When does the uncalibrated prior help the calibrated route? The prior gate, chosen and measured.

A calibrated checkpoint with ``prior_input`` and ``hull_input`` reconstructs every object of
each set twice, with Pix2Vox++'s reconstruction as its prior and without it, at each view
count, and records per object the prior's *containment* (the fraction of its occupancy mass
inside the visual hull of the silhouettes, :func:`lsm_fusion.model.prior_containment`: the
true object lies inside its hull, a prior that sticks out contradicts the silhouettes) and
both IoUs@0.3.

The gate threshold (``LSMConfig.prior_gate``: the prior is used only when its containment
reaches it) is chosen on the ``--select`` set alone (a validation split of the training
data: categories and shape families the model trained on; with it, pooled, a kind no model
learnt, ``p2v render --categories validation``, so that the choices see what they cost on
shapes outside the training distribution) as the value that maximises the
mean IoU over its view counts; the other sets only report what that threshold gives them
beside always, never and the per-object oracle. Inputs only: containment needs no ground
truth.

The same records choose the two averages of ``LSMConfig``: with the prior (``prior_blend``,
from a containment ``prior_blend_containment``) and, for the outputs not averaged with the
prior (objects unlike the categories), with the visual hull carved at a quarter of a voxel's
footprint (``hull_blend``); per view count, the weights with the highest mean IoU on the
``--select`` set, in that order. Last, the factor with the touching hull (``hull_clip``) and
the fill that makes the output explain every silhouette (``silhouette_fill``): the model with
those choices reconstructs the ``--select`` set again and, per view count, the weight ``c`` of
``output·(1 − c + c·hull)`` and whether to fill after it, jointly, with the highest mean IoU are
chosen; every other set is reconstructed with the choices once more and reports the result with
and without them.

    python scripts/bench_prior_gate.py --checkpoint p2v/weights/lsm-ctx-fusion-32 \\
        --select data/train:val data/val_clusters:val --select-max-objects-per-category 3 16 \\
        --sets cats=data/eval_cats heldout=data/eval_heldout ood=data/eval_ood \\
        --views 1 2 3 4 5 8 --out docs/results/prior_gate

Writes ``OUT.json`` (per set and view count: means with, without, gated and oracle; the share
of objects gated out; per object the records) and ``OUT.png`` (IoU gain from the prior against
containment, per set, with the threshold).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np


def _parse_root(spec: str, default_split: str) -> tuple[str, str]:
    root, sep, split = spec.rpartition(":")
    if not sep or "/" in split or not split:
        return spec, default_split
    return root, split


def select_sets(specs: list[str], caps: list[int]) -> list[tuple[str, str, int]]:
    """``(root, split, cap)`` of each ``--select`` entry (default split ``val``): one cap for all, or one per entry."""
    if len(caps) not in (1, len(specs)):
        raise SystemExit(f"--select-max-objects-per-category: give one number or one per --select set ({len(specs)})")
    return [(*_parse_root(spec, "val"), cap) for spec, cap in zip(specs, caps * len(specs) if len(caps) == 1 else caps)]


def measure(
    model, prior, root: str, split: str, views: list[int], max_per_category: int | None, progress: bool = True, final: Any = None, only_final: bool = False
) -> list[dict[str, Any]]:
    """Per object: taxonomy, id, and per view count containment, IoU@0.3 with and without the prior
    (the candidates :func:`choose` picks from); with ``final`` (an :class:`LSMConfig` of ``model``
    with the gate and both averages chosen), also ``"clip"``: the IoU of that model's output times
    ``1 − c + c·hull`` for each ``c`` of :data:`CLIP_GRID` (``only_final``: only that)."""
    import torch
    from torch.utils.data import DataLoader
    from tqdm import tqdm

    from p2v.data.augment import Preprocess
    from p2v.data.r2n2 import R2N2Dataset, collate
    from p2v.metrics import iou

    from calib.hull import carve, silhouette_fill
    from lsm_fusion.model import FILL_THRESHOLD, FILL_VALUE
    from lsm_fusion.unproject import grid_centers

    res = model.config.resolution
    ds = R2N2Dataset(root, split=split, n_views=max(views), resolution=res, preprocess=Preprocess(train=False), random_views=False, max_objects_per_category=max_per_category)
    records = []
    loader = DataLoader(ds, batch_size=1, shuffle=False, num_workers=0, collate_fn=collate)
    for batch in tqdm(loader, desc=f"{Path(root).name}:{split}", disable=not progress):
        rec: dict[str, Any] = {"taxonomy_id": batch["taxonomy_id"][0], "model_id": batch["model_id"][0], "views": {}}
        gt = batch["voxels"].float()
        for v in views:
            args = [batch[k][:, :v] for k in ("images", "K", "R", "t", "image_size")] + [batch["grid_translate"], batch["grid_scale"]]
            masks = batch["masks"][:, :v]
            with torch.inference_mode():
                p = prior(batch["images"][:, :v], model.config.prior_views)
                if final is not None:
                    chosen = _with_config(model, final, *args, masks=masks, prior=p).volume.float()
                    cams_f = [batch[k][:, :v].float() for k in ("K", "R", "t", "image_size")]
                    centers_f = grid_centers(batch["grid_translate"].float(), batch["grid_scale"].float(), res)
                    touching = carve(masks.float(), *cams_f, centers_f, footprint=model.config.hull_footprint).hull
                    clip = [float(iou(chosen * (1 - c + c * touching), gt, thresholds=(0.3,))[0, 0]) for c in CLIP_GRID]
                    # the same, then made to explain every silhouette (LSMConfig.silhouette_fill)
                    clip_fill = [
                        float(iou(silhouette_fill(chosen * (1 - c + c * touching), touching, masks, *cams_f, centers_f, threshold=FILL_THRESHOLD, value=FILL_VALUE)[0], gt, thresholds=(0.3,))[0, 0])
                        for c in CLIP_GRID
                    ]
                    if only_final:
                        rec["views"][v] = {"clip": clip, "clip_fill": clip_fill}
                        continue
                with_p = model(*args, masks=masks, prior=p)
                without = model(*args, masks=masks, prior=None)
                # the visual hull carved at HULL_BLEND_LEVEL of a voxel's footprint (LSMConfig.hull_blend_level)
                centers = grid_centers(batch["grid_translate"].float(), batch["grid_scale"].float(), res)
                cams = [batch[k][:, :v].float() for k in ("K", "R", "t", "image_size")]
                hull = carve(masks.float(), *cams, centers, footprint=True, fraction=HULL_BLEND_LEVEL).hull
            rec["views"][v] = {
                "containment": float(with_p.prior_containment[0]),
                "with": float(iou(with_p.volume.float(), gt, thresholds=(0.3,))[0, 0]),
                "without": float(iou(without.volume.float(), gt, thresholds=(0.3,))[0, 0]),
                # the output averaged with the prior, weight w on the prior (w = 1: Pix2Vox++ alone)
                "blend": [float(iou(((1 - w) * with_p.volume.float() + w * p.float()), gt, thresholds=(0.3,))[0, 0]) for w in BLEND_GRID],
                # the same as an average of logits (LSMConfig.prior_blend_logit)
                "blend_logit": [float(iou(_logit_average(with_p.volume, p, w), gt, thresholds=(0.3,))[0, 0]) for w in BLEND_GRID],
                # the output (with / without the prior) averaged with that hull, weight w on the hull
                **{f"hull_{k}": [float(iou(((1 - w) * out.volume.float() + w * hull), gt, thresholds=(0.3,))[0, 0]) for w in HULL_BLEND_GRID] for k, out in (("with", with_p), ("without", without))},
            }
            if final is not None:
                rec["views"][v] |= {"clip": clip, "clip_fill": clip_fill}
        records.append(rec)
    return records


BLEND_GRID = tuple(round(0.1 * k, 1) for k in range(11))


BLEND_CONTAINMENT_GRID = tuple(round(0.6 + 0.05 * k, 2) for k in range(8))
HULL_BLEND_GRID = tuple(round(0.1 * k, 1) for k in range(9))
HULL_BLEND_LEVEL = 0.25  # LSMConfig.hull_blend_level's default
GATE_GRID = np.round(np.arange(0.50, 1.0001, 0.01), 2)
CLIP_GRID = tuple(round(0.1 * k, 1) for k in range(11))


def _logit_average(a, b, w: float):
    """``σ((1 − w)·logit(a) + w·logit(b))`` of probabilities clamped as ``LSMFusionNet.forward`` does."""
    import torch

    from lsm_fusion.model import _LOGIT_EPS

    odds = lambda x: torch.logit(x.float().clamp(_LOGIT_EPS, 1.0 - _LOGIT_EPS))  # noqa: E731
    return torch.sigmoid((1 - w) * odds(a) + w * odds(b))


SPACES = ("probability", "logit")


def _with_config(model, cfg, *args, **kwargs):
    """``model(*args, **kwargs)`` under config ``cfg`` (the inference choices), ``model.config`` restored."""
    old = model.config
    model.config = cfg
    try:
        return model(*args, **kwargs)
    finally:
        model.config = old


def per_view(weights: dict[int, float]) -> tuple[float, ...]:
    """Weights chosen at some view counts as an ``LSMConfig`` tuple for 1 … max: a count between two
    measured ones takes the linear interpolation of theirs (rounded to 0.001), one below the first
    measured count the first's."""
    if not weights:
        return ()
    known = sorted(weights)
    return tuple(float(np.round(np.interp(v, known, [weights[k] for k in known]), 3)) for v in range(1, known[-1] + 1))


def per_view_blend(weights: dict[int, float], spaces: dict[int, str]) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """``(prior_blend, prior_blend_logit)`` tuples for 1 … max from weights and spaces chosen at some
    view counts: interpolated as :func:`per_view` between two measured counts of the same space,
    else the lower one's (one average per view count)."""
    if not weights:
        return (), ()
    known = sorted(weights)
    prob, logit = [], []
    for v in range(1, known[-1] + 1):
        lo = max([k for k in known if k <= v], default=known[0])
        hi = min([k for k in known if k >= v], default=known[-1])
        sp = spaces.get(lo, "probability")
        w = weights[lo] if (lo == hi or spaces.get(hi, "probability") != sp) else float(np.round(np.interp(v, [lo, hi], [weights[lo], weights[hi]]), 3))
        prob.append(float(w) if sp == "probability" else 0.0)
        logit.append(float(w) if sp == "logit" else 0.0)
    return tuple(prob), (tuple(logit) if any(logit) else ())


def chosen_config(cfg, results: dict[str, Any]):
    """``cfg`` with the gate and both averages of ``results`` (no ``hull_clip``, no ``silhouette_fill``)."""
    import dataclasses

    tau, blend, blend_from, hull = _summary_args(results)
    prob, logit = per_view_blend(blend, _spaces(results))
    return dataclasses.replace(
        cfg, prior_gate=tau, prior_blend=prob, prior_blend_logit=logit, prior_blend_containment=blend_from, hull_blend=per_view(hull), hull_clip=(), silhouette_fill=()
    )


def choose_clip(records: list[dict[str, Any]], views: list[int]) -> dict[int, float]:
    """Per view count, the weight of ``hull_clip`` with the highest mean IoU on the records' ``"clip"``
    (ties: the lowest); 0 where the records have none."""
    if not records or "clip" not in records[0]["views"][views[0]]:
        return {v: 0.0 for v in views}
    return {v: float(CLIP_GRID[int(np.argmax(np.mean([r["views"][v]["clip"] for r in records], axis=0)))]) for v in views}


def choose_final(records: list[dict[str, Any]], views: list[int]) -> tuple[dict[int, float], dict[int, bool]]:
    """Per view count, the weight of ``hull_clip`` and whether to fill (``silhouette_fill``) with the
    highest mean IoU on the records' ``"clip"`` and ``"clip_fill"``, jointly (ties: no fill, the
    lowest weight); without ``"clip_fill"`` (older runs) :func:`choose_clip` and no fill."""
    if not records or "clip_fill" not in records[0]["views"][views[0]]:
        return choose_clip(records, views), {v: False for v in views}
    clip, fill = {}, {}
    for v in views:
        cands = [(float(np.mean([r["views"][v][key][k] for r in records])), -int(f), -k, f, k) for f, key in ((False, "clip"), (True, "clip_fill")) for k in range(len(CLIP_GRID))]
        *_, fill[v], k = max(cands)
        clip[v] = float(CLIP_GRID[k])
    return clip, fill


def per_view_flags(flags: dict[int, bool]) -> tuple[bool, ...]:
    """Flags chosen at some view counts as an ``LSMConfig`` tuple for 1 … max: a count between two
    measured ones takes the lower one's; ``()`` where none is set."""
    if not any(flags.values()):
        return ()
    known = sorted(flags)
    return tuple(bool(flags[max([k for k in known if k <= v], default=known[0])]) for v in range(1, known[-1] + 1))


def _fills(results: dict[str, Any]) -> dict[int, bool]:
    """Per view count, whether the final output is filled (older results: never)."""
    return {int(v): bool(f) for v, f in results.get("silhouette_fill", {}).get("views", {}).items()}


def gated(
    records: list[dict[str, Any]], v: int, tau: float, blend: float = 0.0, blend_from: float = 0.0, hull: float = 0.0, space: str = "probability"
) -> float:
    """Mean IoU with the prior used where containment reaches ``tau`` (and, where it reaches
    ``blend_from`` too, the output averaged with it at weight ``blend``, of probabilities or of
    logits: ``space``), the model without it elsewhere; the outputs not averaged with the prior
    averaged with the visual hull at weight ``hull`` (``LSMFusionNet.forward``'s order)."""
    k = BLEND_GRID.index(round(blend, 1))
    kh = HULL_BLEND_GRID.index(round(hull, 1))
    key = "blend_logit" if space == "logit" else "blend"

    def one(x: dict[str, Any]) -> float:
        used = x["containment"] >= tau
        if used and blend > 0 and x["containment"] >= blend_from:
            return x[key][k]
        src = "with" if used else "without"
        return x[f"hull_{src}"][kh] if hull > 0 else x[src]

    vals = [one(r["views"][v]) for r in records]
    return float(np.mean(vals)) if vals else float("nan")


def choose_blend(records: list[dict[str, Any]], views: list[int], tau: float) -> tuple[float, dict[int, float], dict[int, str]]:
    """``(blend_from, weights, spaces)``: the containment from which the output is averaged with the
    prior and, per view count, the prior's weight and whether probabilities or logits are averaged
    (logits only where the records have them), with the highest mean IoU over ``views`` (ties: the
    higher containment, probabilities, the lower weight: the model's own output kept most)."""
    spaces = [sp for sp in SPACES if sp == "probability" or (records and "blend_logit" in records[0]["views"][views[0]])]
    best = None
    for c in BLEND_CONTAINMENT_GRID:
        if c < tau:
            continue
        weights, chosen = {}, {}
        for v in views:
            cands = [(gated(records, v, tau, w, c, space=sp), -i, -j, sp, w) for i, sp in enumerate(spaces) for j, w in enumerate(BLEND_GRID)]
            _, _, _, chosen[v], weights[v] = max(cands)
            if weights[v] == 0:
                chosen[v] = "probability"
        score = float(np.mean([gated(records, v, tau, weights[v], c, space=chosen[v]) for v in views]))
        if best is None or score > best[0] + 1e-9:
            best = (score, c, {v: float(w) for v, w in weights.items()}, chosen)
    return (best[1], best[2], best[3]) if best else (tau, {v: 0.0 for v in views}, {v: "probability" for v in views})


def choose_threshold(records: list[dict[str, Any]], views: list[int], grid: np.ndarray) -> float:
    """The threshold with the highest mean IoU over ``views`` (ties: the lowest, the prior kept most)."""
    scores = [np.mean([gated(records, v, t) for v in views]) for t in grid]
    return float(grid[int(np.argmax(scores))])


def choose_hull_blend(
    records: list[dict[str, Any]], views: list[int], tau: float, blend: dict[int, float], blend_from: float, spaces: dict[int, str] | None = None
) -> dict[int, float]:
    """Per view count, the hull's weight with the highest mean IoU given the gate and the average
    with the prior (ties: the lowest); 0 where the records have no hull averages (older runs)."""
    if not records or "hull_with" not in records[0]["views"][views[0]]:
        return {v: 0.0 for v in views}
    return {v: float(HULL_BLEND_GRID[int(np.argmax([gated(records, v, tau, blend[v], blend_from, w, (spaces or {}).get(v, "probability")) for w in HULL_BLEND_GRID]))]) for v in views}


def choose(records: list[dict[str, Any]], views: list[int]) -> dict[str, Any]:
    """The gate threshold, then the average with the prior, then the average with the hull, chosen on
    ``records``: the results' choice entries."""
    tau = choose_threshold(records, views, GATE_GRID)
    blend_from, blend, spaces = choose_blend(records, views, tau)
    hull = choose_hull_blend(records, views, tau, blend, blend_from, spaces)
    return {
        "threshold": tau,
        "blend": {"containment": blend_from, "weights": {str(v): w for v, w in blend.items()}, "space": {str(v): sp for v, sp in spaces.items()}},
        "blend_grid": list(BLEND_GRID),
        "hull_blend": {"level": HULL_BLEND_LEVEL, "weights": {str(v): w for v, w in hull.items()}},
        "hull_blend_grid": list(HULL_BLEND_GRID),
    }


def _summary_args(results: dict[str, Any]) -> tuple[float, dict[int, float], float, dict[int, float]]:
    """``(tau, weights, blend_from, hull weights)`` of a results dict (as :func:`summarise` takes them)."""
    b = results["blend"]
    h = results.get("hull_blend", {}).get("weights", {})
    return results["threshold"], {int(v): w for v, w in b["weights"].items()}, b["containment"], {int(v): w for v, w in h.items()}


def _spaces(results: dict[str, Any]) -> dict[int, str]:
    """Per view count, whether the chosen average is of probabilities or of logits (older results: probabilities)."""
    return {int(v): sp for v, sp in results["blend"].get("space", {}).items()}


def summarise(
    records: list[dict[str, Any]],
    views: list[int],
    tau: float,
    blend: dict[int, float] | None = None,
    blend_from: float = 0.0,
    hull: dict[int, float] | None = None,
    clip: dict[int, float] | None = None,
    spaces: dict[int, str] | None = None,
    fill: dict[int, bool] | None = None,
) -> dict[str, Any]:
    out = {}
    for v in views:
        rows = [r["views"][v] for r in records]
        wb, wh = (blend or {}).get(v, 0.0), (hull or {}).get(v, 0.0)
        sp = (spaces or {}).get(v, "probability")
        out[v] = {
            "with_prior": float(np.mean([r["with"] for r in rows])),
            "without_prior": float(np.mean([r["without"] for r in rows])),
            "prior_alone": float(np.mean([r["blend"][-1] for r in rows])),
            "gated": gated(records, v, tau),
            "gated_blend": gated(records, v, tau, wb, blend_from, space=sp),
            "blend_space": sp,
            "share_blended": float(np.mean([r["containment"] >= max(tau, blend_from) for r in rows])) if wb > 0 else 0.0,
            "gated_blend_hull": gated(records, v, tau, wb, blend_from, wh, sp),
            "share_hull_blended": (1.0 - (float(np.mean([r["containment"] >= max(tau, blend_from) for r in rows])) if wb > 0 else 0.0)) if wh > 0 else 0.0,
            "oracle": float(np.mean([max(r["with"], r["without"]) for r in rows])),
            "share_gated_out": float(np.mean([r["containment"] < tau for r in rows])),
            "containment_median": float(np.median([r["containment"] for r in rows])),
        }
        if clip is not None and rows and "clip" in rows[0]:
            k = CLIP_GRID.index(round(clip.get(v, 0.0), 1))
            out[v] |= {"final_no_clip": float(np.mean([r["clip"][0] for r in rows])), "final": float(np.mean([r["clip"][k] for r in rows]))}
            if "clip_fill" in rows[0]:
                out[v] |= {"final_no_fill": out[v]["final"], "final_filled": float(np.mean([r["clip_fill"][k] for r in rows])), "fill": bool((fill or {}).get(v, False))}
                if out[v]["fill"]:
                    out[v]["final"] = out[v]["final_filled"]
    return out


def plot(results: dict[str, Any], views: list[int], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sets = list(results["sets"])
    fig, axes = plt.subplots(1, len(sets), figsize=(4.2 * len(sets), 3.6), squeeze=False, sharey=True)
    cmap = plt.get_cmap("viridis")
    for ax, name in zip(axes[0], sets):
        recs = results["sets"][name]["records"]
        for i, v in enumerate(views):
            x = [r["views"][v]["containment"] for r in recs]
            y = [r["views"][v]["with"] - r["views"][v]["without"] for r in recs]
            ax.scatter(x, y, s=8, color=cmap(i / max(len(views) - 1, 1)), label=f"{v} view{'s' if v > 1 else ''}", alpha=0.7)
        ax.axvline(results["threshold"], color="k", lw=1, ls="--")
        ax.axhline(0, color="grey", lw=0.5)
        ax.set_title(name)
        ax.set_xlabel("prior mass inside the visual hull")
    axes[0][0].set_ylabel("IoU@0.3 with prior − without")
    axes[0][-1].legend(fontsize=7, loc="lower right")
    fig.suptitle(f"prior gate: used where containment ≥ {results['threshold']:.2f} (chosen on {results['select']['name']})", fontsize=10)
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=None, help="calibrated checkpoint with prior_input and hull_input (default: the bundled one)")
    ap.add_argument(
        "--select", required=True, nargs="+", metavar="ROOT[:SPLIT]",
        help="the set(s) every choice is made on (default split: val), their objects pooled: e.g. the training data's validation split"
        " and a validation-only kind no model learnt (p2v render --categories validation)",
    )
    ap.add_argument("--sets", nargs="*", default=[], help="NAME=ROOT[:SPLIT] sets reported with that threshold (default split: test)")
    ap.add_argument("--views", type=int, nargs="+", default=[1, 2, 3, 4, 5, 8])
    ap.add_argument("--max-objects-per-category", type=int, default=None)
    ap.add_argument("--select-max-objects-per-category", type=int, nargs="+", default=[6], metavar="N", help="one for all --select sets, or one per set")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", required=True, help="output stem (OUT.json, OUT.png)")
    ap.add_argument("--prior-views", type=int, default=None, help="LSMConfig.prior_views to measure with (default: the checkpoint's)")
    ap.add_argument("--from-records", default=None, metavar="JSON", help="choose and report from the per-object records of an earlier run's OUT.json (no reconstruction)")
    args = ap.parse_args(argv)

    import torch

    from p2v.checkpoint import load_checkpoint, resolve_model
    from p2v.cpu import describe
    from p2v.io import write_json
    from p2v.models.inference import inference_model
    from p2v.routes import UncalibratedPrior

    from lsm_fusion.model import FILL_THRESHOLD, FILL_VALUE

    torch.set_num_threads(args.threads)
    if args.from_records:
        return report_from_records(args)
    net, meta = load_checkpoint(resolve_model(args.checkpoint, "calibrated"))
    cfg = net.config
    if not (getattr(cfg, "prior_input", False) and getattr(cfg, "hull_input", False)):
        raise SystemExit(f"{args.checkpoint}: needs a calibrated model with prior_input and hull_input")
    if cfg.prior_gate or cfg.prior_blend or cfg.prior_blend_logit or cfg.hull_blend:
        raise SystemExit(f"{args.checkpoint} already gates or averages its output (prior_gate / prior_blend / hull_blend); measure the model without them")
    if cfg.hull_clip or cfg.silhouette_fill:
        raise SystemExit(f"{args.checkpoint} already multiplies its output with the hull or fills it (hull_clip / silhouette_fill); measure the model without them")
    if args.prior_views is not None:
        import dataclasses

        net.config = dataclasses.replace(cfg, prior_views=args.prior_views)
    model = inference_model(net, "cpu", bf16=False)
    prior = UncalibratedPrior(None, "cpu")
    t0 = time.perf_counter()
    select = select_sets(args.select, args.select_max_objects_per_category)
    parts = [measure(model, prior, root, split, args.views, cap) for root, split, cap in select]
    sel = [r for part in parts for r in part]
    results: dict[str, Any] = {"checkpoint": args.checkpoint or "bundled", "machine": describe(), "views": args.views, "prior_views": model.config.prior_views, **choose(sel, args.views)}
    # Last, the factor with the hull, on the outputs of the model with those choices.
    final = chosen_config(model.config, results)
    again = [r for root, split, cap in select for r in measure(model, prior, root, split, args.views, cap, final=final, only_final=True)]
    for r, f in zip(sel, again):
        for v in args.views:
            r["views"][v] |= f["views"][v]
    clip, fill = choose_final(sel, args.views)
    results["hull_clip"] = {"weights": {str(v): w for v, w in clip.items()}, "grid": list(CLIP_GRID)}
    results["silhouette_fill"] = {"views": {str(v): f for v, f in fill.items()}, "threshold": FILL_THRESHOLD, "value": FILL_VALUE}
    tau, blend, blend_from, hull = _summary_args(results)
    spaces = _spaces(results)
    results |= {
        "select": {
            "name": "+".join(f"{Path(root).name}:{split}" for root, split, _ in select),
            "summary": summarise(sel, args.views, tau, blend, blend_from, hull, clip, spaces, fill),
            "parts": {f"{Path(root).name}:{split}": {"objects": len(part), "summary": summarise(part, args.views, tau, blend, blend_from, hull, clip, spaces, fill)} for (root, split, _), part in zip(select, parts)},
            "records": sel,
        },
        "sets": {},
        "note": "IoU@0.3, data set's cameras; containment = prior mass inside the visual hull of the silhouettes (inputs only)",
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    for item in args.sets:
        name, _, spec = item.partition("=")
        root, split = _parse_root(spec, "test")
        recs = measure(model, prior, root, split, args.views, args.max_objects_per_category, final=final)
        results["sets"][name] = {"root": Path(root).name, "split": split, "summary": summarise(recs, args.views, tau, blend, blend_from, hull, clip, _spaces(results), fill), "records": recs}
        results["seconds"] = time.perf_counter() - t0
        write_json(out.with_suffix(".json"), results)
    results["seconds"] = time.perf_counter() - t0
    finish(results, args.views, out)
    return 0


def _int_views(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{**r, "views": {int(k): v for k, v in r["views"].items()}} for r in records]


def report_from_records(args) -> int:
    """Choose the gate and the average again from the records of an earlier run (``--from-records``)."""
    old = json.loads(Path(args.from_records).read_text())
    sel = _int_views(old["select"]["records"])
    views = [int(v) for v in old["views"]]
    results = {**{k: old[k] for k in ("checkpoint", "machine", "note", "prior_views") if k in old}, "views": views, **choose(sel, views)}
    # The records' "clip" values are of the model with the old run's choices: valid only if these are the same.
    same = all(results.get(k) == old.get(k) for k in ("threshold", "blend", "hull_blend"))  # (a "space" entry counts: older runs had none)
    clip, fill = choose_final(sel, views) if same else ({v: 0.0 for v in views}, {v: False for v in views})
    if not same:
        for r in sel:
            for x in r["views"].values():
                x.pop("clip", None)
                x.pop("clip_fill", None)
    results["hull_clip"] = {"weights": {str(v): w for v, w in clip.items()}, "grid": list(CLIP_GRID)}
    results["silhouette_fill"] = {"views": {str(v): f for v, f in fill.items()}, **{k: old.get("silhouette_fill", {}).get(k) for k in ("threshold", "value") if k in old.get("silhouette_fill", {})}}
    tau, blend, blend_from, hull = _summary_args(results)
    results |= {
        "select": {"name": old["select"]["name"], "summary": summarise(sel, views, tau, blend, blend_from, hull, clip, _spaces(results), fill), "records": sel},
        "sets": {},
        "from_records": Path(args.from_records).name,
    }
    for name, entry in old["sets"].items():
        recs = _int_views(entry["records"])
        if not same:
            for r in recs:
                for x in r["views"].values():
                    x.pop("clip", None)
                    x.pop("clip_fill", None)
        results["sets"][name] = {**{k: entry[k] for k in ("root", "split") if k in entry}, "summary": summarise(recs, views, tau, blend, blend_from, hull, clip, _spaces(results), fill), "records": recs}
    finish(results, views, Path(args.out))
    return 0


def finish(results: dict[str, Any], views: list[int], out: Path) -> None:
    """Write OUT.json and OUT.png and print the summary."""
    from p2v.io import write_json

    out.parent.mkdir(parents=True, exist_ok=True)
    write_json(out.with_suffix(".json"), results)
    sel = results["select"]["records"]
    tau, blend, blend_from, hull = _summary_args(results)
    results_plot = {**results, "sets": {results["select"]["name"]: {"records": sel}, **results["sets"]}}
    plot(results_plot, views, out.with_suffix(".png"))
    print(
        f"threshold {tau:.2f}, averaged with the prior from containment {blend_from:.2f} at weights "
        + " ".join(f"{v}v {w:.1f}{' (logits)' if _spaces(results).get(v) == 'logit' else ''}" for v, w in blend.items())
        + ", with the hull elsewhere at " + " ".join(f"{v}v {w:.1f}" for v, w in hull.items())
        + ", times the hull at " + " ".join(f"{v}v {w:.1f}" for v, w in results.get("hull_clip", {}).get("weights", {}).items())
        + ", filled at " + (" ".join(f"{v}v" for v, f in _fills(results).items() if f) or "no view count")
        + f" (chosen on {results['select']['name']})"
    )
    for name, entry in [(results["select"]["name"], results["select"])] + list(results["sets"].items()):
        s = entry["summary"]
        print(f"{name}: " + "  ".join(f"{v}v with {s[v]['with_prior']:.3f} without {s[v]['without_prior']:.3f} gated {s[v]['gated']:.3f} (out {s[v]['share_gated_out']:.0%}) +average {s[v]['gated_blend']:.3f} ({s[v]['share_blended']:.0%}) +hull {s[v]['gated_blend_hull']:.3f} ({s[v]['share_hull_blended']:.0%}) final {s[v].get('final', float('nan')):.3f} (unfilled {s[v].get('final_no_fill', float('nan')):.3f}) prior {s[v]['prior_alone']:.3f}" for v in views))


if __name__ == "__main__":
    sys.exit(main())
