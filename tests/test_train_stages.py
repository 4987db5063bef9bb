"""The trainer's stages and resumes: frozen stages, the stage-2 cache, SIGKILL mid-epoch.

Split from test_train.py so that pytest-xdist (``--dist loadfile``) can run these beside the
long learning test on the other core.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch


def test_two_stages_freeze_and_resume(tiny_root, tmp_path, train_config):
    """Stage 2 freezes encoder and decoder; a finished run resumes to a no-op; evaluation runs."""
    from p2v.checkpoint import load_state
    from p2v.evaluate import EvalConfig, evaluate
    from p2v.routes import get_route
    from p2v.train import make_dataset, train

    cfg = train_config(tiny_root, tmp_path / "run", steps_per_epoch=2)
    train(cfg, progress=False)
    meta = json.loads((tmp_path / "run" / "last.json").read_text())
    assert meta["stage"] == "multi-view" and meta["global_epoch"] == 2
    assert (tmp_path / "run" / "best.json").exists()
    s1 = dict(load_state(tmp_path / "run" / "last")[0])
    again = train(cfg, progress=False)  # resumes after the last epoch: nothing left to do
    assert again["history"] == []
    from p2v.checkpoint import load_checkpoint

    model, _ = load_checkpoint(tmp_path / "run" / "last")
    for k, v in model.state_dict().items():
        assert torch.equal(v, s1[k].to(v.dtype)), k
    ds = make_dataset(cfg, "test", 4, train=False)
    summary = evaluate(model, get_route("uncalibrated"), ds, EvalConfig(view_counts=(1, 2, 4), batch_size=2, workers=0), progress=False)
    assert set(summary["results"]) == {"1", "2", "4"}
    assert summary["results"]["1"]["n_samples"] == len(ds)
    assert 0.0 <= summary["results"]["4"]["mean_over_samples"]["iou@0.3"] <= 1.0


def test_stage_two_trains_only_fusion_when_frozen(tiny_root, tmp_path, train_config):
    from p2v.checkpoint import load_state
    from p2v.train import Stage, train

    cfg = train_config(tiny_root, tmp_path / "a", stages=[Stage("single-view", 1, 1, False, False, 1e-3, None)], steps_per_epoch=1)
    train(cfg, progress=False)
    before = load_state(tmp_path / "a" / "last")[0]
    cfg2 = train_config(tiny_root, tmp_path / "b", stages=[Stage("multi-view", 1, 3, True, True, 1e-3, None)], steps_per_epoch=2, init_from=str(tmp_path / "a" / "last"))
    train(cfg2, progress=False)
    after = load_state(tmp_path / "b" / "last")[0]
    enc = [k for k in before if k.startswith(("encoder.", "decoder."))]
    fus = [k for k in before if k.startswith("fusion.") and before[k].is_floating_point() and "running" not in k]
    assert enc and fus
    assert all(torch.equal(before[k], after[k]) for k in enc)  # frozen, BatchNorm statistics included
    assert any(not torch.equal(before[k], after[k]) for k in fus)


def test_sigkill_mid_epoch_then_resume_reaches_the_same_weights(tiny_root, tmp_path):
    """Training killed with SIGKILL mid-epoch resumes from the last checkpoint and ends with
    exactly the weights of an uninterrupted run with the same seed."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from p2v.checkpoint import load_state

    def cmd(out: Path) -> list[str]:
        return [sys.executable, "-m", "p2v.cli", "train", "--data", str(tiny_root), "--out", str(out), "--stage1-epochs", "3", "--stage2-epochs", "0", "--batch-size", "2", "--workers", "0", "--steps-per-epoch", "4", "--seed", "5", "--no-bf16"]

    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    subprocess.run(cmd(tmp_path / "straight"), check=True, env=env, capture_output=True, timeout=600)

    killed = tmp_path / "killed"
    proc = subprocess.Popen(cmd(killed), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 600
    while not (killed / "last.json").exists():  # the first epoch is committed: we are inside epoch 2
        assert proc.poll() is None and time.time() < deadline, "training ended before it could be killed"
        time.sleep(0.05)
    time.sleep(0.5)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert json.loads((killed / "last.json").read_text())["global_epoch"] < 2, "killed too late to test a resume"
    out = subprocess.run(cmd(killed), check=True, env=env, capture_output=True, text=True, timeout=600)
    assert "resuming" in out.stdout
    a, _ = load_state(tmp_path / "straight" / "last")
    b, _ = load_state(killed / "last")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_stage2_cache_gives_the_uncached_loss(tiny_root, tmp_path, train_config):
    """Stage 2 on the cache of decoded views takes the steps the image path takes (same draws, fp32)."""
    from p2v.train import Stage, train

    train(train_config(tiny_root, tmp_path / "s1", stages=[Stage("single-view", 1, 1, False, False)], steps_per_epoch=1), progress=False)
    losses = {}
    for cached in (False, True):
        cfg = train_config(
            tiny_root,
            tmp_path / f"s2-{cached}",
            stages=[Stage("multi-view", 1, 3, True, True)],
            steps_per_epoch=2,
            init_from=str(tmp_path / "s1" / "last"),
            stage2_cache=cached,
            cache_draws=3,  # = max_views: a sample takes its draws in order, as the image loader does
            cache_dtype="float32",
        )
        losses[cached] = train(cfg, progress=False)["history"][0]["loss"]
    assert (tmp_path / "s2-True" / "stage2_cache" / "contexts.npy").is_file()
    assert not (tmp_path / "s2-False" / "stage2_cache").exists()
    assert abs(losses[True] - losses[False]) < 1e-5, losses


def test_view_weights_draw_the_view_counts_they_weigh():
    from p2v.errors import P2VError
    from p2v.train import draw_views, views_generator

    gen = views_generator(0, 0)
    counts = torch.bincount(torch.tensor([draw_views(4, [3.0, 1.0, 0.0, 0.0], gen) for _ in range(2000)]), minlength=5)
    assert counts[0] == 0 and counts[3] == 0 and counts[4] == 0  # never 0 views, never a zero-weight count
    assert 0.70 < counts[1] / 2000 < 0.80  # 3:1
    uniform = [draw_views(3, None, views_generator(0, 1)) for _ in range(1)]
    assert uniform == [int(torch.randint(1, 4, (1,), generator=views_generator(0, 1)))]  # no weights: the uniform draw as before
    assert draw_views(1, [0.0, 1.0], gen) == 1  # a single-view stage
    with pytest.raises(P2VError, match="view weights"):
        draw_views(4, [1.0, 1.0], gen)


def test_cli_refuses_view_weights_that_do_not_fit_max_views(tmp_path):
    from p2v.cli import build_parser
    from p2v.commands.train import config_from_args
    from p2v.errors import P2VError

    args = build_parser().parse_args(["train", "--data", str(tmp_path), "--out", str(tmp_path / "r"), "--route", "calibrated", "--max-views", "3", "--view-weights", "1", "2"])
    with pytest.raises(P2VError, match="--view-weights"):
        config_from_args(args)
    args = build_parser().parse_args(["train", "--data", str(tmp_path), "--out", str(tmp_path / "r"), "--route", "calibrated", "--max-views", "3", "--view-weights", "2", "1", "1"])
    assert config_from_args(args).view_weights == [2.0, 1.0, 1.0]
