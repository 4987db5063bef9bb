"""Shared fixtures: one thread count for the suite, untrained checkpoints of both routes."""

import os
from pathlib import Path

import pytest
import torch

torch.set_num_threads(min(2, os.cpu_count() or 1))


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> dict[str, Path]:
    """Untrained but complete checkpoints of both routes (small LSM to keep the tests fast)."""
    from lsm_fusion import LSMConfig, LSMFusionNet
    from p2v.checkpoint import save_checkpoint
    from p2v.models import build_model

    torch.manual_seed(0)
    d = tmp_path_factory.mktemp("ckpt")
    p2v = build_model("F", 32)
    save_checkpoint(d / "p2v", p2v, {"route": "uncalibrated", "model_config": p2v.config.to_dict()})
    lsm = LSMFusionNet(LSMConfig(encoder="resnet", fusion="mctx", grid_channels=8, unet3d_channels=(8, 16, 32)))
    save_checkpoint(d / "lsm", lsm, {"route": "calibrated", "model_config": lsm.config.to_dict()})
    return {"uncalibrated": d / "p2v", "calibrated": d / "lsm"}
