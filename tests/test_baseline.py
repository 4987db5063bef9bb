"""The category-mean floor on a hand-made data root: mean grids, thresholds chosen on val, test IoU."""

from __future__ import annotations

import json

import numpy as np
import pytest

from p2v.errors import P2VError


def _cube(n: int, r: int = 32) -> np.ndarray:
    g = np.zeros((r, r, r), bool)
    g[:n, :n, :n] = True
    return g


@pytest.fixture
def root(tmp_path):
    from p2v.data.binvox import write_binvox

    grids = {
        "02933112": {"train": {"t1": _cube(16), "t2": _cube(8)}, "val": {"v1": _cube(16)}, "test": {"x1": _cube(8), "x2": _cube(16)}},
        "02958343": {"train": {"c1": _cube(4)}, "val": {}, "test": {"y1": _cube(4)}},
    }
    split = []
    for tax, parts in grids.items():
        entry = {"taxonomy_id": tax, "taxonomy_name": tax}
        for part, models in parts.items():
            entry[part] = sorted(models)
            for mid, g in models.items():
                write_binvox(tmp_path / "ShapeNetVox32" / tax / mid / "model.binvox", g)
        split.append(entry)
    (tmp_path / "split.json").write_text(json.dumps(split))
    return tmp_path


def test_category_mean_floor_on_a_hand_made_set(root):
    from p2v.baseline import CategoryMeanBaseline

    floor = CategoryMeanBaseline.fit(root)
    # cabinet: the mean is 1 in the 8-cube and 0.5 in the rest of the 16-cube
    m = floor.means["02933112"]
    assert m[0, 0, 0] == 1.0 and m[12, 12, 12] == 0.5 and m[20, 20, 20] == 0.0
    # val holds the 16-cube: any threshold <= 0.5 is perfect; the first of the grid is taken
    assert floor.thresholds["02933112"] == 0.05
    assert floor.predict("02933112").sum() == 16**3
    assert floor.thresholds["02958343"] == 0.3  # no validation objects: the evaluation's threshold
    s = floor.score(root, "test")
    cab = s["per_category"]["02933112"]["iou@0.3"]
    assert cab == pytest.approx((8**3 / 16**3 + 1.0) / 2)
    assert s["per_category"]["02958343"]["iou@0.3"] == 1.0
    assert s["mean_over_samples"]["iou@0.3"] == pytest.approx((8**3 / 16**3 + 1.0 + 1.0) / 3)
    assert s["n_samples"] == 3 and s["train_objects"] == {"02933112": 2, "02958343": 1}


def test_fixed_threshold_and_errors(root, tmp_path):
    from p2v.baseline import CategoryMeanBaseline

    floor = CategoryMeanBaseline.fit(root, threshold=0.75)
    assert floor.predict("02933112").sum() == 8**3
    with pytest.raises(P2VError, match="no training objects"):
        floor.predict("04379243")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "split.json").write_text(json.dumps([{"taxonomy_id": "02933112", "taxonomy_name": "c", "train": [], "val": [], "test": []}]))
    with pytest.raises(P2VError, match="training voxels"):
        CategoryMeanBaseline.fit(tmp_path / "empty")
