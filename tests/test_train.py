"""The trainer learns, checkpoints are safe, and evaluation runs end to end on rendered data."""

from __future__ import annotations

import json
import platform
import sys

import pytest
import torch

from p2v.errors import P2VError


def test_pipeline_learns_tiny_set(tiny_root, tmp_path, train_config):
    """200 steps drive the training IoU above 0.8: the networks and the loop learn.

    Two cabinets, batch 2, lr 3e-3 (a loop of the same steps outside the trainer: IoU 0.80
    after 125 steps, 0.96 after 150, 1.00 after 200; about 60 s of one core). Five cabinets at
    lr 1e-3 needed 350 steps of batch 5, 4x the compute, for the same check.
    """
    from p2v.checkpoint import load_checkpoint
    from p2v.routes import get_route
    from p2v.train import Stage, make_dataset, make_loader, train, validate

    # One category, no augmentation: memorising two cabinets from random single views.
    cfg = train_config(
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


def test_learning_curve_continues_across_legs(tiny_root, tmp_path, train_config):
    """--init and --resume each add a leg; samples_seen counts on and log.csv holds the whole curve."""
    import csv

    from p2v.train import Stage, train

    one = dict(steps_per_epoch=1, categories=["02933112"])
    train(train_config(tiny_root, tmp_path / "a", stages=[Stage("single-view", 2, 1, False, False)], **one), progress=False)
    # a second leg of the same run (resume with a longer stage), then a new run from its weights
    train(train_config(tiny_root, tmp_path / "a", stages=[Stage("single-view", 3, 1, False, False)], **one), progress=False)
    train(train_config(tiny_root, tmp_path / "b", stages=[Stage("single-view", 1, 1, False, False)], init_from=str(tmp_path / "a" / "last"), **one), progress=False)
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


def test_weight_average_is_validated_saved_and_resumed(tiny_root, tmp_path, train_config):
    """--ema: the average moves by (1 - decay) towards the trained weights at every step, also
    across a resume; ``best`` is the average of its epoch, ``last`` the trained weights."""
    from p2v.checkpoint import load_state
    from p2v.train import Stage, train

    out = tmp_path / "run"
    raw, avg, bests = [], [], {}
    for epochs in (1, 2, 3):  # one step per epoch, each epoch its own leg (a resume with a longer stage)
        cfg = train_config(tiny_root, out, stages=[Stage("single-view", epochs, 1, False, False, 3e-3, None)], steps_per_epoch=1, categories=["02933112"], ema_decay=0.5)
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


_KEEP_CHECK = """
import os, torch
from p2v.cpu import keep_freed_memory

def rss():
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20

def alloc_free():
    t = torch.ones(16 * 2**20)  # 64 MiB, every page touched
    held = rss()
    del t
    return held, rss()

held, freed = alloc_free()
assert held - freed > 56, "by default a large tensor's memory is unmapped when it is freed"
assert keep_freed_memory(True)
alloc_free()
held, freed = alloc_free()
assert held - freed < 8, f"kept: the free returned {held - freed:.0f} MiB"
assert keep_freed_memory(False)
assert freed - rss() > 48, "restoring the defaults gives the kept memory back"
print("ok")
"""


@pytest.mark.skipif(not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc", reason="glibc's malloc")
def test_kept_freed_memory_is_reused_then_given_back():
    """Kept: a freed 64 MiB tensor's pages stay resident for the next one (no page faults); by
    default, and once the defaults are restored, they go back to the system. In a fresh process:
    a worker's heap after other tests may serve a large block from its free lists anyway."""
    import subprocess

    proc = subprocess.run([sys.executable, "-c", _KEEP_CHECK], capture_output=True, text=True, check=False, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr.strip().splitlines()[-1:]


def test_trainer_keeps_freed_memory_as_the_cpu_row_says_and_restores(tiny_root, tmp_path, train_config, monkeypatch):
    from p2v.train import Stage, loop, train

    calls: list[bool] = []
    monkeypatch.setattr(loop, "keep_freed_memory", lambda keep=True: calls.append(keep) or True)
    one = dict(steps_per_epoch=1, categories=["02933112"], stages=[Stage("single-view", 1, 1, False, False)])
    train(train_config(tiny_root, tmp_path / "a", **one), progress=False)
    assert calls == [True, False] == [loop.cpu_choices("cpu").keep_freed_memory_training, False]
    calls.clear()
    train(train_config(tiny_root, tmp_path / "b", keep_freed_memory=False, **one), progress=False)
    assert calls == []


def test_batch_split_accumulates_the_whole_batch_gradient():
    """Slices side by side on threads (p2v.train.split) give the gradient and loss of one
    backward over the whole batch, wherever BatchNorm does not see the batch (eval-mode BN here;
    in training it normalises per slice), including an odd batch in unequal slices."""
    from p2v.models import build_model
    from p2v.routes import get_route
    from p2v.train.split import BatchSplitter, batch_slices

    torch.manual_seed(0)
    model = build_model("F", 32).train()
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.eval()
    route = get_route("uncalibrated")
    g = torch.Generator().manual_seed(1)
    batch = {"images": torch.randn(3, 1, 3, 224, 224, generator=g), "voxels": (torch.rand(3, 32, 32, 32, generator=g) < 0.3).float(), "tag": "shared"}
    assert [(s["images"].shape[0], n, s["tag"]) for s, n in batch_slices(batch, 2)] == [(2, 2, "shared"), (1, 1, "shared")]
    loss = route.forward(model, batch, 1, with_loss=True).loss
    loss.backward()
    ref = {k: p.grad.clone() for k, p in model.named_parameters() if p.grad is not None}
    model.zero_grad(set_to_none=True)
    splitter = BatchSplitter(2, 1)
    try:
        split_loss = splitter.forward_backward(route, model, batch, 1, torch.device("cpu"), False)
    finally:
        splitter.close()
    assert torch.allclose(split_loss, loss.detach(), rtol=1e-5)
    got = {k: p.grad for k, p in model.named_parameters() if p.grad is not None}
    assert got.keys() == ref.keys() and len(ref) > 10
    for k, want in ref.items():
        assert torch.allclose(got[k], want, rtol=1e-3, atol=1e-6), k


def test_trainer_runs_a_split_batch_and_refuses_a_bad_split(tiny_root, tmp_path, train_config, capsys):
    from p2v.cli import main
    from p2v.train import Stage, train

    one = dict(steps_per_epoch=2, categories=["02933112"], stages=[Stage("single-view", 1, 1, False, False)], batch_size=2)
    summary = train(train_config(tiny_root, tmp_path / "a", batch_split=2, **one), progress=False)
    assert summary["samples_seen"] == 4 and (tmp_path / "a" / "last.json").exists()
    assert main(["train", "--data", str(tiny_root), "--out", str(tmp_path / "b"), "--batch-split", "0"]) != 0
    err = capsys.readouterr().err.strip()
    assert "--batch-split" in err and len(err.splitlines()) == 1 and not (tmp_path / "b").exists()
