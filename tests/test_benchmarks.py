"""The training benchmarks run the settings they name (one small step each, no timing asserted)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def _script(name: str):
    sys.path.insert(0, str(ROOT / "scripts"))  # the scripts import benchlib beside them
    try:
        spec = importlib.util.spec_from_file_location(f"_bench_{name}", ROOT / "scripts" / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module  # dataclasses look their module up
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(ROOT / "scripts"))
    return module


def test_bench_flops_counts_every_setting_with_the_bundled_inputs():
    """The calibrated setting feeds the bundled model what it takes (silhouettes, a prior)."""
    flops = _script("bench_flops")
    f1 = flops.count(*flops.uncalibrated_setting("single-view", 1, 1), 1)
    cal = flops.count(*flops.calibrated_setting(1, 1), 1)
    assert 7.0 < f1["gflop_per_sample"] < 9.0  # Pix2Vox++/F stage 1: 7.96 GFLOP
    assert cal["gflop_per_sample"] > f1["gflop_per_sample"]


def test_bench_train_variants_step_alike():
    """Kept memory and the split batch are the same training step: from the same weights and
    batch (BatchNorm in eval mode so that slices and batch normalise alike) the same loss."""
    train = _script("bench_train")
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
