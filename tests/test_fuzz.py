"""Property-based fuzzing of every parser: any input gives a result or the project's own
error (P2VError), never another exception. Example counts are kept small for CI; raise
them with HYPOTHESIS_PROFILE=deep (10× the examples)."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from p2v.data.binvox import encode_binvox, parse_binvox
from p2v.errors import P2VError
from p2v.grid import GridPlacement

settings.register_profile("ci", max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("deep", max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def _tmpfile(name: str, data: bytes) -> Path:
    d = Path(tempfile.mkdtemp(prefix="p2v-fuzz-"))
    p = d / name
    p.write_bytes(data)
    return p


# binvox: random bytes, and mutations of a valid file.
_valid_binvox = encode_binvox(np.random.default_rng(0).random((8, 8, 8)) > 0.5, GridPlacement(8, (-0.5, -0.5, -0.5), 1.0))


@given(st.binary(max_size=400))
def test_binvox_random_bytes(raw):
    try:
        occ, pl = parse_binvox(raw, "f.binvox")
        assert occ.shape == (pl.resolution,) * 3
    except P2VError:
        pass


@given(st.integers(0, len(_valid_binvox) - 1), st.integers(0, 255), st.integers(0, len(_valid_binvox)))
def test_binvox_mutations(pos, value, cut):
    raw = bytearray(_valid_binvox)
    raw[pos] = value
    try:
        parse_binvox(bytes(raw[:cut]), "f.binvox")
    except P2VError:
        pass


_meta_line = st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=4)), max_size=7).map(lambda xs: " ".join(str(x) for x in xs))


@given(st.lists(_meta_line, max_size=30))
def test_rendering_metadata(lines):
    from p2v.data.r2n2 import read_metadata

    p = _tmpfile("rendering_metadata.txt", "\n".join(lines).encode())
    try:
        meta = read_metadata(p)
        assert meta.ndim == 2 and meta.shape[1] == 5 and np.isfinite(meta).all()
    except P2VError:
        pass


_json_value = st.recursive(
    st.one_of(st.none(), st.booleans(), st.floats(allow_nan=False), st.integers(-5, 5), st.text(max_size=5)),
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.sampled_from(["image", "K", "R", "t", "width", "height", "cameras", "frames", "transform_matrix", "camera_angle_x", "file_path"]), inner, max_size=6)),
    max_leaves=30,
)


def _camera_entry():
    num = st.one_of(st.floats(-3, 3), st.sampled_from([float("nan"), float("inf"), -float("inf"), 0.0]))
    mat = st.lists(st.lists(num, min_size=3, max_size=3), min_size=2, max_size=4)
    return st.fixed_dictionaries({"image": st.text(max_size=6), "K": mat, "R": mat, "t": st.lists(st.floats(-3, 3), min_size=2, max_size=4), "width": st.integers(-2, 300), "height": st.integers(-2, 300)})


@given(st.one_of(_json_value, st.fixed_dictionaries({"cameras": st.lists(_camera_entry(), max_size=4)})))
def test_cameras_json(obj):
    from calib.conversions import cameras_from_json_dict

    try:
        cams, names = cameras_from_json_dict(obj, "cameras.json")
        assert len(names) == cams.K.shape[0]
    except P2VError:
        pass


@given(_json_value)
def test_nerf_transforms(obj):
    from calib.conversions import cameras_from_nerf_transforms

    try:
        cameras_from_nerf_transforms(obj, "transforms.json")
    except P2VError:
        pass


@given(st.text(max_size=300))
def test_split_json(text):
    from p2v.data.r2n2 import read_split

    p = _tmpfile("split.json", text.encode())
    try:
        read_split(p)
    except P2VError:
        pass


_cameras_txt = "# Camera list\n1 SIMPLE_PINHOLE 512 512 560 256 256\n"
_images_txt = "# Image list\n1 1 0 0 0 0 0 2 1 00.png\n256 256 1\n2 0.99493668 0.10049866 0 0 0.1 0 2 1 01.png\n250 260 1\n"  # COLMAP checks that a track's 2D points exist
_points_txt = "# 3D points\n1 0.1 0.2 0.3 255 0 0 0.5 1 0 2 0\n"


@given(st.sampled_from(["cameras.txt", "images.txt", "points3D.txt"]), st.integers(0, 200), st.text(max_size=12), st.integers(0, 200))
def test_colmap_text_model(which, pos, insert, cut):
    from calib.conversions import read_colmap_model

    files = {"cameras.txt": _cameras_txt, "images.txt": _images_txt, "points3D.txt": _points_txt}
    text = files[which]
    pos, cut = min(pos, len(text)), min(cut, len(text))
    files[which] = (text[:pos] + insert + text[pos:])[: max(cut, pos)]
    d = Path(tempfile.mkdtemp(prefix="p2v-fuzz-colmap-"))
    for name, content in files.items():
        (d / name).write_text(content)
    try:
        model = read_colmap_model(d)
        assert len(model.names) == model.cameras.K.shape[0]
    except P2VError:
        pass


def test_the_valid_colmap_model_reads():
    """The seed of the mutation test above is itself valid (so the fuzzing explores near it)."""
    from calib.conversions import read_colmap_model

    d = Path(tempfile.mkdtemp(prefix="p2v-colmap-"))
    (d / "cameras.txt").write_text(_cameras_txt)
    (d / "images.txt").write_text(_images_txt)
    (d / "points3D.txt").write_text(_points_txt)
    model = read_colmap_model(d)
    assert model.names == ["00.png", "01.png"]
