"""Self-contained interactive HTML reports: ``report.html`` for ``p2v reconstruct`` and
``compare.html`` for ``p2v compare``.

Each page is one file that works offline and makes no request: three.js (r147, MIT, vendored
from npm into ``p2v/report_assets``), the page's viewer script, the input views (downscaled
JPEG) and the plot (PNG) are inline, and the geometry is inline data, zlib-compressed and
base64-encoded, inflated by the browser's ``DecompressionStream``:

* voxel grids as ``uint8`` probabilities in steps of 0.05 (:data:`VOXEL_LEVELS`), drawn as the
  exposed faces of the voxels at or above a threshold the page's slider sets;
* meshes with ``uint16`` positions quantised over their bounding box, points likewise, and
  camera frustums as line segments.

All geometry is in the object frame of docs/conventions.md (+Y up): a grid ``prob[x, y, z]``
covers ``[translate, translate + scale]``, so reconstruction, ground truth, cameras and sparse
points share one scene. Every 3D view of a page is drawn by one WebGL context (scissored), and
the views of a row share one camera, so they turn together.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import os
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from p2v.errors import P2VError
from p2v.grid import GridPlacement
from p2v.io import write_text

ASSETS = Path(__file__).resolve().parent / "report_assets"
VOXEL_LEVELS = 20
"""Voxel probabilities are stored as ``floor(p · 20)``: the page's threshold slider moves in
steps of 1/20 = 0.05, and ``p ≥ k/20`` is exactly ``stored ≥ k``; coarse levels compress well."""
VOXEL_FLOOR = 1.0 / VOXEL_LEVELS
ROUTE_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f")
"""matplotlib's default cycle, so a route has the colour it has in compare.png."""
GT_COLOR = "#9a9a9a"
SURFACE_COLOR = "#6f9fd8"


# --------------------------------------------------------------------------- encoding


def _pack(array: np.ndarray, level: int = 9) -> str:
    """zlib (``level``) + base64 of an array's little-endian bytes."""
    a = np.ascontiguousarray(array)
    if a.dtype.byteorder == ">":
        a = a.astype(a.dtype.newbyteorder("<"))
    return base64.b64encode(zlib.compress(a.tobytes(), level)).decode("ascii")


def _repack(layer: dict[str, Any]) -> dict[str, Any]:
    """``layer`` with its voxel data recompressed at zlib level 9."""
    raw = zlib.decompress(base64.b64decode(layer["data"]))
    return {**layer, "data": base64.b64encode(zlib.compress(raw, 9)).decode("ascii")}


def encode_volume(prob, placement: GridPlacement, levels: int = VOXEL_LEVELS, compression: int = 9) -> dict[str, Any]:
    """A voxel layer: ``prob (R, R, R)`` in ``[0, 1]`` as zlib'd (``compression``) ``uint8`` ``floor(p · levels)`` with its placement."""
    v = _numpy(prob)
    if v.ndim != 3 or len(set(v.shape)) != 1:
        raise ValueError(f"encode_volume: prob must be a cubic (R, R, R) grid, got shape {v.shape}")
    if placement.resolution != v.shape[0]:
        raise ValueError(f"encode_volume: placement resolution {placement.resolution} != grid size {v.shape[0]}")
    if not 1 <= levels <= 255:
        raise ValueError(f"encode_volume: levels must be in 1..255, got {levels}")
    q = np.floor(np.clip(np.nan_to_num(v), 0.0, 1.0) * levels + 1e-6).astype(np.uint8)
    return {"type": "voxels", "levels": int(levels), "r": int(v.shape[0]), "translate": [float(t) for t in placement.translate], "scale": float(placement.scale), "data": _pack(q, compression)}


def _quantize(points: np.ndarray) -> dict[str, Any]:
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    lo, hi = p.min(0), p.max(0)
    span = np.where(hi > lo, hi - lo, 1.0)
    q = np.rint((p - lo) / span * 65535.0).astype(np.uint16)
    return {"lo": lo.tolist(), "hi": (lo + span).tolist(), "v": _pack(q)}


