"""The Python API: what ``p2v reconstruct`` does, in one call.

::

    import p2v

    rec = p2v.reconstruct(["a.png", "b.png", "c.png"])        # no poses: Pix2Vox++
    rec = p2v.reconstruct("photos/", poses="shape")            # poses from the shape prior: LSM-Ctx-Fusion
    rec = p2v.reconstruct(arrays, poses=cameras, masks=masks)  # numpy/PIL images, calib.Cameras, own masks
    rec.probabilities, rec.placement, rec.route, rec.cameras, rec.report
    rec.warnings                                               # doubtful masks, views the result does not explain
    mesh = rec.to_mesh()                                       # trimesh.Trimesh in the object frame
    rec.save("result/")                                        # what the command writes

``p2v reconstruct`` is a thin shell over :func:`reconstruct` and
:meth:`p2v.reconstruct.Reconstruction.save`. Models load once with :func:`load_model` and
can be passed to many calls (their fast inference copy is made once).

Images are file paths, folders (their images, sorted by name), numpy arrays (``(H, W)``,
``(H, W, 3)`` or ``(H, W, 4)``, uint8 or floats in [0, 1]) or PIL images; files are decoded at
the working size of :func:`p2v.data.folder.load_views`. Masks likewise, one per image (any
non-zero pixel is object; an RGBA mask with transparency: its alpha), or a folder whose files
are matched to the images by name as ``--masks DIR`` does
(:func:`p2v.data.images.find_mask_file`: ``masks/a.png`` for ``a.png``, any ``masks/a.*`` for
``a.jpg``, or COLMAP's ``masks/a.jpg.png``; COLMAP then extracts features inside them).
Poses are what ``--poses`` takes: a :class:`calib.Cameras` ``(V,)`` for the
images as given (their pixels, any world frame), a ``cameras.json`` / NeRF ``transforms.json``
path, a COLMAP sparse model folder, or ``"colmap"``, ``"shape"``, ``"auto"``.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from p2v.errors import P2VError
from p2v.reconstruct import Reconstruction

ImageLike = str | os.PathLike | np.ndarray | Any
"""A file path, a numpy array or a PIL image."""

POSE_METHODS = ("shape", "auto")
"""``poses=`` strings answered by :func:`p2v.pose_prior.choose_poses` (the uncalibrated result first, then
poses); :func:`pose_methods` adds any that ``p2v.pose_prior.POSE_METHODS`` lists."""


def pose_methods() -> tuple[str, ...]:
    """The pose-prior methods ``poses=`` takes besides cameras, files and ``"colmap"``."""
    from p2v import pose_prior

    extra = tuple(m for m in getattr(pose_prior, "POSE_METHODS", ()) if m not in POSE_METHODS and m != "colmap")
    return POSE_METHODS + extra


# ----------------------------------------------------------------------------- models


@dataclass
class Model:
    """A loaded network with what its checkpoint says about it.

    Attributes:
        net: the module (fp32, eval mode); route: ``"uncalibrated"`` or ``"calibrated"``;
        name: the checkpoint's name; meta: its metadata (the JSON sidecar).
    """

    net: nn.Module
    route: str
    name: str
    meta: dict[str, Any] = field(default_factory=dict)
    _fast: dict[tuple[str, bool], nn.Module] = field(default_factory=dict, repr=False)

    @property
    def config(self):
        """The model's config (``ModelConfig`` or ``LSMConfig``: ``resolution``, ``needs_masks``, …)."""
        return self.net.config

    def inference(self, device: str | torch.device = "cpu", bf16: bool = True) -> nn.Module:
        """The fast inference copy (:func:`p2v.models.inference.inference_model`), made once per device and precision."""
        from p2v.models.inference import inference_model

        key = (str(torch.device(device)), bool(bf16))
        if key not in self._fast:
            self._fast[key] = inference_model(self.net, device, bf16)
        return self._fast[key]


def _route_of(net: nn.Module) -> str:
    return "uncalibrated" if hasattr(net, "encode_decode") else "calibrated"


