"""The category-mean floor: what a network must beat to have learnt more than the category prior.

For every category the mean of its training voxel grids is a probability grid (the fraction
of training objects occupying each voxel). Thresholded, it is the best single shape that
ignores the images. The threshold is chosen per category on the validation split (the one
maximising the mean IoU there), then the grid is scored on the test split exactly like a
network's prediction. The floor is the same at every view count: it sees no view.

    floor = CategoryMeanBaseline.fit(root, split_file=None, resolution=32)
    floor.predict("03001627")           # (R, R, R) float32 occupancy in {0, 1}
    floor.score(root, "test")           # {"mean_over_samples": ..., "per_category": ...}

The floor is an optional extra of an evaluation: :func:`category_mean_floor` scores it or
says why it cannot (a test-only data root has no training voxels), so the network's results
are never lost to it.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from p2v.errors import P2VError

THRESHOLD_GRID = tuple(np.round(np.arange(0.05, 0.951, 0.05), 2).tolist())


def _voxel_files(
    root: Path, split: str, resolution: int, split_file, categories, max_objects_per_category: int | None = None
) -> list[tuple[str, str, Path]]:
    """(taxonomy_id, model_id, binvox path) of one split's models that have voxels on disk."""
    from p2v.data.r2n2 import _load_split_entries, _select_models

    entries, split_path = _load_split_entries(root, split_file)
    models = _select_models(entries, split, categories, max_objects_per_category, split_path)
    vox_root = root / f"ShapeNetVox{resolution}"
    out = []
    for m in models:
        p = vox_root / m.taxonomy_id / m.model_id / "model.binvox"
        if p.is_file():
            out.append((m.taxonomy_id, m.model_id, p))
    return out


def _read(path: Path) -> np.ndarray:
    from p2v.data.binvox import read_binvox

    return read_binvox(path)[0].astype(bool)


def iou_at(prob: np.ndarray, gts: np.ndarray, threshold: float) -> np.ndarray:
    """IoU of ``prob >= threshold`` against each of ``gts`` (N, R, R, R) bool: (N,), by :func:`p2v.metrics.iou`."""
    from p2v.metrics import iou

    pred = np.broadcast_to(prob, gts.shape).copy()  # one grid against N
    return iou(pred, gts, thresholds=(threshold,))[:, 0].numpy().astype(np.float64)


@dataclass
class CategoryMeanBaseline:
    """Per category: the mean training grid and its threshold (chosen on val, or fixed)."""

    resolution: int
    means: dict[str, np.ndarray] = field(default_factory=dict)  # taxonomy id -> (R,R,R) float32 in [0, 1]
    thresholds: dict[str, float] = field(default_factory=dict)
    train_counts: dict[str, int] = field(default_factory=dict)

    @classmethod
    def fit(
        cls,
        root: str | os.PathLike,
        split_file: str | os.PathLike | None = None,
        resolution: int = 32,
        categories: Iterable[str] | None = None,
        threshold: float | None = None,
    ) -> CategoryMeanBaseline:
        """Mean grids from the train split; thresholds from val (``threshold`` fixes one for all)."""
        root = Path(root)
        train = _voxel_files(root, "train", resolution, split_file, categories)
        if not train:
            raise P2VError("the category-mean baseline needs training voxels; the train split has none on disk", root)
        sums: dict[str, np.ndarray] = {}
        counts: dict[str, int] = {}
        for tax, _, p in train:
            v = _read(p)
            sums[tax] = sums.get(tax, np.zeros(v.shape, np.float64)) + v
            counts[tax] = counts.get(tax, 0) + 1
        base = cls(resolution, {t: (s / counts[t]).astype(np.float32) for t, s in sums.items()}, {}, counts)
        if threshold is not None:
            base.thresholds = {t: float(threshold) for t in base.means}
            return base
        try:
            val = _voxel_files(root, "val", resolution, split_file, categories)
        except P2VError:
            val = []
        by_cat: dict[str, list[np.ndarray]] = {}
        for tax, _, p in val:
            by_cat.setdefault(tax, []).append(_read(p))
        for tax, mean in base.means.items():
            gts = by_cat.get(tax)
            if not gts:
                base.thresholds[tax] = 0.3  # no validation objects: the evaluation's threshold
                continue
            g = np.stack(gts)
            scores = [iou_at(mean, g, t).mean() for t in THRESHOLD_GRID]
            base.thresholds[tax] = float(THRESHOLD_GRID[int(np.argmax(scores))])
        return base

    def predict(self, taxonomy_id: str) -> np.ndarray:
        """The category's floor shape: (R, R, R) float32, 1 where the mean reaches its threshold."""
        if taxonomy_id not in self.means:
            raise P2VError(f"the category-mean baseline has no training objects of category {taxonomy_id}")
        return (self.means[taxonomy_id] >= self.thresholds[taxonomy_id]).astype(np.float32)

    def score(
        self,
        root: str | os.PathLike,
        subset: str = "test",
        split_file=None,
        categories: Iterable[str] | None = None,
        max_objects_per_category: int | None = None,
    ) -> dict:
        """IoU of the floor on a split, as :class:`p2v.metrics.MetricAccumulator` summarises it.

        The prediction is binary, so IoU at every threshold equals IoU at its own; reported
        under ``iou@0.3`` (the headline key) with the chosen thresholds beside it.
        """
        from p2v.metrics import MetricAccumulator
        from p2v.synth.categories import TAXONOMY_NAMES  # the 13, the held-out categories, the shape families

        files = _voxel_files(Path(root), subset, self.resolution, split_file, categories, max_objects_per_category)
        acc = MetricAccumulator(taxonomy_names=TAXONOMY_NAMES)
        for tax, model_id, p in files:
            if tax not in self.means:
                continue
            value = float(iou_at(self.predict(tax), _read(p)[None], 0.5)[0])
            acc.add([tax], {"iou@0.3": [value]}, key="category-mean", sample_ids=[model_id])
        if not len(acc):
            raise P2VError(f"no {subset} objects of the baseline's categories to score", root)
        out = acc.summary()["category-mean"]
        out["thresholds"] = dict(self.thresholds)
        out["train_objects"] = dict(self.train_counts)
        return out


def category_mean_floor(
    root: str | os.PathLike,
    subset: str = "test",
    split_file=None,
    resolution: int = 32,
    categories: Iterable[str] | None = None,
    max_objects_per_category: int | None = None,
) -> dict:
    """The floor fitted and scored (:meth:`CategoryMeanBaseline.score`'s dict), or ``{"skipped": reason}``.

    The reason is the one line of the :class:`P2VError` that stopped it, without the data
    root's path (e.g. a split with no training objects, or none on disk).
    """
    try:
        floor = CategoryMeanBaseline.fit(root, split_file, resolution, categories)
        return floor.score(root, subset, split_file, categories, max_objects_per_category)
    except P2VError as e:
        text = str(e)
        if e.path and text.startswith(f"{e.path}: "):
            text = text[len(e.path) + 2 :]
        return {"skipped": text}
