"""What a user meets at the edges: ``python -m p2v``, split files the official code reads,
COLMAP's log, broken files in a data root (worker errors, ``--on-bad-sample``, ``p2v check``),
a checkpoint write that fails."""

from __future__ import annotations

import errno
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from p2v.cli import main
from p2v.errors import P2VError

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / "p2v" / "examples" / "sample"


@pytest.fixture
def data_root(tmp_path) -> Path:
    """The bundled sample (3 objects of 3 categories, 24 views) with every object in every split."""
    root = tmp_path / "data"
    shutil.copytree(SAMPLE, root)
    split = json.loads((root / "split.json").read_text())
    for e in split:
        ids = e["train"] + e["val"] + e["test"]
        e.update(train=ids, val=ids, test=ids)
    (root / "split.json").write_text(json.dumps(split))
    return root


def _models(root: Path) -> list[tuple[str, str]]:
    return sorted((p.parent.name, p.name) for p in (root / "ShapeNetVox32").glob("*/*"))


def _corrupt_png(root: Path, view: int = 0, which: int = 0) -> Path:
    tax, model = _models(root)[which]
    png = root / "ShapeNetRendering" / tax / model / "rendering" / f"{view:02d}.png"
    png.write_bytes(png.read_bytes()[:100])  # a truncated download
    return png


# ---------------------------------------------------------------- entry point


def test_python_dash_m_p2v_runs_the_cli():
    out = subprocess.run([sys.executable, "-m", "p2v", "--help"], capture_output=True, text=True, cwd=REPO, timeout=120, check=False)
    assert out.returncode == 0, out.stderr
    assert "usage: p2v" in out.stdout and "train" in out.stdout and "check" in out.stdout


# ---------------------------------------------------------------- split file


def _official_test_loop_report(split_path: Path, n_views: int) -> list[str]:
    """The lines of hzxie/Pix2Vox core/test.py that read the split file (41 and 179-183)."""
    with open(split_path, encoding="utf-8") as file:
        taxonomies = json.loads(file.read())
    taxonomies = {t["taxonomy_id"]: t for t in taxonomies}
    lines = []
    for taxonomy_id in taxonomies:
        line = "%s" % taxonomies[taxonomy_id]["taxonomy_name"].ljust(8)  # noqa: UP031 (the official code, verbatim)
        if "baseline" in taxonomies[taxonomy_id]:
            line += "%.4f" % taxonomies[taxonomy_id]["baseline"]["%d-view" % n_views]  # noqa: UP031
        lines.append(line)
    return lines


def test_rendered_split_reads_in_the_official_test_loop(tmp_path):
    from p2v.data.r2n2 import read_split
    from p2v.synth.presets import RenderConfig, object_tasks, write_index

    config = RenderConfig(synsets=("02691156", "03001627"), objects_per_category=10)
    write_index(tmp_path, config, object_tasks(config))
    for n in range(1, 6):
        assert len(_official_test_loop_report(tmp_path / "split.json", n)) == 2
    entries = read_split(tmp_path / "split.json")
    assert [len(e["train"]) + len(e["val"]) + len(e["test"]) for e in entries] == [10, 10] and "baseline" not in entries[0]


def test_split_reader_takes_both_kinds_of_baseline(tmp_path):
    from p2v.data.r2n2 import read_split

    official = {"taxonomy_id": "02691156", "taxonomy_name": "aeroplane", "baseline": {f"{n}-view": 0.5 + n / 100 for n in range(1, 6)}, "train": ["a"], "val": [], "test": ["b"]}
    older = {"taxonomy_id": "03001627", "taxonomy_name": "chair", "baseline": {}, "train": ["c"], "val": [], "test": []}
    none = {"taxonomy_id": "02958343", "taxonomy_name": "car", "train": ["d"], "val": [], "test": []}
    path = tmp_path / "ShapeNet.json"
    path.write_text(json.dumps([official, none]))
    assert _official_test_loop_report(path, 3)[0].endswith("0.5300")
    path.write_text(json.dumps([official, older, none]))  # {} (older p2v render): the official loop cannot, we can
    entries = read_split(path)
    assert entries[0]["baseline"]["5-view"] == pytest.approx(0.55) and entries[1]["baseline"] == {} and "baseline" not in entries[2]
    path.write_text(json.dumps([{**official, "baseline": {"1-view": "high"}}]))
    with pytest.raises(P2VError, match=r"ShapeNet\.json: split entry 0 .*baseline"):
        read_split(path)