def load_model(name_or_path: str | os.PathLike | nn.Module | Model | None = None, route: str = "uncalibrated") -> Model:
    """A network by bundled name (``"pix2voxpp-F-32"``, ``"lsm-ctx-fusion-32"``), checkpoint path
    (``NAME.json``/``.safetensors``/stem, or a run folder holding ``best.json``), or module.

    ``None`` gives the bundled weights of ``route``. The route of a checkpoint is the one its
    metadata names (``route`` only picks the default).
    """
    from p2v.checkpoint import BUNDLED, WEIGHTS_DIR, load_checkpoint, resolve_model

    if isinstance(name_or_path, Model):
        return name_or_path
    if isinstance(name_or_path, nn.Module):
        return Model(name_or_path.eval(), _route_of(name_or_path), type(name_or_path).__name__)
    if route not in BUNDLED:
        raise P2VError(f"route must be one of {', '.join(BUNDLED)}, got {route!r}")
    if name_or_path is not None and str(name_or_path) in BUNDLED.values():
        stem = WEIGHTS_DIR / str(name_or_path)
    else:
        stem = resolve_model(name_or_path, route)
    net, meta = load_checkpoint(stem)
    return Model(net, meta["route"], str(meta.get("name") or Path(stem).name), meta)


class _Models:
    """The two networks a call may need, loaded when first needed (``model`` / ``lsm_model`` as given)."""

    def __init__(self, model, lsm_model):
        self.specs: dict[str, Any] = {"uncalibrated": None, "calibrated": None}
        for spec, default in ((model, "uncalibrated"), (lsm_model, "calibrated")):
            if spec is None:
                continue
            route = self._route(spec, default)
            if self.specs[route] is not None:
                raise P2VError(f"two {route} models given (model= and lsm_model=)")
            self.specs[route] = spec
        self.loaded: dict[str, Model] = {}

    @staticmethod
    def _route(spec, default: str) -> str:
        from p2v.checkpoint import BUNDLED, read_metadata, resolve_model

        if isinstance(spec, Model):
            return spec.route
        if isinstance(spec, nn.Module):
            return _route_of(spec)
        for route, name in BUNDLED.items():
            if str(spec) == name:
                return route
        return str(read_metadata(resolve_model(spec, default))["route"])

    def get(self, route: str) -> Model:
        if route not in self.loaded:
            self.loaded[route] = load_model(self.specs[route], route)
        return self.loaded[route]


# ----------------------------------------------------------------------------- inputs


def _is_path(x: Any) -> bool:
    return isinstance(x, (str, os.PathLike))


def _is_pil(x: Any) -> bool:
    return hasattr(x, "mode") and hasattr(x, "convert") and hasattr(x, "size")


def _to_rgba(image: Any, name: str) -> np.ndarray:
    """A numpy array or PIL image → ``(H, W, 4)`` uint8 RGBA (uint8, bool, or floats in [0, 1])."""
    from p2v.data.images import MIN_SIDE

    if _is_pil(image):
        image = np.asarray(image.convert("RGBA"))
    a = np.asarray(image)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[2] not in (1, 3, 4):
        raise P2VError(f"an image must be (H, W), (H, W, 3) or (H, W, 4), got shape {a.shape}", name)
    if a.dtype == bool:
        a = a.astype(np.uint8) * 255
    elif a.dtype != np.uint8:
        f = a.astype(np.float64)
        if not np.isfinite(f).all():
            raise P2VError("image has non-finite values", name)
        a = np.clip(np.round(f * 255.0 if f.max() <= 1.0 else f), 0, 255).astype(np.uint8)
    if a.shape[2] == 1:
        a = np.repeat(a, 3, axis=2)
    if a.shape[2] == 3:
        a = np.concatenate([a, np.full(a.shape[:2] + (1,), 255, np.uint8)], axis=2)
    if min(a.shape[:2]) < MIN_SIDE:
        raise P2VError(f"image is too small ({a.shape[1]}x{a.shape[0]} pixels; at least {MIN_SIDE} a side)", name)
    return np.ascontiguousarray(a)


