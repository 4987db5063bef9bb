"""Run state on disk: the resumable checkpoint, weights to start from, the learning curve across legs."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import torch
from torch import nn

from p2v.errors import P2VError
from p2v.train.config import TrainConfig
from p2v.train.distributed import unwrap


def save_training_state(out: Path, global_epoch: int, model: nn.Module, meta: dict[str, Any], train_state: dict[str, Any]) -> None:
    """Write epoch-numbered weights + state, then commit them by atomically replacing ``last.json``.

    A run killed at any point leaves ``last.json`` naming a complete, earlier epoch. A write
    that fails (a full disk) removes what it wrote of this epoch and raises :class:`P2VError`
    saying which checkpoint is intact: the run resumes from it.
    """
    from p2v.checkpoint import save_checkpoint, sha256_file
    from p2v.io import atomic_path, write_json

    stem = out / f"epoch-{global_epoch:04d}"
    state_path = stem.with_suffix(".state.pt")
    try:
        with atomic_path(state_path) as tmp:
            torch.save(train_state, tmp)
        save_checkpoint(stem, model, meta)
        full = __import__("json").loads(stem.with_suffix(".json").read_text())
        full.update(state=state_path.name, state_sha256=sha256_file(state_path))
        write_json(out / "last.json", full)
    except OSError as e:
        committed = _committed_files(out)
        for path in (state_path, stem.with_suffix(".safetensors"), stem.with_suffix(".json")):
            if path.name not in committed:
                path.unlink(missing_ok=True)
        intact = f"the previous checkpoint ({out / 'last.json'}, epoch {_committed_epoch(out)}) is intact; the same command resumes from it" if committed else "no earlier checkpoint"
        raise P2VError(f"could not write the checkpoint of epoch {global_epoch} ({e.strerror or e}); {intact}", out) from e
    stem.with_suffix(".json").unlink()
    for old in out.glob("epoch-*"):  # keep only the committed epoch
        if not old.name.startswith(stem.name):
            old.unlink(missing_ok=True)


def _committed_files(out: Path) -> set[str]:
    """The file names the committed ``last.json`` refers to (empty without one)."""
    import json

    try:
        meta = json.loads((out / "last.json").read_text())
    except (OSError, ValueError):
        return set()
    return {str(meta.get("weights", "")), str(meta.get("state", ""))} - {""}


def _committed_epoch(out: Path) -> int | str:
    import json

    try:
        return json.loads((out / "last.json").read_text()).get("global_epoch", "?")
    except (OSError, ValueError):
        return "?"


def init_from_checkpoint(
    model: nn.Module, stem: str, verbose: bool = True, route: str = "uncalibrated"
) -> tuple[list[str], dict[str, Any]]:
    """Copy every tensor of another checkpoint whose name and shape match.

    Returns the names not copied and the checkpoint's metadata (its ``samples_seen`` and
    ``legs`` continue the learning curve of the new run).
    """
    from p2v.checkpoint import load_state, resolve_model

    state, meta = load_state(resolve_model(stem, route))
    own = model.state_dict()
    usable = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
    expanded = {k: _expand_input_channels(v, own[k]) for k, v in state.items() if k in own and k not in usable}
    expanded = {k: v for k, v in expanded.items() if v is not None}
    usable.update(expanded)
    model.load_state_dict(usable, strict=False)
    skipped = sorted(set(own) - set(usable))
    if verbose:
        print(
            f"initialised {len(usable)}/{len(own)} tensors from {stem}"
            + (f" ({len(expanded)} with new input channels at zero, e.g. {sorted(expanded)[:2]})" if expanded else "")
            + (f"; kept fresh: {len(skipped)} (e.g. {skipped[:2]})" if skipped else "")
        )
    return skipped, meta


def _expand_input_channels(old: torch.Tensor, like: torch.Tensor) -> torch.Tensor | None:
    """A convolution weight ``(out, in, k…)`` grown to ``like``'s larger ``in`` with the new input channels at zero.

    New inputs (a silhouette, a hull grid) are appended after the old ones, so the grown
    layer computes exactly what the old one did until training moves the new weights.
    ``None`` when the shapes differ otherwise.
    """
    if old.ndim < 3 or old.ndim != like.ndim or old.shape[0] != like.shape[0] or old.shape[2:] != like.shape[2:] or old.shape[1] >= like.shape[1]:
        return None
    grown = torch.zeros(like.shape, dtype=old.dtype)
    grown[:, : old.shape[1]] = old
    return grown


def _load_resume(cfg: TrainConfig, out: Path, model: nn.Module) -> dict[str, Any]:
    """Rank 0's view of where the run stands: resume point (``last.json``) or a fresh start.

    Loads the checkpoint's weights into ``model``; returns the counters and the optimizer and
    scheduler states (CPU tensors) for every rank.
    """
    from p2v.checkpoint import load_state, sha256_file

    found: dict[str, Any] = dict(start_stage=0, start_epoch=0, best_iou=-1.0, best_epoch=-1, resumed=False, samples_seen=0, legs=[])
    found.update(opt_state=None, sched_state=None, ema_state=None)
    if not (cfg.resume and (out / "last.json").exists()):
        return found
    state, meta = load_state(out / "last")
    unwrap(model).load_state_dict(state)
    state_file = out / str(meta.get("state", ""))
    if not state_file.is_file() or sha256_file(state_file) != meta.get("state_sha256"):
        raise P2VError(
            "training state named by last.json is missing or does not match its sha256; use --no-resume to start over", state_file
        )
    train_state = torch.load(state_file, map_location="cpu", weights_only=True)
    found.update(
        start_stage=meta["stage_index"],
        start_epoch=meta["epoch_in_stage"] + 1,
        best_iou=meta.get("best_val_iou", -1.0),
        best_epoch=meta.get("best_epoch", -1),
        opt_state=train_state["optimizer"],
        sched_state=train_state["scheduler"],
        ema_state=train_state.get("ema"),
        resumed=True,
        samples_seen=int(meta.get("samples_seen", 0)),
        legs=list(meta.get("legs", [])),
    )
    return found


def describe_machine(device: torch.device) -> str:
    """One line naming what trains a leg (GPU name, or CPU model and threads)."""
    if device.type == "cuda":
        return f"cuda: {torch.cuda.get_device_name(device)}"
    import platform

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"cpu: {cpu}, {torch.get_num_threads()} threads"


LOG_FIELDS = ["leg", "samples_seen", "stage", "epoch", "global_epoch", "loss", "val_iou", "lr", "samples_per_s", "seconds"]


def _write_curve(path: Path, rows: list[dict[str, Any]]) -> None:
    """A fresh ``log.csv``: the header and the rows inherited from earlier legs."""
    from p2v.io import atomic_path

    with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(LOG_FIELDS)
        for row in rows:
            w.writerow([row.get(k, "") for k in LOG_FIELDS])


def read_curve(path: Path) -> list[dict[str, Any]]:
    """The rows of a run's ``log.csv`` (numbers parsed), [] when there is none."""
    if not path.exists():
        return []
    rows = []
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            row: dict[str, Any] = {}
            for k, v in r.items():
                try:
                    row[k] = int(v) if k in ("leg", "samples_seen", "epoch", "global_epoch") else (v if k == "stage" else float(v))
                except (TypeError, ValueError):
                    row[k] = v
            rows.append(row)
    return rows
