"""The held-out categories (bathtub, bed, bottle, guitar, mug): generators, names, rendering, loading.

They are outside the 13 R2N2 categories, for measuring transfer to categories a model never
saw: they must render and load like the others, and leave the default data set untouched.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from p2v.errors import P2VError
from p2v.grid import GridPlacement
from p2v.synth import CATEGORIES, HELDOUT_CATEGORIES, make_object, resolve_categories, resolve_category, voxelize
from p2v.synth.categories import ALL_CATEGORIES, GENERATORS, SYNSET_NAMES, Parts
from p2v.synth.command import build_config
from p2v.synth.presets import RenderConfig, model_id, object_seed, object_tasks, split_json

HELDOUT = {"02808440": "bathtub", "02818832": "bed", "02876657": "bottle", "03467517": "guitar", "03797390": "mug"}
R2N2_13 = [
    ("02691156", "airplane"),
    ("02828884", "bench"),
    ("02933112", "cabinet"),
    ("02958343", "car"),
    ("03001627", "chair"),
    ("03211117", "display"),
    ("03636649", "lamp"),
    ("03691459", "speaker"),
    ("04090263", "rifle"),
    ("04256520", "sofa"),
    ("04379243", "table"),
    ("04401088", "telephone"),
    ("04530566", "watercraft"),
]
SEEDS = (0, 1, 2, 3)


def _args(**kw) -> argparse.Namespace:
    base = {"preset": "r2n2", "categories": "all", "objects_per_category": 1, "views": 24, "size": None, "hr_size": 512, "voxels": "32"}
    return argparse.Namespace(**{**base, "seed": 0, "supersample": 4, **kw})


# --------------------------------------------------------------------------- the default set is unchanged


def test_default_categories_are_the_13_in_order():
    assert CATEGORIES == R2N2_13
    default = tuple(s for s, _ in R2N2_13)
    assert RenderConfig().synsets == default
    assert build_config(_args()).synsets == default
    assert build_config(_args(categories="")).synsets == default
    assert [t.synset for t in object_tasks(RenderConfig(objects_per_category=1))] == list(default)
    assert not set(HELDOUT) & set(default)
    # Object ids and seeds depend on (seed, synset, index) only: the values of every earlier data set.
    assert model_id(0, "02691156", 0) == "1cdf9fcacdcced0581c91478d7db366d"
    assert object_seed(0, "02691156", 0) == 1794594361417791969
    assert model_id(0, "04530566", 9) == "7cb9deb5f4b7fa4653283b30dc0dd88e"


def test_heldout_list_and_names():
    assert dict(HELDOUT_CATEGORIES) == HELDOUT
    assert [s for s, _ in HELDOUT_CATEGORIES] == sorted(HELDOUT)  # synset order, like the 13
    assert ALL_CATEGORIES == R2N2_13 + HELDOUT_CATEGORIES
    assert set(GENERATORS) == set(SYNSET_NAMES) == {s for s, _ in ALL_CATEGORIES}
    for sid, name in HELDOUT.items():
        assert resolve_category(sid) == resolve_category(name) == resolve_category(f" {name.upper()} ") == sid
    assert resolve_category("tub") == resolve_category("bath") == "02808440"
    with pytest.raises(P2VError, match="03797390 \\(mug\\)"):  # the error lists the held-out ones too
        resolve_category("unicorn")


def test_category_keywords():
    held = tuple(HELDOUT)
    assert resolve_categories("heldout") == resolve_categories("Held-Out") == held
    assert resolve_categories("mug,bottle") == ("03797390", "02876657")
    assert resolve_categories("all,heldout,mug") == tuple(s for s, _ in R2N2_13) + held
    assert resolve_categories(" , ") == ()
    assert build_config(_args(categories="heldout")).synsets == held
    assert build_config(_args(categories="mug,bottle")).synsets == ("03797390", "02876657")
    with pytest.raises(P2VError, match="unknown category 'Unicorn'"):
        build_config(_args(categories="mug,Unicorn"))
    # Mixed with the 13, objects come in the official order, the held-out ones last.
    tasks = object_tasks(RenderConfig(synsets=("03797390", "03001627", "02808440"), objects_per_category=1))
    assert [t.synset for t in tasks] == ["03001627", "02808440", "03797390"]


def test_split_entries_carry_the_names():
    config = RenderConfig(synsets=tuple(HELDOUT), objects_per_category=10)
    entries = split_json(config, object_tasks(config))
    assert [(e["taxonomy_id"], e["taxonomy_name"]) for e in entries] == list(HELDOUT.items())
    for e in entries:
        assert (len(e["train"]), len(e["val"]), len(e["test"])) == (7, 1, 2)


# --------------------------------------------------------------------------- generators


def _raw_vertices(synset: str, seed: int) -> np.ndarray:
    """The generator's own output (metric units, before normalisation)."""
    P = Parts(np.random.default_rng(seed))
    GENERATORS[synset](P)
    return np.concatenate([prim.mesh()[0] for prim, _ in P.items])


