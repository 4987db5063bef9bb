"""Nothing computed is lost: a finished evaluation is written even where an optional extra
(the category-mean floor, the plot) cannot be made."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from p2v.cli import main

SAMPLE = Path(__file__).resolve().parent.parent / "p2v" / "examples" / "sample"


@pytest.fixture
def test_only_root(tmp_path) -> Path:
    """The bundled sample (3 objects of 3 categories) with every object in the test split and none in train/val."""
    root = tmp_path / "data"
    shutil.copytree(SAMPLE, root)
    split = json.loads((root / "split.json").read_text())
    for e in split:
        e.update(train=[], val=[], test=e["train"] + e["val"] + e["test"])
    (root / "split.json").write_text(json.dumps(split))
    return root


def _eval(checkpoints, root: Path, out: Path, *extra: str) -> int:
    return main(["eval", "--model", str(checkpoints["uncalibrated"]), "--data", str(root), "--out", str(out), "--views", "1", "--no-fscore", "--batch-size", "3", "--workers", "0", *extra])


def test_eval_on_a_test_only_root_writes_its_results_and_skips_the_floor(checkpoints, test_only_root, tmp_path, capsys):
    out = tmp_path / "eval"
    assert _eval(checkpoints, test_only_root, out) == 0
    summary = json.loads((out / "eval.json").read_text())
    assert summary["samples"] == 3
    iou = summary["results"]["1"]["mean_over_samples"]["iou@0.3"]
    assert 0.0 <= iou <= 1.0
    skipped = summary["baseline"]["category-mean"]["skipped"]
    assert "training voxels" in skipped and str(test_only_root) not in skipped
    notes = [line for line in capsys.readouterr().err.splitlines() if "floor skipped" in line]
    assert len(notes) == 1 and notes[0].startswith("p2v eval: note:")
    md = (out / "eval.md").read_text()
    assert "floor" not in md and f"{iou:.4f}" in md
    assert (out / "iou_vs_views.png").stat().st_size > 1000


def test_a_failing_plot_is_a_warning_and_the_results_stay(checkpoints, test_only_root, tmp_path, capsys, monkeypatch):
    import p2v.plots

    def broken(*args, **kwargs):
        raise RuntimeError("no backend")

    monkeypatch.setattr(p2v.plots, "plot_iou_vs_views", broken)
    out = tmp_path / "eval"
    assert _eval(checkpoints, test_only_root, out, "--no-baseline") == 0
    summary = json.loads((out / "eval.json").read_text())
    assert summary["samples"] == 3 and "baseline" not in summary  # --no-baseline: not asked for, not reported
    assert (out / "eval.md").is_file() and not (out / "iou_vs_views.png").exists()
    warnings = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert warnings == ["p2v eval: warning: iou_vs_views.png not written (RuntimeError: no backend)"]


def test_category_mean_floor_scores_or_says_why_not(test_only_root):
    from p2v.baseline import category_mean_floor

    assert set(category_mean_floor(test_only_root)) == {"skipped"}
    split = json.loads((test_only_root / "split.json").read_text())
    for e in split:
        e["train"] = list(e["test"])
    (test_only_root / "split.json").write_text(json.dumps(split))
    floor = category_mean_floor(test_only_root)
    # the same objects in train and test, one per category: the mean grid is the object itself
    assert floor["mean_over_samples"]["iou@0.3"] == pytest.approx(1.0)
    assert floor["n_samples"] == 3