def encode_mesh(vertices, faces) -> dict[str, Any] | None:
    """A mesh layer (positions quantised to 16 bits over the bounding box), ``None`` if empty."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if not len(v) or not len(f):
        return None
    index32 = len(v) > 65535
    return {"type": "mesh", **_quantize(v), "f": _pack(f.astype(np.uint32 if index32 else np.uint16)), "index32": index32}


def encode_points(points, max_points: int = 20000, seed: int = 0) -> dict[str, Any] | None:
    """A point layer, at most ``max_points`` (a fixed random subset), ``None`` if empty."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1)]
    if not len(p):
        return None
    if len(p) > max_points:
        p = p[np.sort(np.random.default_rng(seed).choice(len(p), max_points, replace=False))]
    return {"type": "points", **_quantize(p)}


def camera_frustums(K, R, t, size, depth: float) -> np.ndarray:
    """Line segments ``(N·8, 2, 3)`` drawing each camera as a pyramid ``depth`` deep.

    ``K (N, 3, 3)``, ``R (N, 3, 3)`` world→camera, ``t (N, 3)``, ``size (N, 2)`` = (width,
    height) in pixels, as :class:`calib.Cameras`. The rim is the image's border at depth
    ``depth`` in front of the camera; four edges join it to the camera centre.
    """
    K, R, t, size = (np.asarray(a, dtype=np.float64) for a in (K, R, t, size))
    segs = []
    for k in range(len(K)):
        w, h = size[k]
        px = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], dtype=np.float64)
        rays = px @ np.linalg.inv(K[k]).T  # z = 1 in the camera frame
        center = -R[k].T @ t[k]
        corners = (rays * depth) @ R[k] + center  # Rᵀ x_cam + C, row-wise
        for i in range(4):
            segs.append([center, corners[i]])
            segs.append([corners[i], corners[(i + 1) % 4]])
    return np.asarray(segs, dtype=np.float64).reshape(-1, 2, 3)


def encode_lines(segments: np.ndarray) -> dict[str, Any] | None:
    s = np.asarray(segments, dtype=np.float32).reshape(-1, 3)
    return {"type": "lines", "v": _pack(s)} if len(s) else None


def image_data_uri(image, max_side: int = 192, quality: int = 85) -> str:
    """A downscaled JPEG ``data:`` URI of an image (RGBA composited over white)."""
    from PIL import Image

    from p2v.export import _to_rgb

    im = Image.fromarray(_to_rgb(image))
    im.thumbnail((max_side, max_side), Image.Resampling.LANCZOS)
    buf = io.BytesIO()
    im.save(buf, format="JPEG", quality=quality, optimize=True)
    return "data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _fit(center, radius: float) -> dict[str, Any]:
    return {"center": [float(c) for c in center], "radius": float(max(radius, 1e-6)), "azimuth": 30.0, "elevation": 25.0}


def _grid_fit(placement: GridPlacement, occupied: np.ndarray | None = None) -> dict[str, Any]:
    """Where a view looks: the bounding sphere of the ``occupied`` voxels (a boolean grid),
    else of the whole grid's cube."""
    if occupied is not None and occupied.any():
        idx = np.argwhere(occupied)
        lo = placement.index_to_world(idx.min(0) - 0.5)
        hi = placement.index_to_world(idx.max(0) + 0.5)
        return _fit((lo + hi) / 2.0, float(np.linalg.norm(hi - lo)) / 2.0)
    center = np.asarray(placement.translate, dtype=np.float64) + placement.scale / 2.0
    return _fit(center, placement.scale * math.sqrt(3.0) / 2.0)


def _numpy(prob) -> np.ndarray:
    return prob.detach().cpu().float().numpy() if hasattr(prob, "detach") else np.asarray(prob, dtype=np.float32)


# --------------------------------------------------------------------------- page