@pytest.mark.parametrize("synset", list(HELDOUT))
def test_heldout_generators_give_valid_normalised_objects(synset):
    objs = [make_object(synset, seed) for seed in SEEDS]
    for obj in objs:
        assert obj.category == synset
        assert np.isfinite(obj.vertices).all() and len(obj.triangles) > 0
        lo, hi = obj.bounds
        assert np.all(lo >= -0.5 - 1e-6) and np.all(hi <= 0.5 + 1e-6)
        assert np.linalg.norm(hi - lo) == pytest.approx(1.0, abs=1e-5)
        assert np.allclose((lo + hi) / 2, 0.0, atol=1e-6)
        assert (hi - lo).min() > 0.03  # not degenerate along any axis
        assert all(p.thickness > 0 for p in obj.parts)
        assert obj.vertices.dtype == np.float32 and obj.triangles.dtype == np.int32
        c = obj.color(obj.vertices[:50])
        assert c.shape == (50, 3) and c.min() >= 0 and c.max() <= 1
    assert max(len(o.texture_list) for o in objs) >= 2  # parts grouped, a texture per group
    assert voxelize(objs[0], GridPlacement(32)).sum() > 50
    extents = np.array([o.bounds[1] - o.bounds[0] for o in objs])
    assert np.ptp(extents, axis=0).max() > 0.01  # different seeds give different shapes
    again = make_object(synset, SEEDS[1])
    assert again.vertices.tobytes() == objs[1].vertices.tobytes()
    assert [t.kind for t in again.textures] == [t.kind for t in objs[1].textures]


@pytest.mark.parametrize("synset", list(HELDOUT))
def test_heldout_conventions(synset):
    """+Y up and, for what stands on the floor, the floor at y = 0 (metric units before normalising)."""
    for seed in SEEDS:
        v = _raw_vertices(synset, seed)
        ext = v.max(axis=0) - v.min(axis=0)
        if synset != "03467517":  # the guitar's ellipsoid bouts may reach a little below 0
            assert v[:, 1].min() == pytest.approx(0.0, abs=1e-6)
        if HELDOUT[synset] in ("bathtub", "bed"):  # furniture: wider and longer than tall
            assert ext[1] < max(ext[0], ext[2])
            assert 1.3 < ext.max() < 2.6
        if HELDOUT[synset] in ("bottle", "guitar"):  # upright
            assert ext[1] == ext.max()


# --------------------------------------------------------------------------- rendering and loading


@pytest.fixture(scope="module")
def mug_set(tmp_path_factory) -> Path:
    """``p2v render --categories mug``: 2 objects, 2 views of 32², no high-resolution copy."""
    from p2v.cli import main

    out = tmp_path_factory.mktemp("heldout")
    argv = ["render", "--preset", "r2n2", "--out", str(out), "--categories", "mug", "--objects-per-category", "2", "--views", "2"]
    assert main(argv + ["--size", "32", "--hr-size", "0", "--supersample", "1", "--workers", "1"]) == 0
    return out


def test_render_heldout_category_layout(mug_set):
    out = mug_set
    split = json.loads((out / "split.json").read_text())
    assert [(e["taxonomy_id"], e["taxonomy_name"]) for e in split] == [("03797390", "mug")]
    ids = sorted(split[0]["train"] + split[0]["val"] + split[0]["test"])
    assert len(ids) == 2
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["counts"] == {"03797390": 2} and meta["total_objects"] == 2
    assert meta["parameters"]["synsets"] == ["03797390"]
    assert sorted(p.name for p in (out / "ShapeNetRendering").iterdir()) == ["03797390"]
    assert not (out / "ShapeNetRenderingHR").exists()
    for mid in ids:
        rdir = out / "ShapeNetRendering" / "03797390" / mid / "rendering"
        assert sorted(p.name for p in rdir.iterdir()) == ["00.png", "01.png", "rendering_metadata.txt", "renderings.txt"]
        assert (out / "ShapeNetVox32" / "03797390" / mid / "model.binvox").is_file()


def test_heldout_set_loads_and_evaluates_with_names(mug_set):
    """The loader, the evaluation and the category-mean floor read it and name the category."""
    from types import SimpleNamespace

    import torch

    from p2v.baseline import CategoryMeanBaseline
    from p2v.data.r2n2 import R2N2Dataset
    from p2v.evaluate import EvalConfig, evaluate, per_category_table

    ds = R2N2Dataset(mug_set, split="train", n_views=2, categories=["mug"])
    assert len(ds) == 2 and {m.taxonomy_name for m in ds.models} == {"mug"}
    sample = ds[0]
    assert sample["taxonomy_id"] == "03797390" and tuple(sample["images"].shape) == (2, 3, 224, 224)
    assert sample["voxels"].sum() > 50

    class GroundTruth:  # a route that predicts the ground truth: no network needed
        name = "ground-truth"

        def forward(self, model, batch, n):
            return SimpleNamespace(volume=batch["voxels"])

    cfg = EvalConfig(view_counts=(1, 2), fscore=False, batch_size=2, workers=0, fast=False)
    summary = evaluate(torch.nn.Identity(), GroundTruth(), ds, cfg, progress=False)
    assert summary["results"]["2"]["per_category"]["03797390"]["name"] == "mug"
    assert summary["results"]["2"]["mean_over_samples"]["iou@0.3"] == pytest.approx(1.0)
    _, rows = per_category_table(summary)
    assert rows[0][0] == "mug (03797390)"
    floor = CategoryMeanBaseline.fit(mug_set, threshold=0.5).score(mug_set, "train")
    assert floor["per_category"]["03797390"]["name"] == "mug"
