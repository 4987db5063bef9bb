"""Reconstruction of one object from any number of images, with either route.

``reconstruct_uncalibrated`` runs Pix2Vox++; views are pushed through encoder and decoder
in chunks (bounded memory for hundreds of views) and fused once over all coarse volumes,
which is exactly the one-batch result. ``reconstruct_calibrated`` runs the LSM-style model
with cameras in the grid frame.

The module is also the one-call API: ``p2v.reconstruct(images, poses=…)`` calls
:func:`p2v.api.reconstruct` (the module is callable, so ``p2v.reconstruct`` is one name
whether it was imported as a module or not). :class:`Reconstruction` is what it returns,
with :meth:`Reconstruction.save` and :meth:`Reconstruction.to_mesh`;
:func:`assess_reconstruction` is its self-assessment.

Both network functions run the inference fast path by default (``fast=True``):
:func:`p2v.models.inference.inference_model` — BatchNorm folded, channels-last, bf16 weights
and autocast where the device has bf16 — on a copy of the model, which is made once per
call unless the caller passes a model that is already prepared (do that when
reconstructing many objects). ``fast=False`` runs the model as it is, in float32.
"""

from __future__ import annotations

import sys
import types
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from p2v.errors import P2VError
from p2v.grid import DEFAULT_GRID, GridPlacement


def check_formats(formats: Sequence[str]) -> list[str]:
    """Mesh formats as given (``"obj"``, ``".ply"``, ``" GLB"``) → ``["obj", "ply", "glb"]``; P2VError naming unknown ones."""
    from p2v.export import MESH_FORMATS

    out = [f.strip().lower().lstrip(".") for f in formats if f.strip()]
    bad = [f for f in out if f".{f}" not in MESH_FORMATS]
    if bad:
        raise P2VError(f"unknown mesh format(s) {bad}; choose from {', '.join(m[1:] for m in MESH_FORMATS)}")
    return out