@lru_cache(maxsize=1)
def _scripts() -> str:
    parts = []
    for name in ("three.min.js", "OrbitControls.js", "viewer.js"):
        path = ASSETS / name
        if not path.exists():
            raise P2VError("report asset missing (reinstall the package)", path)
        parts.append(path.read_text(encoding="utf-8").replace("</script", "<\\/script"))
    return "\n".join(f"<script>\n{p}\n</script>" for p in parts)


_CSS = """
:root { font: 14px/1.45 system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; color: #1d2330; }
body { margin: 0; }
#gl { position: fixed; left: 0; top: 0; z-index: 0; pointer-events: none; }
main { position: relative; z-index: 1; max-width: 1480px; margin: 0 auto; padding: 16px 20px 40px; }
h1 { font-size: 20px; margin: 4px 0 10px; } h2 { font-size: 16px; margin: 22px 0 8px; } h3 { font-size: 14px; margin: 14px 0 6px; }
.view { position: relative; border: 1px solid #d6d9de; border-radius: 4px; cursor: grab; }
.view .tag { position: absolute; left: 6px; top: 4px; font-size: 12px; color: #333; pointer-events: none; }
.controls { display: flex; flex-wrap: wrap; gap: 14px; align-items: center; margin: 8px 0; }
.facts { border-collapse: collapse; margin: 6px 0; } .facts td, .facts th { padding: 3px 10px 3px 0; text-align: left; vertical-align: top; }
table.grid { border-collapse: collapse; margin: 6px 0; font-variant-numeric: tabular-nums; }
table.grid th, table.grid td { border-bottom: 1px solid #e3e5e8; padding: 3px 9px; text-align: right; } table.grid th:first-child, table.grid td:first-child { text-align: left; }
.inputs { display: flex; flex-wrap: wrap; gap: 8px; } .inputs figure { margin: 0; font-size: 11px; color: #555; text-align: center; }
.inputs img { display: block; max-width: 140px; max-height: 140px; border: 1px solid #d6d9de; }
.why { background: #f6f7f9; border-left: 4px solid #6f9fd8; padding: 8px 12px; margin: 8px 0; }
.why.fallback { border-left-color: #d62728; }
.side { display: flex; flex-wrap: wrap; gap: 16px; align-items: flex-start; }
.row { display: flex; gap: 8px; flex-wrap: wrap; } .row .view { width: 220px; height: 220px; }
.muted { color: #667; font-size: 12px; } pre { background: #f6f7f9; padding: 8px; overflow: auto; max-height: 360px; font-size: 12px; }
"""


def _page(title: str, body: str, data: Mapping[str, Any]) -> str:
    payload = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
    return (
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
        "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n"
        "<meta http-equiv=\"Content-Security-Policy\" content=\"default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; img-src data:\">\n"
        f"<title>{html.escape(title)}</title>\n<style>{_CSS}</style>\n</head>\n<body>\n<canvas id=\"gl\"></canvas>\n<main>\n<p id=\"viewer-error\" style=\"display: none; color: #b00\"></p>\n{body}\n"
        "<p class=\"muted\">Drag to turn, wheel to zoom, right-drag to pan. One offline file: three.js r147 (MIT) and all data are inline; "
        "the page makes no request.</p>\n</main>\n"
        f"<script type=\"application/json\" id=\"p2v-data\">{payload}</script>\n{_scripts()}\n</body>\n</html>\n"
    )


def _esc(v: Any) -> str:
    return html.escape(str(v))


def _threshold_slider(threshold: float, label: str = "voxels at p ≥") -> str:
    step = 1.0 / VOXEL_LEVELS
    t = min(max(threshold, step), 1.0 - step)
    return (
        f"<label>{_esc(label)} <input type=\"range\" id=\"threshold\" min=\"{step:g}\" max=\"{1 - step:g}\" step=\"{step:g}\" value=\"{t:g}\"> "
        f"<span id=\"threshold-value\">{t:.2f}</span></label>"
    )