def _image_items(images: Any) -> list[Any]:
    if _is_path(images) or _is_pil(images):
        return [images]
    if isinstance(images, np.ndarray):
        return list(images) if images.ndim == 4 else [images]
    return list(images)


def load_views(images: ImageLike | Iterable[ImageLike], names: Sequence[str] | None = None, mask_dir: str | os.PathLike | None = None) -> tuple[list[Any], list[str]]:
    """Images as :func:`reconstruct` takes them → ``(views, names)``.

    Files become :class:`p2v.data.images.LoadedImage` decoded at the working size
    (:func:`p2v.data.folder.load_views`, with ``mask_dir``'s masks in their alpha); arrays and
    PIL images become RGBA uint8 ``(H, W, 4)``. A ``(V, H, W, C)`` array is ``V`` images;
    in-memory images are named ``view_00.png``, … unless ``names`` are given.
    """
    from p2v.data import folder
    from p2v.data.images import list_images

    items = _image_items(images)
    if not items:
        raise P2VError("no images given")
    entries: list[Any] = []  # a Path (loaded below, all in one call) or an RGBA array
    for item in items:
        if _is_path(item):
            entries.extend(list_images([item]))
        else:
            entries.append(_to_rgba(item, f"image {len(entries)}"))
    files = [e for e in entries if isinstance(e, Path)]
    loaded = iter(folder.load_views(files, masks=mask_dir) if files else [])
    views = [next(loaded) if isinstance(e, Path) else e for e in entries]
    if names is not None:
        names = [Path(str(n)).name for n in names]
        if len(names) != len(views):
            raise P2VError(f"{len(names)} names for {len(views)} images")
    else:
        names = [e.name if isinstance(e, Path) else f"view_{i:02d}.png" for i, e in enumerate(entries)]
    return views, list(names)


def _rgba_of(view: Any) -> np.ndarray:
    return view.rgba if hasattr(view, "rgba") else view


def mask_to_alpha(mask: Any, name: str = "mask") -> np.ndarray:
    """A mask array or PIL image → ``(H, W)`` uint8 alpha: 255 where any channel is non-zero,
    or, for an RGBA cut-out with transparency, where its alpha is at least 128."""
    from p2v.data.folder import has_transparency

    if _is_pil(mask):
        mask = np.asarray(mask.convert("RGBA"))
    a = np.asarray(mask)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim == 2:
        return np.where(a != 0, 255, 0).astype(np.uint8)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise P2VError(f"a mask must be (H, W), (H, W, 3) or (H, W, 4), got shape {a.shape}", name)
    if a.shape[2] == 4 and has_transparency(a.astype(np.uint8) if a.dtype == bool else _to_rgba(a, name)):
        return np.where(_to_rgba(a, name)[..., 3] >= 128, 255, 0).astype(np.uint8)
    return np.where(a[..., :3].any(-1), 255, 0).astype(np.uint8)


def _mask_for(mask: Any, view: Any, name: str) -> np.ndarray:
    """One given mask (file, array or PIL image) → alpha ``(h, w)`` uint8 at its view's size."""
    import cv2

    from p2v.data.images import read_mask

    h, w = _rgba_of(view).shape[:2]
    if _is_path(mask):
        original = getattr(view, "original_size", (w, h))
        return read_mask(mask, tuple(original), (w, h), name, getattr(view, "orientation", 1))
    alpha = mask_to_alpha(mask, f"mask of {name}")
    mh, mw = alpha.shape
    if (mh, mw) != (h, w):
        ow, oh = getattr(view, "original_size", (w, h))
        if abs((mw / mh) / (ow / oh) - 1) > max(0.01, 1.0 / min(mh, mw)):
            raise P2VError(f"mask is {mw}x{mh} pixels but {name} is {ow}x{oh} (another aspect ratio)", f"mask of {name}")
        alpha = cv2.resize(alpha, (w, h), interpolation=cv2.INTER_AREA if mw > w else cv2.INTER_LINEAR)
    if not (alpha >= 128).any():
        raise P2VError(f"mask of {name} is empty (no non-zero pixel): nothing to reconstruct")
    return alpha


