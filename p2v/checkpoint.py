"""Checkpoints and shipped weights: safetensors + a JSON sidecar, never pickle.

A checkpoint is two files::

    NAME.safetensors   the model's state dict (tensors only; loading executes no code)
    NAME.json          metadata: format, route, model config, training config, epoch,
                       metrics, data set hash, and the sha256 of NAME.safetensors

:func:`load_checkpoint` refuses a weights file whose sha256 differs from its metadata and
validates the model config before building anything. Training state for resuming
(optimiser, scheduler, RNG states) lives in ``NAME.state.pt`` and is read with
``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import torch
from torch import nn

from p2v.errors import P2VError
from p2v.io import atomic_path, write_json

FORMAT = "p2v-checkpoint/1"


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _paths(stem: str | os.PathLike) -> tuple[Path, Path]:
    stem = Path(stem)
    if stem.suffix in (".safetensors", ".json"):
        stem = stem.with_suffix("")
    return stem.with_suffix(".safetensors"), stem.with_suffix(".json")


def save_checkpoint(stem: str | os.PathLike, model: nn.Module, meta: dict[str, Any], dtype: torch.dtype | None = None) -> Path:
    """Write ``stem.safetensors`` and ``stem.json`` atomically; returns the weights path.

    ``dtype`` (e.g. ``torch.float16``) converts floating-point tensors for shipping. Both
    files are written in full to temporary names before either replaces its old version, so
    a write that fails (a full disk) leaves the previous pair as it was.
    """
    from safetensors.torch import save_file

    weights, sidecar = _paths(stem)
    state = {}
    for k, v in model.state_dict().items():
        v = v.detach().cpu()
        if dtype is not None and v.is_floating_point():
            v = v.to(dtype)
        state[k] = v.contiguous()
    # Exits in reverse order: the weights are renamed into place, then the sidecar; only renames remain once both are written.
    with atomic_path(sidecar) as tmp_sidecar, atomic_path(weights) as tmp:
        save_file(state, str(tmp), metadata={"format": FORMAT, "route": str(meta.get("route", ""))})
        digest = sha256_file(tmp)
        write_json(tmp_sidecar, {"format": FORMAT, **meta, "weights": weights.name, "sha256": digest})
    return weights


def read_metadata(stem: str | os.PathLike) -> dict[str, Any]:
    """The JSON sidecar of a checkpoint, validated for format."""
    weights, sidecar = _paths(stem)
    if not sidecar.exists():
        raise P2VError("checkpoint metadata (.json beside the .safetensors) not found", sidecar)
    try:
        meta = json.loads(sidecar.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise P2VError(f"checkpoint metadata is not valid JSON ({e})", sidecar) from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise P2VError(f"not a p2v checkpoint (format {meta.get('format') if isinstance(meta, dict) else None!r})", sidecar)
    for key in ("route", "model_config", "sha256"):
        if key not in meta:
            raise P2VError(f"checkpoint metadata lacks {key!r}", sidecar)
    return meta


def load_state(stem: str | os.PathLike, verify: bool = True) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Read a checkpoint's tensors and metadata, checking the weights' sha256."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    weights, sidecar = _paths(stem)
    meta = read_metadata(stem)
    if "weights" in meta:  # the sidecar names its weights file (training's last.json does)
        name = str(meta["weights"])
        if "/" in name or "\\" in name or name.startswith("."):
            raise P2VError(f"checkpoint metadata names weights outside its folder ({name!r})", sidecar)
        weights = sidecar.parent / name
    if not weights.exists():
        raise P2VError("checkpoint weights not found", weights)
    if verify and sha256_file(weights) != meta["sha256"]:
        raise P2VError("checkpoint weights do not match the sha256 in their metadata (corrupt or tampered); refusing to load", weights)
    try:
        state = load_file(str(weights))
    except (SafetensorError, OSError, ValueError) as e:
        raise P2VError(f"cannot read safetensors weights ({e})", weights) from None
    return state, meta


def load_checkpoint(stem: str | os.PathLike, map_location: str | torch.device = "cpu") -> tuple[nn.Module, dict[str, Any]]:
    """Build the model a checkpoint describes and load its weights (fp32, eval mode)."""
    from p2v.routes import get_route

    state, meta = load_state(stem)
    route = get_route(meta["route"])
    try:
        model = route.build(meta["model_config"])
    except (TypeError, ValueError, KeyError) as e:
        raise P2VError(f"invalid model config in checkpoint metadata ({e})", _paths(stem)[1]) from None
    state = {k: (v.float() if v.is_floating_point() else v) for k, v in state.items()}
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise P2VError(f"checkpoint does not fit its model config (missing {len(missing)} keys e.g. {missing[:2]}, unexpected {len(unexpected)} e.g. {unexpected[:2]})", _paths(stem)[0])
    int8 = meta.get("int8_encoder")
    if int8 and hasattr(model, "encoder"):
        # Activation ranges measured on these weights (scripts/calibrate_int8.py): the int8
        # encoder of the fast path is built from them without a calibration pass.
        model.encoder.int8_scales = {k: list(v) for k, v in int8["scales"].items()}
    fusion8 = meta.get("int8_fusion")
    if fusion8 and hasattr(model, "fusion"):
        # the same for the multi-scale context fusion's 3-D convolutions (p2v.models.quantized.Int8FusionScore)
        model.fusion.int8_ranges = {k: [list(r) for r in v] for k, v in fusion8["ranges"].items()}
    deconv8 = meta.get("int8_decoder")
    if deconv8:
        # and for Pix2Vox++'s decoder's transposed convolutions (p2v.models.quantized.Int8ConvTranspose3d)
        model.int8_decoder_ranges = {k: [list(r) for r in v] for k, v in deconv8["ranges"].items()}
    conv8 = meta.get("int8_conv3d")
    if conv8:
        # and for the calibrated route's per-view block and 3-D U-Net (p2v.models.quantized.Int8Conv3d)
        model.int8_conv3d_ranges = {k: [list(r) for r in v] for k, v in conv8["ranges"].items()}
    return model.to(map_location).eval(), meta


# ----------------------------------------------------------------------------- shipped weights

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
BUNDLED = {"uncalibrated": "pix2voxpp-F-32", "calibrated": "lsm-ctx-fusion-32"}


def bundled_weights(route: str) -> Path:
    """Stem of the weights shipped in the package for a route (``p2v/weights/NAME``)."""
    stem = WEIGHTS_DIR / BUNDLED[route]
    if not stem.with_suffix(".json").exists():
        raise P2VError(f"no bundled weights for the {route} route in this installation; pass --model CHECKPOINT", stem.with_suffix(".json"))
    return stem


def resolve_model(model: str | os.PathLike | None, route: str) -> Path:
    """A checkpoint stem from ``--model`` (file, stem, or run folder holding best.json) or the bundled default."""
    if model is None:
        return bundled_weights(route)
    p = Path(model)
    if p.is_dir():
        for name in ("best", "last"):
            if (p / f"{name}.json").exists():
                return p / name
        raise P2VError("folder holds no checkpoint (best.json or last.json)", p)
    if p.suffix in (".safetensors", ".json"):
        p = p.with_suffix("")
    if not p.with_suffix(".json").exists():
        raise P2VError("checkpoint not found (expected NAME.safetensors + NAME.json)", model)
    return p
