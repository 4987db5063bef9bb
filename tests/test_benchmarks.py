"""The training benchmarks run the settings they name (one small step each, no timing asserted)."""

from __future__ import annotations

import torch


def test_bench_flops_counts_every_setting_with_the_bundled_inputs(load_script):
    """The calibrated setting feeds the bundled model what it takes (silhouettes, a prior)."""
    flops = load_script("bench_flops")
    f1 = flops.count(*flops.uncalibrated_setting("single-view", 1, 1), 1)
    cal = flops.count(*flops.calibrated_setting(1, 1), 1)
    assert 7.0 < f1["gflop_per_sample"] < 9.0  # Pix2Vox++/F stage 1: 7.96 GFLOP
    assert cal["gflop_per_sample"] > f1["gflop_per_sample"]


def test_bench_train_variants_step_alike(load_script):
    """Kept memory and the split batch are the same training step: from the same weights and
    batch (BatchNorm in eval mode so that slices and batch normalise alike) the same loss."""
    train = load_script("bench_train")
    batch = train.synthetic_batch(2, 1, 32, torch.device("cpu"))
    losses = {}
    for name in ("fp32", "fp32_keep", "fp32_keep_split2"):
        tr = train.Trainer(train.VARIANTS[name], "single-view", 32, "F", torch.device("cpu"), 1)
        for m in tr.model.modules():
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                m.eval()
        losses[name] = tr.step(batch, 1)
        if tr.splitter is not None:
            tr.splitter.close()
    from p2v.cpu import keep_freed_memory

    keep_freed_memory(False)
    assert abs(losses["fp32_keep"] - losses["fp32"]) < 1e-6 and abs(losses["fp32_keep_split2"] - losses["fp32"]) < 1e-4, losses


def test_bench_coherence_poses_merges_runs_of_one_setting_and_refuses_others(load_script, tmp_path, monkeypatch):
    """``--merge``: each set measured in its own run, one summary (and plot against a baseline run); a run with other options is refused."""
    import json
    import sys

    import pytest

    bench = load_script("bench_coherence_poses")
    coh = {"median_rotation_deg": 10.0, "median_rotation_mod_half_turn_deg": 5.0, "within_10deg": 0.5, "median_center_pct": 9.0}
    per = {str(n): {"coherence": coh, "seconds_per_object": 0.1 * n, "feature_seconds_per_object": 0.1, "cpu_seconds_per_object": 0.2 * n} for n in (2, 4, 8)}
    runs = []
    for name in ("categories", "heldout"):
        run = {"gauge": "first view", "views": [2, 4, 8], "features": True, "photo": True, "options": {"photo_weight": 0.2}, "load_before": [1.0], "seconds": 3.0,
               "sets": {name: {"objects": 2, "per_view_count": per}}}
        runs.append(tmp_path / f"{name}.json")
        runs[-1].write_text(json.dumps(run))
    base = tmp_path / "base.json"
    base.write_text(json.dumps({**run, "photo": False, "sets": {"heldout": {"objects": 2, "per_view_count": per}}}))
    out = tmp_path / "merged.json"
    monkeypatch.setattr(sys, "argv", ["bench", "--merge", *map(str, runs), "--out-json", str(out), "--out-png", str(tmp_path / "m.png"), "--baseline-json", str(base)])
    assert bench.main() == 0
    merged = json.loads(out.read_text())
    assert list(merged["sets"]) == ["categories", "heldout"] and [r["sets"] for r in merged["runs"]] == [["categories"], ["heldout"]]
    assert (tmp_path / "m.png").stat().st_size > 0
    monkeypatch.setattr(sys, "argv", ["bench", "--merge", str(runs[0]), str(base), "--out-json", str(out)])
    with pytest.raises(SystemExit, match="other options"):
        bench.main()