def load_masks(masks: Any, views: Sequence[Any], names: Sequence[str]) -> list[np.ndarray | None] | None:
    """Masks given as a sequence → one alpha ``(h_i, w_i)`` uint8 (or None: make it) per view.

    A folder is read by :func:`load_views` (files) and here for in-memory images (matched to
    ``names`` by :func:`p2v.data.images.find_mask_file`).
    """
    from p2v.data.images import find_mask_file

    if masks is None:
        return None
    if _is_path(masks):
        return [None if hasattr(v, "rgba") else _mask_for(find_mask_file(masks, n), v, n) for v, n in zip(views, names)]
    if isinstance(masks, np.ndarray) and masks.ndim >= 3 and len(masks) == len(views) and masks.shape[1:3] == _rgba_of(views[0]).shape[:2]:
        entries = list(masks)  # a (V, H, W[, C]) stack
    elif isinstance(masks, np.ndarray) or _is_pil(masks):
        entries = [masks]
    else:
        entries = list(masks)
    if len(entries) != len(views):
        raise P2VError(f"{len(entries)} masks for {len(views)} images")
    return [None if m is None else _mask_for(m, v, n) for m, v, n in zip(entries, views, names)]


# ----------------------------------------------------------------------------- views


@dataclass
class _Views:
    """The views of one call, masked once: what the networks, the pose sources and the self-assessment share."""

    views: list[Any]  # LoadedImage (files) or RGBA arrays, with the mask in use as alpha
    shown: list[np.ndarray]  # the inputs as given (preview, report.html)
    names: list[str]
    made: list[dict[str, Any]]  # per view how the mask was made (compute_alpha's info, "file", "given")

    @property
    def masked(self) -> list[np.ndarray]:
        """RGBA arrays with the mask in use as alpha (what :mod:`p2v.pose_prior` reads)."""
        return [_rgba_of(v) for v in self.views]

    @property
    def paths(self) -> list[Path | None]:
        return [getattr(v, "path", None) for v in self.views]

    def prepare(self, keep: Sequence[int] | None = None, cameras=None):
        """``prepare_views`` of the views ``keep`` (default all), one at a time with the mode each needs.

        Returns ``(images (V, 3, 224, 224), cameras or None, info for pose_prior, info for
        the report, masks (V, 1, 224, 224) through the same crop and resize)``.
        """
        from calib.cameras import Cameras
        from p2v.data.folder import prepare_views

        keep = list(range(len(self.views))) if keep is None else list(keep)
        images, cams, views, shown, masks = [], [], [], [], []
        info: dict[str, Any] = {}
        for k, i in enumerate(keep):
            mode = "none" if self.made[i]["mask_mode"] == "none" else "file"  # "file": the alpha is the mask
            x, c, info, m = prepare_views([self.views[i]], None if cameras is None else cameras[k : k + 1], mask_mode=mode, names=[self.names[i]], return_masks=True)
            images.append(x)
            masks.append(m)
            if c is not None:
                cams.append(c[0])
            v = info["views"][0]
            views.append(v)
            made = {key: val for key, val in self.made[i].items() if key != "note"}
            notes = [n for n in (self.made[i].get("note"), v.get("note")) if n]
            alpha = self.masked[i][..., 3]
            area = 1.0 if mode == "none" else float((alpha >= 128).mean())
            shown.append({**v, **made, "mask_area_fraction": area, **({"note": "; ".join(notes)} if notes else {})})
        common = {key: val for key, val in info.items() if key != "views"}
        return torch.cat(images), (Cameras.stack(cams) if cams else None), {**common, "views": views}, {**common, "views": shown}, torch.cat(masks)