# --------------------------------------------------------------------------- report.html


def _self_assessment_html(report: Mapping[str, Any]) -> str:
    """The warnings of ``report`` and the per-view table of its ``self_assessment`` (masks, silhouette agreement)."""
    out = ""
    warnings = [w for w in report.get("warnings") or [] if isinstance(w, str)]
    if warnings:
        items = "".join(f"<li>{_esc(w)}</li>" for w in warnings)
        out += f"<div class=\"why fallback\" id=\"warnings\"><b>Warnings:</b><ul style=\"margin: 4px 0\">{items}</ul></div>\n"
    sa = report.get("self_assessment")
    if not isinstance(sa, Mapping):
        return out
    if "skipped" in sa:
        return out + f"<p class=\"muted\">Self-assessment skipped: {_esc(sa['skipped'])}</p>\n"
    threshold = sa.get("agreement_threshold")
    rows = []
    for v in sa.get("views") or []:
        frac, ag = v.get("mask_area_fraction"), v.get("agreement")
        verdict = "–" if v.get("explained") is None else ("yes" if v["explained"] else "<b style=\"color: #d62728\">no</b>")
        rows.append(
            f"<tr><td>{_esc(v.get('view'))}: {_esc(v.get('name'))}</td><td>{_esc(v.get('mask_mode'))}</td>"
            f"<td>{'–' if frac is None else f'{100 * frac:.0f} %'}</td><td>{'yes' if v.get('touches_border') else 'no'}</td>"
            f"<td>{'–' if ag is None else f'{ag:.2f}'}</td><td>{verdict}</td></tr>"
        )
    head = "<tr><th>view</th><th>mask made by</th><th>mask / image</th><th>touches border</th><th>silhouette agreement</th><th>explained</th></tr>"
    why = (
        f"Silhouette agreement: the IoU of each view's mask with the reconstruction projected through {_esc(sa.get('pose', 'its camera'))}; "
        + (f"below {threshold:.2f} the reconstruction does not explain the view." if isinstance(threshold, (int, float)) else "")
    )
    return out + f"<h2>Self-assessment</h2>\n<p class=\"muted\">{why}</p>\n<table class=\"grid\" id=\"self-assessment\">{head}{''.join(rows)}</table>\n"


