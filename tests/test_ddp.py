"""Distributed training: two CPU ranks under ``torchrun`` (gloo) reach the weights of one process.

A run on W ranks with global batch B takes the same steps as one process with batch B: the
ranks split each global batch of one shared permutation, every sample draws its views and
augmentation from (seed, epoch, index), BatchNorm normalises over the global batch, and DDP
averages equal-shard gradients. Up to float rounding (reduction order, two partial sums
instead of one), the weights after a few Adam steps agree.
"""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from p2v.errors import P2VError

# The runs' weight updates (final − initial weights, all parameters) agree to this relative
# L2 norm. Not to the last bit: the ranks convolve half batches, so float rounding differs,
# and a few near-ties (max pooling over flat backgrounds) break the other way; measured
# 1e-7 to 1e-4 across thread counts and schedules. A per-rank data order, per-rank
# BatchNorm statistics or per-process augmentation each give about 1.
TOLERANCE = 1e-3

_LAUNCH = "import json, sys; from p2v.train import TrainConfig as C, train; train(C.from_dict(json.load(open(sys.argv[1]))), progress=0)"


@pytest.fixture(scope="module")
def ddp_root(tmp_path_factory) -> Path:
    """Two categories of six objects (four train, one val, one test each), three views."""
    from p2v.synth.command import render_dataset
    from p2v.synth.presets import RenderConfig

    root = tmp_path_factory.mktemp("ddp")
    cfg = RenderConfig(synsets=("02933112", "02958343"), objects_per_category=6, views=3, hr_size=0, voxels=(32,), seed=7)
    render_dataset(root, cfg, workers=1, progress=False)
    return root


def _stages(single_view_epochs: int = 2, multi_view_epochs: int = 1):
    """Single-view, then multi-view (1–2 views, encoder and decoder training). A stage cut to
    zero epochs still counts for the views each sample loads, so a shortened schedule draws
    the same samples."""
    from p2v.train import Stage

    return [
        Stage("single-view", single_view_epochs, max_views=1, fusion=False, freeze_encoder_decoder=False, lr=1e-3),
        Stage("multi-view", multi_view_epochs, max_views=2, fusion=True, freeze_encoder_decoder=False, lr=1e-3),
    ]


def _cfg(root: Path, out: Path, **kw):
    """Pix2Vox++/F at 32³ with average fusion (3-D convolutions are slow in float64), two
    single-view epochs and one multi-view epoch of one step each, global batch 4 drawn from 8
    training objects, augmentation on, float64."""
    from p2v.models import ModelConfig
    from p2v.train import TrainConfig

    base = dict(
        data=str(root),
        out=str(out),
        route="uncalibrated",
        model=ModelConfig(variant="F", resolution=32, fusion="avg", refiner=False).to_dict(),
        stages=_stages(),
        batch_size=4,
        steps_per_epoch=1,
        workers=0,
        seed=12,
        bf16=False,
        dtype="float64",
        augment=True,
        cache_images=True,
    )
    base.update(kw)
    return TrainConfig(**base)


def _torchrun(cfg, nproc: int = 2, timeout: float = 300) -> subprocess.CompletedProcess:
    """``torchrun --standalone --nproc_per_node nproc`` of :func:`p2v.train.train` on ``cfg``, one thread a rank."""
    path = Path(cfg.out).with_suffix(f".{len(cfg.stages)}.json")
    path.write_text(json.dumps(cfg.to_dict()))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}"]
    cmd += ["--no-python", sys.executable, "-c", _LAUNCH, str(path)]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"torchrun failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc


def _weights(run: Path) -> dict[str, torch.Tensor]:
    from p2v.checkpoint import load_state

    return {k: v.double() if v.is_floating_point() else v for k, v in load_state(run / "last")[0].items()}


def _initial_weights(cfg) -> dict[str, torch.Tensor]:
    from p2v.routes import get_route
    from p2v.train import seed_everything

    seed_everything(cfg.seed)
    return {k: v.double() for k, v in get_route(cfg.route).build(cfg.model).state_dict().items()}