@dataclass
class Reconstruction:
    """One object's reconstruction: what :func:`p2v.reconstruct` returns and ``p2v reconstruct`` writes.

    The network functions below fill the first four fields; :func:`p2v.api.reconstruct` the rest.

    Attributes:
        probabilities: ``(R, R, R)`` float32 occupancy probabilities, indexed ``[x, y, z]``.
        placement: where the grid lies in the object frame (docs/conventions.md).
        route: ``"uncalibrated"``, ``"calibrated"`` or ``"uncalibrated (fallback)"``.
        info: what the network saw (``views``).
        cameras: the cameras of the views used (:class:`calib.Cameras`, ``(V,)``) in the
            original images' pixels and the grid frame; None on the uncalibrated route.
        report: what ``report.json`` holds (route and why, poses, masks, self-assessment).
        images: the input views, RGBA uint8 ``(H_i, W_i, 4)`` (for the preview and report.html).
        names: their names.
        threshold: occupancy threshold of the binvox file and the mesh.
        colmap_similarity: COLMAP's world → the grid frame (:class:`calib.align.Sim3`), when
            COLMAP posed the views; colmap_points: its sparse points ``(N, 3)``, COLMAP's frame.
    """

    probabilities: np.ndarray  # (R, R, R) float32, [x, y, z]
    placement: GridPlacement
    route: str
    info: dict[str, Any] = field(default_factory=dict)
    cameras: Any = None
    report: dict[str, Any] = field(default_factory=dict)
    images: list[np.ndarray] = field(default_factory=list)
    names: list[str] = field(default_factory=list)
    threshold: float = 0.3
    colmap_similarity: Any = None
    colmap_points: np.ndarray | None = None

    @property
    def warnings(self) -> list[str]:
        """One line per problem found (doubtful masks, views the result does not explain, extras not written)."""
        return self.report.setdefault("warnings", [])

    def occupancy(self, threshold: float | None = None) -> np.ndarray:
        """``(R, R, R)`` bool: ``probabilities >= threshold`` (default :attr:`threshold`)."""
        return self.probabilities >= (self.threshold if threshold is None else threshold)

    def to_mesh(self, threshold: float | None = None):
        """The marching-cubes surface at ``threshold`` as a ``trimesh.Trimesh`` in the object frame (empty when nothing is occupied)."""
        from p2v.export import volume_to_mesh

        return volume_to_mesh(self.probabilities, self.placement, level=self.threshold if threshold is None else threshold)

    def save(self, out_dir, formats: Sequence[str] = ("obj", "ply", "glb"), preview: bool = True, html: bool = True) -> list[Path]:
        """Write what ``p2v reconstruct`` writes into ``out_dir``; returns the paths, report.json last.

        First the primary results: ``reconstruction.binvox`` and ``.npz``, then
        ``report.json``, then the meshes (``reconstruction.{formats}``, and
        ``reconstruction_colmap_frame.ply`` with COLMAP poses). Then the optional extras,
        ``preview.png`` and ``report.html``: a failure there is a line in :attr:`warnings`
        and the results stay. ``report.json`` is rewritten at the end with every file.
        """
        from p2v.export import save_mesh, save_preview, save_voxels, transform_mesh, volume_to_surface
        from p2v.io import write_json

        formats = check_formats(formats)
        out = Path(out_dir)
        report = self.report
        report["files"] = files = [str(p) for p in save_voxels(self.probabilities, self.placement, out, "reconstruction", self.threshold).values()]
        write_json(out / "report.json", report)
        mesh = volume_to_surface(self.probabilities, self.placement, level=self.threshold)  # no trimesh import
        for fmt in formats:
            files.append(str(save_mesh(mesh, out / f"reconstruction.{fmt}")))
        if self.colmap_similarity is not None:
            inv = np.linalg.inv(self.colmap_similarity.matrix())
            files.append(str(save_mesh(transform_mesh(mesh.to_trimesh(), inv), out / "reconstruction_colmap_frame.ply")))
            report["similarity_grid_to_colmap"] = inv.tolist()
        if preview:
            try:
                title = f"{report.get('route', self.route)} route, {len(self.images)} view(s)"
                files.append(str(save_preview(out / "preview.png", self.images, self.probabilities, self.placement, title=title, level=self.threshold)))
            except Exception as e:  # noqa: BLE001 - an optional extra: a warning, the results stay
                self.warnings.append(f"preview.png not written ({type(e).__name__}: {e})")
        if html:
            import time

            from p2v.report import write_report_html

            t0 = time.perf_counter()
            try:
                sim, pts = self.colmap_similarity, self.colmap_points
                grid_points = sim.apply_points(np.asarray(pts)) if sim is not None and pts is not None and len(pts) else None
                path = write_report_html(
                    out / "report.html", report, self.images, self.probabilities, self.placement, self.threshold, mesh=mesh, cameras=self.cameras, points=grid_points, image_names=self.names
                )
                files.append(str(path))
                report["report_html_seconds"] = time.perf_counter() - t0
            except Exception as e:  # noqa: BLE001 - an optional extra: a warning, the results stay
                self.warnings.append(f"report.html not written ({type(e).__name__}: {e})")
        write_json(out / "report.json", report)
        return [Path(f) for f in files] + [out / "report.json"]


@torch.inference_mode()
def reconstruct_uncalibrated(
    model: nn.Module, images: torch.Tensor, chunk: int = 16, device: str | torch.device = "cpu", bf16: bool = True, fast: bool = True
) -> Reconstruction:
    """``images`` (V, 3, 224, 224) preprocessed views of one object → occupancy probabilities."""
    from p2v.models.inference import inference_autocast, inference_model

    device = torch.device(device)
    net = inference_model(model, device, bf16, fast)
    coarse, context = [], []
    with inference_autocast(net, device):
        for s in range(0, images.shape[0], chunk):
            c, ctx = net.encode_decode(images[s : s + chunk].to(device))
            coarse.append(c)
            context.append(ctx)
        coarse_t, context_t = torch.cat(coarse), torch.cat(context)
        out = net.fuse_and_refine(coarse_t, context_t, coarse_t.shape[0])
    prob = out.volume[0].float().cpu().numpy()
    res = net.config.resolution
    return Reconstruction(prob, DEFAULT_GRID.with_resolution(res), "uncalibrated", {"views": int(images.shape[0])})