def _mask_views(views: list[Any], names: list[str], mask_mode: str, given: list[np.ndarray | None] | None, mask_dir) -> _Views:
    """Each view's mask, made once: the mask files (``mask_dir``), the ``given`` ones, else :func:`p2v.data.folder.compute_alpha`."""
    import dataclasses

    from p2v.data.folder import compute_alpha

    out, shown, made = [], [], []
    for i, v in enumerate(views):
        rgba = _rgba_of(v)
        shown.append(rgba)
        if getattr(v, "mask_file", None) is not None:
            alpha, info = rgba[..., 3], {"mask_mode": "file"}
        elif given is not None and given[i] is not None:
            alpha, info = given[i], {"mask_mode": "file" if mask_dir is not None else "given"}
        else:
            alpha, info = compute_alpha(rgba, mask_mode, names[i])
        m = rgba.copy()
        m[..., 3] = alpha
        out.append(dataclasses.replace(v, rgba=m) if hasattr(v, "rgba") else m)
        made.append(info)
    return _Views(out, shown, names, made)


@contextlib.contextmanager
def _workdir(workdir: str | os.PathLike | None):
    """``workdir``, or a temporary folder removed afterwards."""
    if workdir is not None:
        Path(workdir).mkdir(parents=True, exist_ok=True)
        yield Path(workdir)
        return
    with tempfile.TemporaryDirectory(prefix="p2v-") as d:
        yield Path(d)


def _image_files(views: _Views, folder: Path) -> list[Path]:
    """Files of the views for COLMAP: the given files; in-memory images written as PNG (their mask as alpha) into ``folder``."""
    from PIL import Image

    out = []
    for p, im, n in zip(views.paths, views.masked, views.names):
        if p is None:
            p = folder / "images" / n
            p.parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(im).save(p)
        out.append(Path(p))
    return out


# ----------------------------------------------------------------------------- poses


def _cameras_from_source(source: str | os.PathLike, views: _Views, workdir: Path, report: dict, colmap_options=None):
    """Cameras (one per used image, in its pixels) from ``--poses``'s file, folder or ``"colmap"``:
    ``(cameras, used names, sparse points or None, "colmap" | "file")``."""
    from calib import conversions

    names = views.names
    if str(source) == "colmap":
        from calib.colmap import ColmapOptions, estimate_poses

        t0 = time.perf_counter()
        res = estimate_poses(_image_files(views, workdir), workdir / "colmap", colmap_options or ColmapOptions())
        report["pose_estimation"] = {**res.report, "seconds": time.perf_counter() - t0}
        check = res.report.get("check") or {}
        if check and not check.get("passed", True):
            report.setdefault("warnings", []).append("the COLMAP model failed the epipolar check; the calibrated result may be off")
        return res.cameras, res.registered, res.points, "colmap"
    path = Path(source)
    if path.is_dir():
        model = conversions.read_colmap_model(path)
        keep = [n for n in names if n in model.names]
        if not keep:
            raise P2VError("none of the images is registered in this COLMAP model", path)
        return model.cameras[[model.names.index(n) for n in keep]], keep, model.points, "colmap"
    if path.suffix == ".json":
        try:
            cams, cam_names = conversions.read_cameras_json(path)
        except P2VError:
            cams, cam_names = conversions.read_nerf_transforms(path)  # a NeRF transforms.json
        cam_names = [Path(n).name for n in cam_names]
        stems = [Path(c).stem for c in cam_names]
        missing = [n for n in names if n not in cam_names and Path(n).stem not in stems]
        if missing:
            raise P2VError(f"cameras file has no entry for {len(missing)} of {len(names)} image(s), e.g. {missing[0]}", path)
        order = [cam_names.index(n) if n in cam_names else stems.index(Path(n).stem) for n in names]
        return cams[order], list(names), None, "file"
    raise P2VError(f"poses must be calib.Cameras, a cameras/transforms JSON file, a COLMAP model folder, or one of 'colmap', {', '.join(repr(m) for m in pose_methods())}", source)


# ----------------------------------------------------------------------------- reconstruct