def build_report_html(
    report: Mapping[str, Any],
    images: Sequence[np.ndarray],
    prob: Any,
    placement: GridPlacement,
    threshold: float = 0.3,
    mesh: Any = None,
    cameras: Any = None,
    points: np.ndarray | None = None,
    image_names: Sequence[str] | None = None,
    max_images: int = 24,
) -> str:
    """The page of one reconstruction.

    ``report`` is the dict ``p2v reconstruct`` writes to report.json (route, fallback
    reason, views used/dropped, pose estimation); ``images`` the input views (RGB/RGBA uint8);
    ``prob (R, R, R)`` with its ``placement`` the reconstruction; ``mesh`` (trimesh, optional)
    the exported surface at ``threshold``. ``cameras`` (:class:`calib.Cameras` in the object
    frame) and ``points (N, 3)`` (sparse points in the object frame) are drawn in the same
    scene when given. At most ``max_images`` inputs are inlined.
    """
    route = str(report.get("route", "?"))
    n_in = len(images)
    names = list(image_names) if image_names is not None else [Path(str(p)).name for p in report.get("images", [])]
    layers: list[dict[str, Any]] = []
    surface = encode_mesh(mesh.vertices, mesh.faces) if mesh is not None else None
    if surface is not None:
        layers.append({**surface, "color": SURFACE_COLOR, "tag": "surface"})
    layers.append({**encode_volume(prob, placement), "color": "#7ea6d8", "tag": "voxels"})
    occupied = _numpy(prob) >= threshold
    fits = {"object": _grid_fit(placement, occupied)}
    has_cams = cameras is not None and len(cameras) > 0
    if has_cams:
        K, R, t, size = (np.asarray(a.detach().cpu().double().numpy() if hasattr(a, "detach") else a) for a in (cameras.K, cameras.R, cameras.t, cameras.size))
        centers = np.einsum("nji,nj->ni", R, -t)
        lines = encode_lines(camera_frustums(K, R, t, size, depth=0.3 * placement.scale))
        if lines is not None:
            layers.append({**lines, "color": "#d62728", "tag": "cameras"})
        grid_center = np.asarray(placement.translate) + placement.scale / 2.0
        # A ring of cameras seen from above fills less than its bounding sphere: frame 85 % of it.
        radius = max(float(np.linalg.norm(centers - grid_center, axis=1).max()) * 0.85, placement.scale)
        fits["all"] = {**_fit(grid_center, radius), "elevation": 35.0}
        fits["initial"] = "all"  # cameras in sight first; "fit object" zooms in
    pts = encode_points(points) if points is not None else None
    if pts is not None:
        layers.append({**pts, "color": "#303642", "tag": "points", "size": 2})
    if "all" not in fits:
        fits["all"] = fits["object"]

    facts = [("route", route)]
    if isinstance(report.get("poses"), str):
        facts.append(("poses", report["poses"]))
    if report.get("model"):
        facts.append(("model", report["model"]))
    used, dropped = report.get("views_used"), report.get("dropped")
    if used is not None:
        facts.append(("views registered and used", f"{len(used)} of {n_in}" + (f" (dropped: {', '.join(map(str, dropped))})" if dropped else "")))
    else:
        facts.append(("views used", str(n_in)))
    pe = report.get("pose_estimation") or {}
    for key, label in (("num_points", "sparse points"), ("mean_reprojection_error", "mean reprojection error (px)"), ("seconds", "pose estimation (s)")):
        if isinstance(pe.get(key), (int, float)):
            facts.append((label, f"{pe[key]:.3g}" if isinstance(pe[key], float) else str(pe[key])))
    check = pe.get("check") or {}
    if check:
        facts.append(("epipolar model check", "passed" if check.get("passed", True) else "failed: the calibrated result may be off"))
    if isinstance(report.get("sparse_points_within_one_voxel"), (int, float)):
        facts.append(("sparse points within one voxel of the surface", f"{100 * report['sparse_points_within_one_voxel']:.1f} %"))
    if isinstance(report.get("seconds"), (int, float)):
        facts.append(("reconstruction (s)", f"{report['seconds']:.2f}"))
    prior = report.get("prior") or {}
    if prior:
        used = "used" if prior.get("used") else "not used" + (f" ({prior['reason']})" if prior.get("reason") else "")
        share = f"; {100 * prior['containment']:.0f} % of it inside the visual hull" if isinstance(prior.get("containment"), (int, float)) and prior.get("used") else ""
        mix = f"; the output averages it in at weight {prior['blend']:g}" if isinstance(prior.get("blend"), (int, float)) else ""
        facts.append(("uncalibrated prior (Pix2Vox++)", used + share + mix))
    # the calibrated model's last inference steps with the silhouettes (LSMConfig.hull_blend, hull_clip, silhouette_fill)
    if isinstance((report.get("hull_blend") or {}).get("weight"), (int, float)):
        facts.append(("averaged with the visual hull", f"weight {report['hull_blend']['weight']:g}"))
    if isinstance((report.get("hull_clip") or {}).get("weight"), (int, float)):
        facts.append(("multiplied with the visual hull", f"weight {report['hull_clip']['weight']:g}: what no silhouette allows taken out"))
    if isinstance((report.get("silhouette_fill") or {}).get("voxels"), int):
        facts.append(("filled to explain every silhouette", f"{report['silhouette_fill']['voxels']} voxels raised"))
    facts.append(("grid", f"{placement.resolution}³, {int(occupied.sum())} voxels at p ≥ {threshold:g}"))
    calibrated = route.startswith("calibrated")
    reason = report.get("fallback_reason") or (None if calibrated else report.get("pose_reason"))
    if reason:
        why = f"<div class=\"why fallback\"><b>Fell back to the uncalibrated route (Pix2Vox++):</b> {_esc(reason)}</div>"
    elif calibrated:
        why = "<div class=\"why\"><b>Calibrated route (LSM-Ctx-Fusion):</b> the views were unprojected into the grid with their cameras" + (
            ", which are drawn in red with the sparse points in the scene." if has_cams else ".") + "</div>"
    else:
        why = "<div class=\"why\"><b>Uncalibrated route (Pix2Vox++):</b> no poses were asked for (<code>--poses</code>); the object is reconstructed in its canonical frame.</div>"
    fact_rows = "".join(f"<tr><th>{_esc(k)}</th><td>{_esc(v)}</td></tr>" for k, v in facts)

    toggles = []
    if surface is not None:
        toggles.append(f"<label><input type=\"checkbox\" data-tag=\"surface\" checked> surface (as exported, p = {threshold:g})</label>")
    toggles.append(f"<label><input type=\"checkbox\" data-tag=\"voxels\"{'' if surface is not None else ' checked'}> voxels</label>")
    toggles.append(_threshold_slider(threshold))
    if has_cams:
        toggles.append("<label><input type=\"checkbox\" data-tag=\"cameras\" checked> cameras</label>")
    if pts is not None:
        toggles.append("<label><input type=\"checkbox\" data-tag=\"points\" checked> sparse points</label>")
    toggles.append("<button data-fit=\"object\">fit object</button>")
    if has_cams:
        toggles.append("<button data-fit=\"all\">fit cameras</button>")
    shown = list(images[:max_images])
    figs = "".join(
        f"<figure><img src=\"{image_data_uri(im)}\" alt=\"input {k + 1}\"><figcaption>{_esc(names[k] if k < len(names) else k + 1)}</figcaption></figure>"
        for k, im in enumerate(shown)
    )
    more = f" (first {len(shown)} of {n_in})" if n_in > len(shown) else ""
    title = f"p2v reconstruct: {route} route, {n_in} view(s)"
    body = (
        f"<h1>{_esc(title)}</h1>\n{why}\n<table class=\"facts\">{fact_rows}</table>\n{_self_assessment_html(report)}"
        f"<div class=\"controls\">{' '.join(toggles)}</div>\n"
        "<div class=\"view\" id=\"v-main\" style=\"height: 560px\"></div>\n"
        f"<h2>Input views{more}</h2>\n<div class=\"inputs\">{figs}</div>\n"
        f"<details><summary>report.json</summary><pre>{_esc(json.dumps(report, indent=2, default=str))}</pre></details>\n"
    )
    data = {"threshold": threshold, "groups": [{"fits": fits, "views": [{"el": "v-main", "layers": layers}]}]}
    return _page(title, body, data)