# ---------------------------------------------------------------- COLMAP's log


@pytest.mark.parametrize("verbose", [False, True])
def test_colmap_log_is_quiet_unless_verbose(tmp_path, verbose):
    pytest.importorskip("pycolmap")
    views = sorted((SAMPLE / "ShapeNetRendering" / "03001627").glob("*/rendering/*.png"))[:4]  # 137 px: too small to register
    cmd = [sys.executable, "-m", "p2v", *(["-v"] if verbose else []), "poses", *map(str, views), "--out", str(tmp_path / "poses")]
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=300, check=False)
    colmap_lines = [line for line in out.stderr.splitlines() if line[:1] in "IWE" and line[1:9].isdigit()]  # glog's "E20261216 13:39:27 ..."
    assert out.returncode == 2
    assert out.stderr.splitlines()[-1].startswith("p2v poses: error: structure from motion registered 0 of 4 views")
    assert bool(colmap_lines) == verbose, out.stderr[:2000]


# ---------------------------------------------------------------- data-set faults


def _eval_args(root: Path, out: Path, *extra: str) -> list[str]:
    return ["eval", "--route", "uncalibrated", "--data", str(root), "--out", str(out), "--views", "1", "--no-fscore", "--no-baseline", "--batch-size", "1", *extra]


def test_error_in_a_dataloader_worker_is_one_line_naming_the_file(data_root, tmp_path, capsys):
    png = _corrupt_png(data_root)
    assert main(_eval_args(data_root, tmp_path / "eval", "--workers", "1")) == 2
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if line.startswith("p2v eval: error:")]
    assert len(errors) == 1 and str(png) in errors[0] and "Traceback" not in err and "worker" not in errors[0]
    with pytest.raises(P2VError, match="DataLoader worker"):  # --debug: the whole story
        main(["--debug", *_eval_args(data_root, tmp_path / "eval", "--workers", "1")])


# ---------------------------------------------------------------- a checkpoint write that fails


@pytest.mark.parametrize("failing", ["state", "weights", "last.json"])
def test_disk_full_during_a_checkpoint_leaves_the_previous_one_resumable(tmp_path, monkeypatch, failing):
    import torch

    import p2v.checkpoint
    import p2v.io
    from p2v.train import TrainConfig
    from p2v.train.state import _load_resume, save_training_state

    out = tmp_path / "run"
    out.mkdir()
    torch.manual_seed(0)
    model = torch.nn.Linear(4, 2)
    meta = {"route": "uncalibrated", "model_config": {}, "stage_index": 0, "epoch_in_stage": 0, "global_epoch": 1}
    save_training_state(out, 1, model, meta, {"optimizer": {"step": 1}, "scheduler": {}})
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    weights_1 = model.weight.detach().clone()

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    if failing == "state":
        monkeypatch.setattr(torch, "save", full)
    elif failing == "weights":
        monkeypatch.setattr("safetensors.torch.save_file", full)
    else:
        real = p2v.io.write_json
        monkeypatch.setattr(p2v.io, "write_json", lambda path, obj: full() if Path(path).name == "last.json" else real(path, obj))
    with torch.no_grad():
        model.weight.add_(1.0)
    with pytest.raises(P2VError, match=r"could not write the checkpoint of epoch 2 \(No space left on device\); the previous checkpoint .*epoch 1\) is intact"):
        save_training_state(out, 2, model, {**meta, "global_epoch": 2, "epoch_in_stage": 1}, {"optimizer": {"step": 2}, "scheduler": {}})
    monkeypatch.undo()
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # nothing of epoch 2 left, epoch 1 untouched
    found = _load_resume(TrainConfig(data=str(tmp_path), out=str(out)), out, model)
    assert found["resumed"] and found["start_epoch"] == 1 and found["opt_state"] == {"step": 1}
    assert torch.equal(model.weight, weights_1)