@torch.inference_mode()
def reconstruct_calibrated(
    model: nn.Module,
    images: torch.Tensor,
    cameras,
    placement: GridPlacement | None = None,
    device: str | torch.device = "cpu",
    bf16: bool = True,
    fast: bool = True,
    masks: torch.Tensor | None = None,
    prior: np.ndarray | torch.Tensor | None = None,
    gate_prior: bool = True,
) -> Reconstruction:
    """``images`` (V, 3, H, W) with ``cameras`` (batch V, matching the images) in the grid frame.

    ``masks`` (V, 1, H, W) in [0, 1]: the views' silhouettes, for a model that takes them
    (``config.needs_masks``). ``prior`` (R, R, R): the uncalibrated reconstruction in the grid
    frame, for a model with ``config.prior_input`` (left out: the model runs without it).
    ``gate_prior=False``: the prior is not gated (``LSMFusionNet.forward``; shape-prior poses).
    """
    from p2v.models.inference import inference_autocast, inference_model

    device = torch.device(device)
    net = inference_model(model, device, bf16, fast)
    placement = placement or DEFAULT_GRID.with_resolution(net.config.resolution)
    extra = {}
    if getattr(net.config, "needs_masks", False):
        if masks is None:
            raise P2VError("this calibrated model takes the views' silhouettes; no masks were given")
        extra["masks"] = torch.as_tensor(masks, dtype=torch.float32)[None].to(device)
    if getattr(net.config, "prior_input", False) and prior is not None:
        extra["prior"] = torch.as_tensor(np.asarray(prior), dtype=torch.float32)[None].to(device)
        extra["gate_prior"] = gate_prior
    with inference_autocast(net, device):
        out = net(
            images[None].to(device),
            cameras.K[None].float().to(device),
            cameras.R[None].float().to(device),
            cameras.t[None].float().to(device),
            cameras.size[None].float().to(device),
            torch.tensor([placement.translate], dtype=torch.float32, device=device),
            torch.tensor([placement.scale], dtype=torch.float32, device=device),
            **extra,
        )
    prob = out.volume[0].float().cpu().numpy()
    info: dict = {"views": int(images.shape[0])}
    if getattr(net.config, "prior_input", False):
        info["prior"] = prior_note(out, getattr(net.config, "prior_gate", 0.0), given=prior is not None, gated=gate_prior)
        if getattr(out, "prior_blended", None) is not None and bool(out.prior_blended[0]):
            v = int(images.shape[0])
            wl = net.config.blend_logit_weight(v, aligned=not gate_prior)
            if wl > 0:  # σ((1 − w)·logit(network) + w·logit(prior))
                info["prior"].update(blend=wl, blend_space="logit")
            else:  # the output is (1 − w)·network + w·prior
                info["prior"].update(blend=net.config.blend_weight(v), blend_space="probability")
    if getattr(out, "hull_blended", None) is not None and bool(out.hull_blended[0]):
        # the output is (1 − w)·output + w·(the visual hull carved at hull_blend_level of a voxel's footprint)
        info["hull_blend"] = {"weight": net.config.hull_blend_weight(int(images.shape[0])), "level": net.config.hull_blend_level}
    if getattr(out, "hull_clip", 0.0) > 0:
        # then multiplied by (1 − c) + c·(the touching visual hull): what no silhouette allows taken out
        info["hull_clip"] = {"weight": out.hull_clip}
    if getattr(out, "filled", None) is not None:
        # then every silhouette pixel no voxel explained got its likeliest voxel (LSMConfig.silhouette_fill)
        info["silhouette_fill"] = {"voxels": int(out.filled[0])}
    return Reconstruction(prob, placement, "calibrated", info)


def prior_note(out, gate: float, given: bool, gated: bool = True) -> dict:
    """What report.json says of the uncalibrated prior of a calibrated model: given, used, why not.

    ``gate``: the model's ``prior_gate``; ``gated=False``: the forward pass was told not to gate.
    """
    used = bool(out.prior_used[0]) if getattr(out, "prior_used", None) is not None else given
    note: dict = {"given": given, "used": used}
    c = getattr(out, "prior_containment", None)
    if c is not None:
        note["containment"] = round(float(c[0]), 4)
        note["gate"] = gate if gated else 0.0
        if gate and not gated:
            note["gate_off"] = "the cameras were found by aligning this prior to the silhouettes: its disagreement with the hull is the poses' error"
    if not given:
        note["reason"] = "no prior in these cameras' frame (only the data set's cameras and shape-prior poses share Pix2Vox++'s frame)"
    elif not used:
        note["reason"] = f"gated out: {note['containment']:.0%} of its occupancy lies inside the visual hull (< {gate:.0%}), it contradicts the silhouettes"
    return note


# ----------------------------------------------------------------------------- self-assessment