def update_difference(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor], initial: dict[str, torch.Tensor]) -> float:
    """‖a − b‖ / ‖a − initial‖ over all parameters: how far apart two runs' weight updates are.

    Relative to the whole update, not per element: a few elements whose gradient is zero
    up to rounding (a convolution's bias before a BatchNorm) move by ±lr under Adam either
    way, and would dominate an element-wise bound without telling runs apart.
    """
    assert a.keys() == b.keys()
    params = [k for k in a if a[k].is_floating_point() and not k.endswith(("running_mean", "running_var"))]
    for k in a:
        if not a[k].is_floating_point():
            assert torch.equal(a[k], b[k]), k  # num_batches_tracked: the same number of steps
    diff = sum(float((a[k] - b[k]).square().sum()) for k in params)
    update = sum(float((a[k] - initial[k]).square().sum()) for k in params)
    return math.sqrt(diff / update)


def _log(run: Path) -> list[dict[str, str]]:
    with open(run / "log.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_two_ranks_reach_the_weights_of_one_process(ddp_root, tmp_path):
    """2 ranks × batch 2 (the second run resumed under DDP) = 1 process × batch 4: the same
    weights, BatchNorm statistics, epoch losses and validation IoU; rank 0 alone writes."""
    from p2v.train import train, views_generator

    single = _cfg(ddp_root, tmp_path / "single")
    # The multi-view step (global epoch 2) fuses 2 views, drawn as the trainer draws them.
    assert int(torch.randint(1, 3, (1,), generator=views_generator(single.seed, 2))) == 2
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as each rank (two threads would be slower on a busy machine)
    try:
        train(single, progress=False)
    finally:
        torch.set_num_threads(threads)

    # The first epoch, then the rest in a second launch that resumes mid-stage (weights,
    # Adam state and counters loaded by rank 0 and broadcast).
    _torchrun(_cfg(ddp_root, tmp_path / "ddp", stages=_stages(1, 0)))
    assert json.loads((tmp_path / "ddp" / "last.json").read_text())["global_epoch"] == 0
    resumed = _torchrun(_cfg(ddp_root, tmp_path / "ddp"))
    assert resumed.stdout.count("resuming from") == 1  # printed by rank 0 only
    # no per-step layout copies into DDP's buckets, no wasted search for unused parameters
    assert "Grad strides do not match" not in resumed.stderr and "find_unused_parameters=True" not in resumed.stderr

    a, b = _weights(tmp_path / "single"), _weights(tmp_path / "ddp")
    diff = update_difference(a, b, _initial_weights(single))
    print(f"weight updates, 2 ranks vs 1 process: relative difference {diff:.2e}")
    assert diff < TOLERANCE
    stats = [k for k in a if k.endswith(("running_mean", "running_var"))]
    stats_diff = max(float((a[k] - b[k]).abs().max() / a[k].abs().max().clamp_min(1e-12)) for k in stats)
    assert stats_diff < TOLERANCE  # BatchNorm's running statistics: those of the global batch

    log_a, log_b = _log(tmp_path / "single"), _log(tmp_path / "ddp")
    assert len(log_a) == len(log_b) == 3  # one row per epoch: rank 1 wrote nothing
    for ra, rb in zip(log_a, log_b):
        assert float(rb["loss"]) == pytest.approx(float(ra["loss"]), rel=1e-6)  # the global batch's mean loss
        assert float(rb["val_iou"]) == pytest.approx(float(ra["val_iou"]), rel=1e-6)  # sharded validation, reduced
    assert json.loads((tmp_path / "ddp" / "last.json").read_text())["global_epoch"] == 2


def test_global_batches_are_split_between_ranks():
    """The ranks' batches of each step make up the single process's batch, in its order."""
    from p2v.train import GlobalBatchSampler

    one = list(GlobalBatchSampler(11, 4, 0, 1, shuffle=True, seed=3, drop_last=True))
    two = [list(GlobalBatchSampler(11, 4, r, 2, shuffle=True, seed=3, drop_last=True)) for r in range(2)]
    assert len(one) == len(two[0]) == len(two[1]) == 2
    assert [x + y for x, y in zip(*two)] == one
    assert sorted(i for batch in one for i in batch) != list(range(8))  # shuffled
    assert list(GlobalBatchSampler(11, 4, 0, 1, shuffle=True, seed=4)) != one
    # Without drop_last (evaluation), the tail is split and empty slices are skipped.
    tail = [list(GlobalBatchSampler(10, 4, r, 2, shuffle=False, drop_last=False)) for r in range(2)]
    assert tail == [[[0, 1], [4, 5], [8, 9]], [[2, 3], [6, 7]]]
    assert [len(GlobalBatchSampler(10, 4, r, 2, shuffle=False, drop_last=False)) for r in range(2)] == [3, 2]
    with pytest.raises(P2VError, match="multiple of the number of processes"):
        GlobalBatchSampler(10, 3, 0, 2)


def test_a_sample_is_the_same_whichever_process_loads_it(ddp_root):
    """View choice and augmentation follow (seed, epoch, index), not the process's RNG."""
    from p2v.train import SampleSeeded, make_dataset

    ds = make_dataset(_cfg(ddp_root, ddp_root / "unused"), "train", 3, train=True)
    torch.manual_seed(0)
    first = SampleSeeded(ds, 5)[2]
    torch.manual_seed(1)
    again = SampleSeeded(ds, 5)[2]
    assert torch.equal(first["images"], again["images"]) and torch.equal(first["view_ids"], again["view_ids"])
    assert int(first["index"]) == 2
    other_epoch = SampleSeeded(ds, 6)[2]
    assert not torch.equal(first["images"], other_epoch["images"])


def test_torchrun_cli_trains_pix2vox_f_without_stride_warnings(ddp_root, tmp_path):
    """The README's command (``torchrun ... -m p2v.cli train``, Pix2Vox++/F, stage 1, float32,
    channels-last): no "Grad strides do not match bucket view strides" from DDP (the ResNet's
    1×1 downsample convolution, whose weight is contiguous and channels-last at once)."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "p2v.cli", "train"]
    cmd += ["--data", str(ddp_root), "--out", str(tmp_path / "run"), "--variant", "F", "--batch-size", "2", "--workers", "0"]
    cmd += ["--stage1-epochs", "1", "--stage2-epochs", "0", "--steps-per-epoch", "1"]
    # The CPU kind whose choices are float32 and channels-last for both convolution families
    # (p2v.cpu), whatever this machine's kind.
    env = {**os.environ, "OMP_NUM_THREADS": "1", "P2V_CPU_KIND": "avx512"}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "best validation IoU" in proc.stdout
    assert "Grad strides do not match" not in proc.stderr, proc.stderr[-3000:]
    assert json.loads((tmp_path / "run" / "last.json").read_text())["global_epoch"] == 0


def test_parameters_take_the_strides_of_their_gradients():
    """A channels-last 1×1 convolution (float32: oneDNN's backward gives channels-last strides)
    and a 3×3 one: after match_gradient_layout the 1×1 weight has its gradient's strides, the
    3×3 weight (unambiguous) and the values are unchanged."""
    from torch import nn

    from p2v.train import to_channels_last
    from p2v.train.distributed import match_gradient_layout

    torch.manual_seed(0)
    model = to_channels_last(nn.Sequential(nn.Conv2d(3, 8, 3, padding=1), nn.ReLU(), nn.Conv2d(8, 16, 1, stride=2, bias=False)))
    before = [p.detach().clone() for p in model.parameters()]
    strides_3x3 = model[0].weight.stride()
    match_gradient_layout(model)
    assert model[0].weight.stride() == strides_3x3
    assert all(torch.equal(a, b) for a, b in zip(before, model.parameters()))
    x = torch.randn(2, 3, 8, 8).contiguous(memory_format=torch.channels_last)
    model(x).sum().backward()
    for p in model.parameters():
        assert p.grad.stride() == p.stride()


def test_torchrun_cli_refuses_a_global_batch_the_ranks_cannot_share(ddp_root, tmp_path):
    """``torchrun -m p2v.cli train``: a global batch that is not a multiple of the ranks is
    refused with one line on each rank, before any training."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "p2v.cli", "train"]
    cmd += ["--data", str(ddp_root), "--out", str(tmp_path / "run"), "--batch-size", "3", "--workers", "0"]
    cmd += ["--stage1-epochs", "1", "--stage2-epochs", "0"]
    proc = subprocess.run(cmd, env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    message = "p2v train: error: the batch size (3, the global batch) must be a multiple of the number of processes (2)"
    assert proc.stderr.count(message) == 2, proc.stderr[-2000:]
    assert not (tmp_path / "run" / "last.json").exists()
