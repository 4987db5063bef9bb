"""Shared fixtures: one thread count for the suite, untrained checkpoints of both routes.

The suite runs on pytest-xdist workers (``-n auto`` in pyproject.toml, one per core): each
worker gets its share of the cores as torch threads, so that workers do not oversubscribe
the machine. Every test writes under its own ``tmp_path``; the module-scoped fixtures build
their data once per worker (``--dist loadfile`` keeps a file's tests on one worker).
"""

import os
from pathlib import Path

import pytest
import torch


def _threads() -> int:
    """Torch threads per test process: the cores shared among the xdist workers, at most 2."""
    cores = os.cpu_count() or 1
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1") or 1)
    return max(1, min(2, cores // max(workers, 1)))


torch.set_num_threads(_threads())

# The files of the longest tests (the trainer learning two cabinets, DDP against one process,
# SIGKILL and resume) are scheduled first: under --dist loadfile a file runs on one worker, and
# one collected late runs alone at the end while the other worker idles.
SLOW_FILES_FIRST = ("test_train.py", "test_ddp.py", "test_train_stages.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(SLOW_FILES_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: within a file, and the other files, as collected


def _load_script(name: str):
    """``scripts/NAME.py`` as a module (``scripts/`` on the path while it loads: the scripts import benchlib beside them)."""
    import importlib.util
    import sys

    scripts = str(Path(__file__).resolve().parents[1] / "scripts")
    sys.path.insert(0, scripts)
    try:
        spec = importlib.util.spec_from_file_location(f"_script_{name}", Path(scripts) / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module  # dataclasses look their module up
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(scripts)
    return module


@pytest.fixture
def load_script():
    """:func:`_load_script`: ``load_script("bench_train")`` is scripts/bench_train.py as a module."""
    return _load_script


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
    # The bundled calibrated model's inputs (silhouette hull, uncalibrated prior), so every path that runs it is exercised.
    lsm = LSMFusionNet(LSMConfig(encoder="resnet", fusion="mctx", grid_channels=8, unet3d_channels=(8, 16, 32), hull_input=True, prior_input=True, hull_footprint=True))
    save_checkpoint(d / "lsm", lsm, {"route": "calibrated", "model_config": lsm.config.to_dict()})
    return {"uncalibrated": d / "p2v", "calibrated": d / "lsm"}


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory) -> Path:
    """A small rendered set (cabinets and cars, 6 views) for the trainer's tests; built once per file."""
    from p2v.synth.command import render_dataset
    from p2v.synth.presets import RenderConfig

    root = tmp_path_factory.mktemp("tiny")
    cfg = RenderConfig(synsets=("02933112", "02958343"), objects_per_category=7, views=6, size=137, hr_size=0, voxels=(32,), seed=3)
    render_dataset(root, cfg, workers=1, progress=False)
    return root


def _train_config(root: Path, out: Path, **kw):
    """A two-stage TrainConfig of Pix2Vox++/F on ``root`` (``kw`` overrides)."""
    from p2v.models import ModelConfig
    from p2v.train import Stage, TrainConfig

    base = dict(
        data=str(root),
        out=str(out),
        route="uncalibrated",
        model=ModelConfig(variant="F", resolution=32, fusion="mctx", refiner=False).to_dict(),
        stages=[Stage("single-view", 2, 1, False, False, 1e-3, None), Stage("multi-view", 1, 3, True, True, 1e-3, None)],
        batch_size=4,
        workers=0,
        seed=1,
        bf16=False,
        cache_images=True,
    )
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture
def train_config():
    """:func:`_train_config`: ``train_config(root, out, **overrides)``."""
    return _train_config