def write_report_html(path: str | os.PathLike, report: Mapping[str, Any], images: Sequence[np.ndarray], prob, placement: GridPlacement, *args: Any, **kwargs: Any) -> Path:
    """:func:`build_report_html` (same arguments after ``path``) written atomically to ``path``."""
    path = Path(path)
    write_text(path, build_report_html(report, images, prob, placement, *args, **kwargs))
    return path


# --------------------------------------------------------------------------- compare.html


@dataclass
class PredictionStore:
    """What compare.html needs of ``p2v compare``: per object, the ground truth and each
    route's prediction at one view count (``views``), encoded as they go into the page
    (a few KB each), and each route's IoU for choosing which objects to show.

    ``p2v.compare.compare(..., predictions=store)`` calls :meth:`add` for every score.
    """

    views: int
    threshold: float = 0.3
    objects: dict[tuple[str, str], dict[str, Any]] = field(default_factory=dict)

    def add(self, route: str, n: int, sample: Mapping[str, Any], prob, iou_value: float) -> None:
        if n != self.views:
            return
        key = (str(sample["taxonomy_id"][0]), str(sample["model_id"][0]))
        obj = self.objects.get(key)
        if obj is None:
            gt = sample["voxels"][0]
            gt = _numpy(gt)
            translate = tuple(float(v) for v in np.asarray(sample["grid_translate"][0]).reshape(3)) if "grid_translate" in sample else (-0.5, -0.5, -0.5)
            scale = float(np.asarray(sample["grid_scale"][0])) if "grid_scale" in sample else 1.0
            grid = GridPlacement(int(gt.shape[0]), translate, scale)
            solid = gt >= 0.5
            obj = self.objects[key] = {"grid": grid, "gt": encode_volume(solid.astype(np.float32), grid, compression=1), "occupied": solid, "routes": {}, "iou": {}}
        p = _numpy(prob)
        if p.shape == obj["occupied"].shape:
            obj["occupied"] = obj["occupied"] | (p >= self.threshold)  # the views frame every route's result
        obj["routes"][route] = encode_volume(p, obj["grid"].with_resolution(p.shape[0]), compression=1)  # fast; the page repacks what it shows
        obj["iou"][route] = float(iou_value)