AGREEMENT_THRESHOLD = 0.65
"""Calibrated route: a view whose silhouette IoU with the reconstruction's projection through
its camera is below this is "not explained". Measured (docs/results/self_assessment.json, 41
unseen objects, bundled models, 4 views with true cameras): 3.7 % of clean views fall below
it, 88 % of corrupted ones (a mask that keeps the table, an inflated or shifted mask, a wrong
camera; the misses are mostly wrong cameras of objects that look alike from there)."""
AGREEMENT_THRESHOLD_UNCALIBRATED = 0.5
"""Uncalibrated route (each view under its best shape-prior pose): the network reconstructs
the silhouette it is given and a pose is found for it, so a wrong mask is not seen here (the
mask signals catch it); a low agreement marks a poor reconstruction (measured: 7 % of clean
single views below it, their objects at ground-truth IoU 0.26 against 0.47 for the rest)."""
MASK_LARGE_FRACTION = 0.5
"""A mask covering more of its image than this probably kept the background (a table, a wall):
no clean view of the benchmark covered more than 41 %, 61 % of the masks that kept the table did."""
ASSESS_SIZE = 112
"""Side of the images the silhouettes are compared at (half the network input: 2–3 px a 32³ voxel)."""


def projected_silhouettes(occupancy: np.ndarray | torch.Tensor, placement: GridPlacement, cameras, size: int = ASSESS_SIZE) -> torch.Tensor:
    """Silhouettes ``(V, size, size)`` {0, 1} of the occupied voxels seen by ``cameras`` ``(V,)``.

    The boundary voxels (an empty 6-neighbour) are sampled on a sub-voxel lattice (2³ points
    a voxel at 32³, one from 64³ on), projected with
    :func:`calib.cameras.project_points` into images resized from ``cameras.size`` to
    ``size²``, splatted to their pixels and closed (3×3), which fills the gaps between splats
    without moving the outline. Grids of 32³ and coarser follow the "touch" rule
    (docs/conventions.md: up to half a voxel beyond the surface), so their points are moved
    half a voxel inwards and span the middle quarter of a voxel: the ground-truth voxels of the
    bundled sample then match their renders' alpha at IoU 0.88–0.94 on average (0.66–0.79
    for whole voxel cubes).
    """
    import torch.nn.functional as F

    from calib.cameras import project_points
    from calib.shape_poses import boundary_points

    occ = torch.as_tensor(np.asarray(occupancy)).bool()
    v = len(cameras)
    out = torch.zeros(v, size, size)
    touch = occ.shape[0] <= 32
    centres = boundary_points(occ, placement, shrink=0.5 if touch else 0.0)  # (N, 3)
    if not len(centres):
        return out
    n = max(1, -(-64 // occ.shape[0]))  # ceil(64 / R)
    step = ((torch.arange(n, dtype=torch.float32) + 0.5) / n - 0.5) * (0.5 if touch else 1.0)
    offsets = torch.stack(torch.meshgrid(step, step, step, indexing="ij"), -1).reshape(-1, 3) * placement.voxel_size
    points = (centres[:, None, :] + offsets[None]).reshape(-1, 3)
    cams = cameras.resized(size, size).to(torch.float32)
    uv, z = project_points(points.expand(v, -1, -1), cams.K, cams.R, cams.t)
    ij = uv.floor().long()
    ok = (z > 0) & (ij >= 0).all(-1) & (ij < size).all(-1)
    flat = torch.where(ok, ij[..., 1] * size + ij[..., 0], torch.full_like(ij[..., 0], size * size))
    img = torch.zeros(v, size * size + 1).scatter_(1, flat, 1.0)[:, :-1].view(v, 1, size, size)
    closed = -F.max_pool2d(-F.max_pool2d(img, 3, 1, 1), 3, 1, 1)
    return closed[:, 0]


def silhouette_agreement(occupancy, placement: GridPlacement, masks: torch.Tensor, cameras, size: int = ASSESS_SIZE) -> torch.Tensor:
    """IoU ``(V,)`` of each mask ``(V, H, W)`` in [0, 1] with the projection of ``occupancy`` through its camera.

    ``cameras`` refer to the masks' pixels. Both are compared at ``size²`` (the masks
    area-resampled, then ``≥ 0.5``); an empty mask and an empty projection give 0.
    """
    import torch.nn.functional as F

    m = torch.as_tensor(masks, dtype=torch.float32)
    m = (F.interpolate(m[:, None], size=(size, size), mode="area")[:, 0] >= 0.5).float()
    sil = projected_silhouettes(occupancy, placement, cameras, size)
    inter = (sil * m).flatten(1).sum(1)
    union = (sil + m).clamp(max=1).flatten(1).sum(1)
    return inter / union.clamp_min(1)


def assess_reconstruction(
    probabilities: np.ndarray,
    placement: GridPlacement,
    masks: torch.Tensor,
    views: Sequence[dict[str, Any]],
    cameras=None,
    threshold: float = 0.3,
    agreement_threshold: float | None = None,
) -> dict[str, Any]:
    """How far the result can be trusted, per view: the mask's quality and whether the reconstruction explains it.

    Args:
        probabilities: ``(R, R, R)`` the reconstruction; placement: its grid.
        masks: ``(V, S, S)`` in [0, 1]: the masks of the network input views (cropped and
            resized as the images were).
        views: per view the facts of the mask (``name``, ``mask_mode``, ``mask_area_fraction``,
            ``touches_border``), as :func:`p2v.api.reconstruct` records them.
        cameras: ``(V,)`` the cameras the calibrated route used, in the masks' pixels and the
            grid frame; None (the uncalibrated route): each view is compared under the best
            pose the shape prior finds for it (:func:`p2v.pose_prior.shape_poses`).
        agreement_threshold: below it a view is not explained; default
            :data:`AGREEMENT_THRESHOLD` with cameras, :data:`AGREEMENT_THRESHOLD_UNCALIBRATED` without.

    Returns:
        ``{"views": [...], "agreement_threshold", "pose", "mean_agreement", "warnings": [...],
        "seconds"}``; each view with ``agreement`` (the silhouette IoU) and ``explained``.
    """
    import time

    t0 = time.perf_counter()
    if agreement_threshold is None:
        agreement_threshold = AGREEMENT_THRESHOLD if cameras is not None else AGREEMENT_THRESHOLD_UNCALIBRATED
    occ = np.asarray(probabilities) >= threshold
    warnings: list[str] = []
    pose = "the cameras used"
    agreement: list[float | None] = [None] * len(views)
    if not occ.any():
        warnings.append(f"the reconstruction is empty (no voxel at p >= {threshold:g}): it explains no view")
        agreement = [0.0] * len(views)
    else:
        if cameras is None:
            from calib.shape_poses import ShapePoseError, ShapePoseOptions
            from p2v import pose_prior

            pose = "the best shape-prior pose of each view"
            has_mask = [i for i, v in enumerate(views) if v.get("mask_mode") != "none"]
            if has_mask:
                try:
                    found = pose_prior.shape_poses(probabilities, placement, masks[has_mask], options=ShapePoseOptions(min_views=1, min_iou=0.0, threshold=threshold))
                    ious = silhouette_agreement(occ, placement, masks[has_mask], found.cameras)
                    for k, i in enumerate(has_mask):
                        agreement[i] = float(ious[k])
                except ShapePoseError as e:
                    warnings.append(f"the views could not be compared with the reconstruction ({e})")
        else:
            ious = silhouette_agreement(occ, placement, masks, cameras)
            agreement = [None if v.get("mask_mode") == "none" else float(x) for v, x in zip(views, ious)]
    rows = []
    for i, v in enumerate(views):
        label = f"view {i + 1} ({v.get('name', '?')})"
        row = {
            "view": i + 1,
            "name": v.get("name"),
            "mask_mode": v.get("mask_mode"),
            "mask_area_fraction": v.get("mask_area_fraction"),
            "touches_border": bool(v.get("touches_border", False)),
            "agreement": agreement[i],
            "explained": None if agreement[i] is None else bool(agreement[i] >= agreement_threshold),
        }
        rows.append(row)
        if v.get("mask_mode") == "none":
            warnings.append(f"{label} has no mask (no transparency, no uniform background): the whole image was taken as the object; try --mask grabcut or --masks")
            continue
        fraction = v.get("mask_area_fraction")
        if isinstance(fraction, float) and fraction > MASK_LARGE_FRACTION:
            warnings.append(f"the mask of {label} covers {100 * fraction:.0f} % of the image: it may have kept the background")
        if row["touches_border"]:
            warnings.append(f"the mask of {label} touches the image border: the object may be cut off, or the mask kept the background")
        if row["explained"] is False and occ.any():
            warnings.append(f"the reconstruction does not explain {label}: silhouette agreement {agreement[i]:.2f} < {agreement_threshold:.2f} under {pose}")
    known = [a for a in agreement if a is not None]
    return {
        "views": rows,
        "agreement_threshold": agreement_threshold,
        "pose": pose,
        "mean_agreement": float(np.mean(known)) if known else None,
        "warnings": warnings,
        "seconds": time.perf_counter() - t0,
    }


class _CallableModule(types.ModuleType):
    """This module, callable: ``p2v.reconstruct(...)`` is :func:`p2v.api.reconstruct`."""

    def __call__(self, *args: Any, **kwargs: Any) -> Reconstruction:
        from p2v.api import reconstruct

        return reconstruct(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableModule
