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
