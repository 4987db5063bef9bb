"""The trainer learns, checkpoints are safe, and evaluation runs end to end on rendered data."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from p2v.errors import P2VError


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory) -> Path:
    from p2v.synth.command import render_dataset
    from p2v.synth.presets import RenderConfig

    root = tmp_path_factory.mktemp("tiny")
    cfg = RenderConfig(synsets=("02933112", "02958343"), objects_per_category=7, views=6, size=137, hr_size=0, voxels=(32,), seed=3)
    render_dataset(root, cfg, workers=1, progress=False)
    return root


def _cfg(root: Path, out: Path, **kw):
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


def test_pipeline_learns_tiny_set(tiny_root, tmp_path):
    """200 steps drive the training IoU above 0.8: the networks and the loop learn.

    Two cabinets, batch 2, lr 3e-3 (a loop of the same steps outside the trainer: IoU 0.80
    after 125 steps, 0.96 after 150, 1.00 after 200; about 60 s of one core). Five cabinets at
    lr 1e-3 needed 350 steps of batch 5, 4x the compute, for the same check.
    """
    from p2v.checkpoint import load_checkpoint
    from p2v.routes import get_route
    from p2v.train import Stage, make_dataset, make_loader, train, validate

    # One category, no augmentation: memorising two cabinets from random single views.
    cfg = _cfg(
        tiny_root, tmp_path / "run", stages=[Stage("single-view", 200, 1, False, False, 3e-3, None)], batch_size=2, categories=["02933112"],
        max_objects_per_category=2, augment=False, val_every=1000, checkpoint_every=1000,
    )
    summary = train(cfg, progress=False)
    model, meta = load_checkpoint(tmp_path / "run" / "last")
    ds = make_dataset(cfg, "train", 1, train=False)
    score = validate(model, get_route("uncalibrated"), make_loader(ds, 8, 0, False, 0, False, False), 1, torch.device("cpu"), False)
    assert score > 0.8, f"training IoU {score:.3f} after {len(summary['history'])} epochs"
    assert meta["dataset_hash"] and meta["model_config"]["variant"] == "F"


def test_checkpoint_refuses_tampered_weights(tiny_root, tmp_path):
    from p2v.checkpoint import load_checkpoint, save_checkpoint
    from p2v.models import build_model

    model = build_model("F", 32)
    save_checkpoint(tmp_path / "m", model, {"route": "uncalibrated", "model_config": model.config.to_dict()})
    load_checkpoint(tmp_path / "m")
    raw = bytearray((tmp_path / "m.safetensors").read_bytes())
    raw[-10] ^= 0xFF
    (tmp_path / "m.safetensors").write_bytes(bytes(raw))
    with pytest.raises(P2VError, match="sha256"):
        load_checkpoint(tmp_path / "m")
    meta = json.loads((tmp_path / "m.json").read_text())
    meta["model_config"]["variant"] = "Z"
    (tmp_path / "m.json").write_text(json.dumps(meta))
    with pytest.raises(P2VError, match="sha256|model config"):
        load_checkpoint(tmp_path / "m")


def test_two_stages_freeze_and_resume(tiny_root, tmp_path):
    """Stage 2 freezes encoder and decoder; a finished run resumes to a no-op; evaluation runs."""
    from p2v.checkpoint import load_state
    from p2v.evaluate import EvalConfig, evaluate
    from p2v.routes import get_route
    from p2v.train import make_dataset, train

    cfg = _cfg(tiny_root, tmp_path / "run", steps_per_epoch=2)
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


def test_stage_two_trains_only_fusion_when_frozen(tiny_root, tmp_path):
    from p2v.checkpoint import load_state
    from p2v.train import Stage, train

    cfg = _cfg(tiny_root, tmp_path / "a", stages=[Stage("single-view", 1, 1, False, False, 1e-3, None)], steps_per_epoch=1)
    train(cfg, progress=False)
    before = load_state(tmp_path / "a" / "last")[0]
    cfg2 = _cfg(tiny_root, tmp_path / "b", stages=[Stage("multi-view", 1, 3, True, True, 1e-3, None)], steps_per_epoch=2, init_from=str(tmp_path / "a" / "last"))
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


def test_stage2_cache_gives_the_uncached_loss(tiny_root, tmp_path):
    """Stage 2 on the cache of decoded views takes the steps the image path takes (same draws, fp32)."""
    from p2v.train import Stage, train

    train(_cfg(tiny_root, tmp_path / "s1", stages=[Stage("single-view", 1, 1, False, False)], steps_per_epoch=1), progress=False)
    losses = {}
    for cached in (False, True):
        cfg = _cfg(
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


def test_learning_curve_continues_across_legs(tiny_root, tmp_path):
    """--init and --resume each add a leg; samples_seen counts on and log.csv holds the whole curve."""
    import csv

    from p2v.train import Stage, train

    one = dict(steps_per_epoch=1, categories=["02933112"])
    train(_cfg(tiny_root, tmp_path / "a", stages=[Stage("single-view", 2, 1, False, False)], **one), progress=False)
    # a second leg of the same run (resume with a longer stage), then a new run from its weights
    train(_cfg(tiny_root, tmp_path / "a", stages=[Stage("single-view", 3, 1, False, False)], **one), progress=False)
    train(_cfg(tiny_root, tmp_path / "b", stages=[Stage("single-view", 1, 1, False, False)], init_from=str(tmp_path / "a" / "last"), **one), progress=False)
    rows = list(csv.DictReader(open(tmp_path / "b" / "log.csv")))
    assert [int(r["leg"]) for r in rows] == [0, 0, 1, 2]
    assert [int(r["samples_seen"]) for r in rows] == [4, 8, 12, 16]
    meta = json.loads((tmp_path / "b" / "last.json").read_text())
    assert meta["samples_seen"] == 16 and [leg["run"] for leg in meta["legs"]] == ["a", "a", "b"]
    assert all(leg["machine"].startswith(("cpu:", "cuda:")) for leg in meta["legs"])


def test_plateau_schedule_halves_then_ends():
    from p2v.train import LRSchedule, Stage

    opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1e-3)
    sched = LRSchedule(opt, Stage("s", 100, schedule="plateau", patience=2, lr=1e-3, min_lr=2.5e-4))
    lrs = []
    for v in [0.1, 0.2, 0.2, 0.19, 0.3, 0.3, 0.3, 0.3, 0.3, 0.3]:
        opt.step()  # an epoch's steps, then the schedule
        sched.step(v)
        lrs.append(opt.param_groups[0]["lr"])
        if sched.done:
            break
    # two epochs without a better IoU halve the rate; a rate below min_lr ends the stage
    assert lrs == [1e-3, 1e-3, 1e-3, 5e-4, 5e-4, 5e-4, 2.5e-4, 2.5e-4, 2.5e-4]
    assert sched.done
    state = sched.state_dict()
    again = LRSchedule(torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=2.5e-4), Stage("s", 100, schedule="plateau", patience=2))
    again.load_state_dict(state)
    assert again.done and again.best == 0.3


def test_weight_average_is_validated_saved_and_resumed(tiny_root, tmp_path):
    """--ema: the average moves by (1 - decay) towards the trained weights at every step, also
    across a resume; ``best`` is the average of its epoch, ``last`` the trained weights."""
    from p2v.checkpoint import load_state
    from p2v.train import Stage, train

    out = tmp_path / "run"
    raw, avg, bests = [], [], {}
    for epochs in (1, 2, 3):  # one step per epoch, each epoch its own leg (a resume with a longer stage)
        cfg = _cfg(tiny_root, out, stages=[Stage("single-view", epochs, 1, False, False, 3e-3, None)], steps_per_epoch=1, categories=["02933112"], ema_decay=0.5)
        train(cfg, progress=False)
        last = json.loads((out / "last.json").read_text())
        raw.append(load_state(out / "last")[0])
        ema = torch.load(out / last["state"], weights_only=True)["ema"]
        assert int(ema["n_averaged"]) == epochs
        avg.append({k.removeprefix("module."): v for k, v in ema.items() if k != "n_averaged"})
        best = json.loads((out / "best.json").read_text())
        bests[best["best_epoch"]] = (load_state(out / "best")[0], best["weights_average"])
    floats = [k for k, v in raw[0].items() if v.is_floating_point()]
    expected = [raw[0], {}, {}]
    for i in (1, 2):
        expected[i] = {k: 0.5 * expected[i - 1][k] + 0.5 * raw[i][k] for k in floats}
    for i in range(3):
        assert all(torch.allclose(avg[i][k], expected[i][k], atol=1e-6) for k in floats), f"epoch {i}"
    assert any(not torch.allclose(avg[2][k], raw[2][k]) for k in floats)  # the average is not the trained weights
    for epoch, (weights, info) in bests.items():
        assert info == {"kind": "ema", "decay": 0.5, "steps": epoch + 1}
        assert all(torch.allclose(weights[k].float(), avg[epoch][k].float(), atol=1e-6) for k in floats)


def test_a_decay_outside_zero_to_one_is_a_one_line_error(tmp_path, capsys):
    from p2v.cli import main

    assert main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "run"), "--ema", "1.5"]) != 0
    err = capsys.readouterr().err.strip()
    assert "--ema" in err and len(err.splitlines()) == 1 and not (tmp_path / "run").exists()