def select_objects(store: PredictionStore, routes: Sequence[str]) -> dict[str, list[tuple[str, str, float]]]:
    """Per category, ``[(role, model_id, gap)]`` for the objects with the best, median and
    worst IoU gap ``IoU(routes[1]) − IoU(routes[0])`` (with one route: its IoU), ties broken by
    model id, each object once (its roles joined: "best, median")."""
    per_cat: dict[str, list[tuple[float, str]]] = {}
    for (tax, mid), obj in store.objects.items():
        iou = obj["iou"]
        if not all(r in iou for r in routes[:2]):
            continue
        gap = iou[routes[1]] - iou[routes[0]] if len(routes) > 1 else iou[routes[0]]
        per_cat.setdefault(tax, []).append((gap, mid))
    chosen: dict[str, list[tuple[str, str, float]]] = {}
    for tax, items in sorted(per_cat.items()):
        items.sort()
        picks = {"best": items[-1], "median": items[(len(items) - 1) // 2], "worst": items[0]}
        roles: dict[str, list[str]] = {}
        for role, (_, mid) in picks.items():
            roles.setdefault(mid, []).append(role)
        gaps = {mid: g for g, mid in items}
        order = sorted(roles, key=lambda m: -gaps[m])
        chosen[tax] = [(", ".join(roles[m]), m, gaps[m]) for m in order]
    return chosen


def build_compare_html(result: Mapping[str, Any], store: PredictionStore | None = None, plot_png: bytes | None = None) -> str:
    """The page of a route comparison: the table, the plot (``plot_png``, inline), the IoU per
    category at ``store.views`` views, and for each category the objects of
    :func:`select_objects` as rows of linked views: ground truth, then each route."""
    routes = list(result.get("routes", {}))
    thr = float(result.get("threshold", 0.3))
    title = f"p2v compare: {len(routes)} route(s) on {result.get('objects', '?')} objects"
    rows = []
    for route, per in result.get("routes", {}).items():
        for n, e in per.items():
            fs = "–" if e.get("fscore") is None else f"{e['fscore']:.4f}"
            reg = f"{e['views_registered_mean']:.1f}" if "views_registered_mean" in e else "–"
            pose_s = f"{e['pose_seconds_per_object']:.2f}" if "pose_seconds_per_object" in e else "–"
            rows.append(
                f"<tr><td>{_esc(route)}</td><td>{_esc(n)}</td><td>{e['iou']:.4f}</td><td>{fs}</td><td>{e['objects']}</td>"
                f"<td>{e.get('failed_poses', 0)}</td><td>{reg}</td><td>{pose_s}</td><td>{e['seconds_per_object']:.3f}</td></tr>"
            )
    table = (
        "<table class=\"grid\"><tr><th>route</th><th>views</th><th>IoU</th><th>F-Score@1%</th><th>objects</th><th>failed poses</th>"
        f"<th>views registered</th><th>s/object (poses)</th><th>s/object (reconstruction)</th></tr>{''.join(rows)}</table>"
    )
    plot = f"<img src=\"data:image/png;base64,{base64.b64encode(plot_png).decode('ascii')}\" alt=\"IoU against views\" style=\"width: 440px\">" if plot_png else ""
    body = [f"<h1>{_esc(title)}</h1>", f"<p>{_esc(result.get('data', ''))} [{_esc(result.get('subset', ''))}], IoU at p ≥ {thr:g}.</p>", f"<div class=\"side\">{table}{plot}</div>"]
    groups: list[dict[str, Any]] = []
    if store is not None and store.objects and routes:
        n = store.views
        cats = sorted({t for per in result["routes"].values() for e in per.values() for t in e["per_category"]})
        e0 = result["routes"][routes[0]].get(str(n), {}).get("per_category", {})
        names = {t: e0.get(t, {}).get("name", t) for t in cats}
        head = "".join(f"<th>{_esc(names[t])}</th>" for t in cats)
        cat_rows = "".join(
            f"<tr><td>{_esc(r)}</td>" + "".join(
                f"<td>{result['routes'][r][str(n)]['per_category'][t]['iou']:.3f}</td>" if t in result["routes"][r].get(str(n), {}).get("per_category", {}) else "<td>–</td>"
                for t in cats
            ) + "</tr>"
            for r in routes if str(n) in result["routes"][r]
        )
        body.append(f"<h2>IoU per category, {n} view(s)</h2><table class=\"grid\"><tr><th>route</th>{head}</tr>{cat_rows}</table>")
        gap = f"IoU({routes[1]}) − IoU({routes[0]})" if len(routes) > 1 else f"IoU({routes[0]})"
        body.append(
            f"<h2>Objects at {n} view(s): ground truth and each route</h2>"
            f"<p>Per category the objects with the best, median and worst gap {_esc(gap)}. The views of a row turn together.</p>"
            f"<div class=\"controls\">{_threshold_slider(thr, 'predictions at p ≥')}</div>"
        )
        colors = {r: ROUTE_COLORS[k % len(ROUTE_COLORS)] for k, r in enumerate(routes)}
        for tax, picks in select_objects(store, routes).items():
            body.append(f"<h3>{_esc(names.get(tax, tax))}</h3>")
            for role, mid, g in picks:
                obj = store.objects[(tax, mid)]
                gi = len(groups)
                panels = [("ground truth", {**_repack(obj["gt"]), "color": GT_COLOR, "tag": "gt"}, "")]
                for r in routes:
                    if r in obj["routes"]:
                        panels.append((r, {**_repack(obj["routes"][r]), "color": colors[r], "tag": "prediction"}, f"IoU {obj['iou'][r]:.3f}"))
                views, divs = [], []
                for k, (label, layer, score) in enumerate(panels):
                    el = f"v{gi}-{k}"
                    views.append({"el": el, "layers": [layer]})
                    divs.append(f"<div class=\"view\" id=\"{el}\"><span class=\"tag\">{_esc(label)}<br>{_esc(score)}</span></div>")
                body.append(f"<p class=\"muted\"><b>{_esc(role)}</b> gap {g:+.3f} · {_esc(mid)}</p><div class=\"row\">{''.join(divs)}</div>")
                groups.append({"fits": {"object": _grid_fit(obj["grid"], obj["occupied"])}, "views": views})
    return _page(title, "\n".join(body), {"threshold": thr, "groups": groups})


def write_compare_html(path: str | os.PathLike, result: Mapping[str, Any], store: PredictionStore | None = None, plot_path: str | os.PathLike | None = None) -> Path:
    """:func:`build_compare_html` written atomically to ``path`` (the plot read from ``plot_path``)."""
    path = Path(path)
    png = Path(plot_path).read_bytes() if plot_path is not None and Path(plot_path).exists() else None
    write_text(path, build_compare_html(result, store, png))
    return path