def reconstruct(
    images: ImageLike | Iterable[ImageLike],
    poses: Any = None,
    masks: Any = None,
    model: Any = None,
    lsm_model: Any = None,
    *,
    mask_mode: str = "auto",
    names: Sequence[str] | None = None,
    threshold: float = 0.3,
    chunk: int = 16,
    device: str | torch.device = "cpu",
    bf16: bool = True,
    workdir: str | os.PathLike | None = None,
    assess: bool = True,
    shape_options: Any = None,
    colmap_options: Any = None,
) -> Reconstruction:
    """Reconstruct one object from its images, as ``p2v reconstruct`` does.

    Args:
        images: file paths, folders, numpy arrays or PIL images of ONE object (module docstring).
        poses: None (the uncalibrated route, Pix2Vox++); or cameras for the calibrated route
            (LSM-Ctx-Fusion): a :class:`calib.Cameras` ``(V,)`` of the images as given, a
            ``cameras.json`` / ``transforms.json`` path, a COLMAP model folder, ``"colmap"``
            (structure from motion on the images; the uncalibrated route where it fails),
            ``"shape"`` (from the uncalibrated reconstruction's silhouettes) or ``"auto"``
            (COLMAP if it registers ≥ 3 views and passes its check, else ``"shape"``, else
            the uncalibrated result).
        masks: the objects' masks (module docstring); None: made as ``mask_mode`` says
            (``auto``: alpha, else a uniform background; ``grabcut``; ``none``).
        model: the uncalibrated network (a :class:`Model`, module, bundled name or checkpoint;
            default the bundled Pix2Vox++/F); a calibrated one here is taken as ``lsm_model``.
        lsm_model: the calibrated network (default the bundled LSM-Ctx-Fusion).
        names: names of in-memory images (for cameras files and the report).
        threshold: occupancy threshold of the binvox file, the mesh and the self-assessment.
        chunk: views per encoder/decoder batch (bounded memory for many views).
        bf16: bf16 weights and autocast where the device supports them (False: float32).
        workdir: where COLMAP works (``"colmap"``/``"auto"``; ``WORKDIR/colmap``); default a
            temporary folder.
        assess: compare each view's silhouette with the result's projection (``report["self_assessment"]``).
        shape_options, colmap_options: :class:`calib.shape_poses.ShapePoseOptions`,
            :class:`calib.colmap.ColmapOptions`.

    Returns:
        :class:`p2v.reconstruct.Reconstruction`: probabilities, placement, route, cameras, report.

    Raises:
        P2VError: unreadable images or masks, unusable cameras, a bad model.
    """
    from calib.cameras import Cameras
    from p2v.data.folder import MASK_MODES

    if mask_mode not in MASK_MODES:
        raise P2VError(f"mask mode must be one of {', '.join(MASK_MODES)}, got {mask_mode!r}")
    if not 0.0 < threshold < 1.0:
        raise P2VError(f"threshold must be in (0, 1), got {threshold}")
    if chunk < 1:
        raise P2VError(f"chunk must be at least 1, got {chunk}")
    t0 = time.perf_counter()
    mask_dir = masks if _is_path(masks) else None
    loaded, names = load_views(images, names, mask_dir)
    views = _mask_views(loaded, names, mask_mode, load_masks(masks, loaded, names), mask_dir)
    if mask_dir is not None:
        import dataclasses

        from calib.colmap import ColmapOptions

        colmap_options = colmap_options or ColmapOptions()
        if colmap_options.masks_dir is None:  # COLMAP's features inside the same masks
            colmap_options = dataclasses.replace(colmap_options, masks_dir=str(mask_dir))
    models = _Models(model, lsm_model)
    report: dict[str, Any] = {"images": [str(p) if p is not None else n for p, n in zip(views.paths, names)], "route": "uncalibrated"}
    warnings = report.setdefault("warnings", [])
    run = _Run(views, models, report, chunk, device, bf16)
    with _workdir(workdir) as work:
        if poses is None:
            out = run.uncalibrated()
        elif isinstance(poses, str) and poses in pose_methods():
            out = run.from_pose_prior(poses, work, shape_options, colmap_options)
        elif isinstance(poses, Cameras):
            if len(poses) != len(names):
                raise P2VError(f"{len(poses)} cameras for {len(names)} images")
            out = run.calibrated(poses, list(range(len(names))), "file")
        elif _is_path(poses):
            from calib.align import normalize_frame
            from calib.colmap import PoseEstimationError

            try:
                cams, used, points, frame = _cameras_from_source(poses, views, work, report, colmap_options)
            except PoseEstimationError as e:
                warnings.append(f"pose estimation failed ({e}); falling back to the uncalibrated route")
                report.update(route="uncalibrated (fallback)", fallback_reason=str(e))
                out = run.uncalibrated()
            else:
                sim = None
                if frame == "colmap":
                    cams, sim = normalize_frame(cams, points)
                    report["similarity_colmap_to_grid"] = sim.matrix().tolist()
                out = run.calibrated(cams, [i for i, n in enumerate(names) if n in used], frame, sim, points)
        else:
            raise P2VError(f"poses must be None, calib.Cameras, a path, or one of 'colmap', {', '.join(repr(m) for m in pose_methods())}; got {type(poses).__name__}")
    rec, masks_used, cams_used, assessed, shown_info = out
    report["seconds"] = time.perf_counter() - t0
    report["mask"] = shown_info
    if "prior" in rec.info:  # a calibrated model that takes the uncalibrated prior: whether it did
        report["prior"] = rec.info["prior"]
    if "hull_blend" in rec.info:  # averaged with the visual hull (LSMConfig.hull_blend)
        report["hull_blend"] = rec.info["hull_blend"]
    if "hull_clip" in rec.info:  # multiplied with the visual hull (LSMConfig.hull_clip)
        report["hull_clip"] = rec.info["hull_clip"]
    if "silhouette_fill" in rec.info:  # made to explain every silhouette (LSMConfig.silhouette_fill)
        report["silhouette_fill"] = rec.info["silhouette_fill"]
    rec.report, rec.images, rec.names, rec.threshold = report, views.shown, names, threshold
    if rec.colmap_similarity is not None and rec.colmap_points is not None and len(rec.colmap_points):
        _sparse_point_fit(rec)
    if assess:
        try:
            from p2v.reconstruct import assess_reconstruction

            sa = assess_reconstruction(rec.probabilities, rec.placement, masks_used[:, 0], assessed, cams_used, threshold)
            report["self_assessment"] = sa
            warnings.extend(sa["warnings"])
        except Exception as e:  # noqa: BLE001 - an optional extra: a warning, the result stays
            report["self_assessment"] = {"skipped": f"{type(e).__name__}: {e}"}
            warnings.append(f"self-assessment skipped ({type(e).__name__}: {e})")
    return rec