def test_disk_full_while_saving_best_keeps_the_old_pair(tmp_path, monkeypatch):
    import torch

    from p2v.checkpoint import load_state, save_checkpoint

    model = torch.nn.Linear(4, 2)
    save_checkpoint(tmp_path / "best", model, {"route": "uncalibrated", "model_config": {}})
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    monkeypatch.setattr("p2v.checkpoint.sha256_file", lambda path: (_ for _ in ()).throw(OSError(errno.ENOSPC, "No space left on device")))
    with torch.no_grad():
        model.weight.add_(1.0)
    with pytest.raises(OSError):
        save_checkpoint(tmp_path / "best", model, {"route": "uncalibrated", "model_config": {}})
    monkeypatch.undo()
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before
    load_state(tmp_path / "best")  # weights and sidecar still agree


def test_eval_skips_a_bad_sample_counts_and_lists_it(data_root, tmp_path, capsys):
    png = _corrupt_png(data_root)
    assert main(_eval_args(data_root, tmp_path / "eval", "--workers", "1", "--on-bad-sample", "skip", "--max-bad-fraction", "0.5")) == 0
    report = json.loads((tmp_path / "eval" / "eval.json").read_text())
    tax, model = _models(data_root)[0]
    assert report["samples"] == 2 and report["bad_samples"]["bad"] == 1 and report["bad_samples"]["of"] == 3
    assert report["bad_samples"]["samples"] == [{"sample": f"{tax}/{model}", "file": str(png), "error": report["bad_samples"]["samples"][0]["error"]}]
    captured = capsys.readouterr()
    assert "skipped 1 bad samples of 3" in captured.out and f"warning: skipped bad sample {tax}/{model}" in captured.err


def test_eval_stops_when_more_than_the_stated_fraction_is_bad(data_root, tmp_path, capsys):
    _corrupt_png(data_root)
    assert main(_eval_args(data_root, tmp_path / "eval", "--workers", "0", "--on-bad-sample", "skip")) == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("p2v eval: error:")]
    assert len(errors) == 1 and "1 of 3 test samples are bad, more than the 1.0% that --on-bad-sample skip tolerates" in errors[0]
    assert not (tmp_path / "eval" / "eval.json").exists()


def test_train_skips_a_bad_sample_and_lists_it_in_the_run(data_root, tmp_path, capsys):
    tax, model = _models(data_root)[1]
    vox = data_root / "ShapeNetVox32" / tax / model / "model.binvox"
    vox.write_bytes(b"#binvox 1\ndim 32 32 32\n")  # header only: every draw of this sample fails
    out = tmp_path / "run"
    args = ["train", "--data", str(data_root), "--out", str(out), "--stage1-epochs", "1", "--stage2-epochs", "0", "--batch-size", "3", "--workers", "0"]  # one batch: all 3
    assert main([*args, "--on-bad-sample", "skip", "--max-bad-fraction", "0.5"]) == 0
    listed = json.loads((out / "bad_samples.json").read_text())
    assert set(listed) == {"train", "val"} and all(v["total"] == 3 and list(v["samples"]) == [f"{tax}/{model}"] for v in listed.values())
    assert listed["train"]["samples"][f"{tax}/{model}"]["file"] == str(vox)
    assert "skipped bad samples: 1 train, 1 val" in capsys.readouterr().out
    assert main([*args, "--no-resume", "--out", str(tmp_path / "run2")]) == 2  # the default policy: the error, on one line
    assert str(vox) in capsys.readouterr().err