def _sparse_point_fit(rec: Reconstruction) -> None:
    """``report["sparse_points_within_one_voxel"]``: the fraction of COLMAP's points within a voxel of the surface."""
    from scipy.spatial import cKDTree

    from p2v.metrics import sample_surface

    mesh = rec.to_mesh()
    if not len(mesh.vertices):
        return
    grid_pts = rec.colmap_similarity.apply_points(np.asarray(rec.colmap_points))
    surf = sample_surface(np.asarray(mesh.vertices), np.asarray(mesh.faces), 20000)
    d, _ = cKDTree(surf).query(grid_pts)
    rec.report["sparse_points_within_one_voxel"] = float(np.mean(d <= rec.placement.voxel_size))


@dataclass
class _Run:
    """The routes of one :func:`reconstruct` call; each returns ``(reconstruction, masks (V, 1, 224, 224) of
    the V views used, their cameras in those pixels or None, their mask facts, the report's mask info)``."""

    views: _Views
    models: _Models
    report: dict[str, Any]
    chunk: int
    device: Any
    bf16: bool

    def _uncalibrated(self, images: torch.Tensor) -> Reconstruction:
        from p2v.reconstruct import reconstruct_uncalibrated

        m = self.models.get("uncalibrated")
        return reconstruct_uncalibrated(m.inference(self.device, self.bf16), images, chunk=self.chunk, device=self.device, bf16=self.bf16)

    def _calibrated(self, images: torch.Tensor, cams, masks: torch.Tensor, prior: np.ndarray | None = None, gate_prior: bool = True) -> Reconstruction:
        from p2v.reconstruct import reconstruct_calibrated

        m = self.models.get("calibrated")
        self.report["model"] = m.name
        if not getattr(m.config, "prior_input", False):
            prior = None
        return reconstruct_calibrated(m.inference(self.device, self.bf16), images, cams, device=self.device, bf16=self.bf16, masks=masks, prior=prior, gate_prior=gate_prior)

    def uncalibrated(self):
        images, _, _, shown, masks = self.views.prepare()
        return self._uncalibrated(images), masks, None, shown["views"], shown

    def calibrated(self, cams, keep: list[int], frame: str, sim=None, points=None):
        """The calibrated route on the views ``keep`` with ``cams`` (one per kept view, in the original images' pixels)."""
        images, cams_in, _, shown, masks = self.views.prepare(keep, cams)
        rec = self._calibrated(images, cams_in, masks)
        names = self.views.names
        self.report.update(route="calibrated", views_used=[names[i] for i in keep], dropped=[n for i, n in enumerate(names) if i not in keep])
        rec.cameras, rec.colmap_similarity, rec.colmap_points = cams, sim, points
        return rec, masks, cams_in, shown["views"], shown

    def from_pose_prior(self, method: str, work: Path, shape_options=None, colmap_options=None):
        """``poses="shape"|"auto"``: the uncalibrated result, poses for it (:func:`p2v.pose_prior.choose_poses`), the calibrated route where they were found."""
        from p2v import pose_prior

        images, _, info, shown, masks = self.views.prepare()
        uncal = self._uncalibrated(images)
        self.report["uncalibrated_model"] = self.models.get("uncalibrated").name
        files = _image_files(self.views, work) if method == "auto" else [Path(n) for n in self.views.names]
        choice = pose_prior.choose_poses(method, files, self.views.masked, info, uncal, work, shape_options, colmap_options)
        self.report.update(choice.report)
        reason = "; ".join(choice.reasons) if choice.reasons else "poses from the shape prior, as asked"
        if choice.branch == "none":
            self.report.update(route="uncalibrated (fallback)", poses="none", pose_reason=reason, fallback_reason=reason)
            self.report["warnings"].append(f"no poses ({reason}); the uncalibrated route's result is kept")
            return uncal, masks, None, shown["views"], shown
        if choice.sim is not None:
            self.report["similarity_colmap_to_grid"] = choice.sim.matrix().tolist()
        keep = choice.keep
        sel = torch.tensor(keep)
        # The uncalibrated result is a prior only where the cameras are in its canonical frame (not COLMAP alone, not coherence).
        prior = uncal.probabilities if getattr(choice, "frame", "object") == "object" else None
        # Shape-prior poses are that prior aligned to the masks: no gate (LSMFusionNet.forward).
        rec = self._calibrated(images[sel], choice.cameras, masks[sel], prior=prior, gate_prior=choice.branch != "shape")
        names = self.views.names
        self.report.update(route="calibrated", poses=choice.branch, pose_reason=reason, views_used=[names[i] for i in keep], dropped=[n for i, n in enumerate(names) if i not in keep])
        sub = {"views": [info["views"][i] for i in keep]}
        from p2v.data.folder import match_image_sizes

        work = [(self.views.masked[i].shape[1], self.views.masked[i].shape[0]) for i in keep]
        cams = pose_prior.to_image_cameras(choice.cameras, sub, work)  # the working pixels, then the images' own
        rec.cameras = match_image_sizes(cams, [tuple(getattr(self.views.views[i], "original_size", work[k])) for k, i in enumerate(keep)], [names[i] for i in keep], warn=False)
        rec.colmap_similarity, rec.colmap_points = choice.sim, choice.points
        return rec, masks[sel], choice.cameras, [shown["views"][i] for i in keep], shown