@pytest.mark.parametrize("workers", ["1", "2"])
def test_check_finds_a_missing_and_a_corrupt_file(data_root, tmp_path, capsys, workers):
    report = tmp_path / "check.json"
    assert main(["check", str(data_root), "--workers", workers, "--report", str(report)]) == 0
    assert "all files read" in capsys.readouterr().out and json.loads(report.read_text())["ok"]
    png = _corrupt_png(data_root, view=3)
    tax, model = _models(data_root)[2]
    vox = data_root / "ShapeNetVox32" / tax / model / "model.binvox"
    vox.unlink()
    meta = data_root / "ShapeNetRendering" / tax / model / "rendering" / "rendering_metadata.txt"
    lines = meta.read_text().splitlines()
    lines[1] = "10 30 0 -0.8 25"  # a negative distance
    meta.write_text("\n".join(lines) + "\n")
    assert main(["check", str(data_root), "--workers", workers, "--report", str(report)]) == 1
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and out[0].startswith("checked 3 models") and "2 broken, 1 missing and 2 corrupt files" in out[0]
    got = json.loads(report.read_text())
    assert not got["ok"] and got["models"] == 3 and got["not_in_split"] == 0
    assert {(p["file"], p["kind"]) for p in got["problems"]} == {(str(png), "corrupt"), (str(vox), "missing"), (str(meta), "corrupt")}
    assert any("line 2: distance ratio must be > 0" in p["error"] for p in got["problems"])


def test_check_refuses_what_is_not_a_data_root(tmp_path, capsys):
    assert main(["check", str(tmp_path), "--report", str(tmp_path / "check.json")]) == 2
    assert "no split file" in capsys.readouterr().err


# ---------------------------------------------------------------- COLMAP models through pycolmap


def _cameras(n: int = 4):
    import torch

    from calib.cameras import r2n2_cameras

    meta = np.array([[30.0 * i, 25.0 + i, 0.0, 0.8, 25.0] for i in range(n)])
    return r2n2_cameras(meta, 137).to(torch.float64), [f"{i:02d}.png" for i in range(n)]


@pytest.mark.parametrize("kind", ["text", "binary", "text with rigs and frames"])
def test_colmap_models_of_every_kind_read_through_pycolmap(tmp_path, kind):
    pycolmap = pytest.importorskip("pycolmap")
    import torch

    from calib.conversions import colmap_reconstruction, read_colmap_model, write_colmap_text

    cams, names = _cameras()
    points = np.random.default_rng(0).normal(size=(6, 3))
    if kind == "text":
        write_colmap_text(tmp_path, cams, names, points=points)
        assert sorted(p.name for p in tmp_path.iterdir()) == ["cameras.txt", "images.txt", "points3D.txt"]
    else:
        rec = colmap_reconstruction(cams, names, points=points)
        (rec.write_binary if kind == "binary" else rec.write_text)(str(tmp_path))
    model = read_colmap_model(tmp_path, dtype=torch.float64)
    assert model.names == names and model.models == ["SIMPLE_PINHOLE"] * 4 and np.allclose(model.points, points)
    for a, b in ((model.cameras.K, cams.K), (model.cameras.R, cams.R), (model.cameras.t, cams.t)):
        assert torch.allclose(a, b, atol=1e-6)  # float32 cameras, re-orthonormalised
    assert pycolmap.Reconstruction(str(tmp_path)).num_images() == 4


def test_malformed_colmap_models_are_one_line_errors_naming_the_file(tmp_path):
    pytest.importorskip("pycolmap")
    from calib.conversions import colmap_reconstruction, read_colmap_model, write_colmap_text

    cams, names = _cameras()
    write_colmap_text(tmp_path, cams, names)
    images = (tmp_path / "images.txt").read_text()
    line = next(x for x in images.splitlines() if x.endswith("01.png"))
    tok = line.split()
    (tmp_path / "images.txt").write_text(images.replace(line, " ".join([tok[0], "abc", *tok[2:]])))
    with pytest.raises(P2VError, match=r"images\.txt: COLMAP cannot read it, malformed or truncated \(.*Check failed") as e:
        read_colmap_model(tmp_path)
    assert "\n" not in str(e.value)
    binary = tmp_path / "bin"
    binary.mkdir()
    colmap_reconstruction(cams, names, points=np.zeros((3, 3))).write_binary(str(binary))
    data = (binary / "points3D.bin").read_bytes()
    (binary / "points3D.bin").write_bytes(data[:-7])
    with pytest.raises(P2VError, match=r"points3D\.bin: truncated"):  # checked before pycolmap, which would allocate what the counts claim
        read_colmap_model(binary)
