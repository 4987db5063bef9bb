"""Reconstruction metrics of the paper's "Metrics" section: IoU and F-Score@1 %.

IoU (paper Eq. "IoU", FACTS §2)
    Per sample, ``|pred ≥ t ∧ gt| / |pred ≥ t ∨ gt|`` at the thresholds 0.2/0.3/0.4/0.5
    (the paper reports t = 0.3). The paper writes ``pred > t``; the official Pix2Vox code
    uses ``pred ≥ t`` and that is what this module does, so numbers are comparable with the
    published code. A sample whose prediction and ground truth are both empty has IoU 1.0
    (the two agree perfectly); the official code would divide by zero there.

F-Score@1 % (Tatarchenko et al. 2019, as the paper applies it to voxels)
    Marching cubes on the predicted probabilities at the IoU threshold (0.3) and on the
    ground truth at 0.5; 8,192 points sampled uniformly by area on each surface; a point
    counts when its nearest neighbour on the other surface is closer than ``d`` = 1 % of
    the grid side (``0.01·R`` voxels); ``F = 2PR / (P + R)``. Grids are padded by one
    empty voxel first so that shapes touching the border still give closed surfaces.
    Because the two levels differ, a confident (0/1) prediction of exactly the ground truth
    has its surface 0.2 voxel outside the ground truth's and scores a little below 1
    (0.87 on a 12³ box at 32³, where d = 0.32 voxels).

Means (FACTS §2): the official code reports the mean over *samples*; the paper's
per-category tables are means within a category. :class:`MetricAccumulator` reports both,
plus the mean over categories.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

IOU_THRESHOLDS: tuple[float, ...] = (0.2, 0.3, 0.4, 0.5)
"""The thresholds the official code evaluates; the paper reports 0.3."""

PAPER_THRESHOLD = 0.3
FSCORE_POINTS = 8192
FSCORE_FRACTION = 0.01


def _as_tensor(x) -> torch.Tensor:
    return x if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x))


def _as_numpy(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu()
        return (x.float() if x.dtype == torch.bfloat16 else x).numpy()
    return np.asarray(x)


def metric_name(metric: str, threshold: float) -> str:
    """Column name of a thresholded metric, e.g. ``iou@0.3``."""
    return f"{metric}@{threshold:g}"


# --------------------------------------------------------------------------- IoU


def iou(pred_prob: torch.Tensor, gt: torch.Tensor, thresholds: Sequence[float] = IOU_THRESHOLDS) -> torch.Tensor:
    """Per-sample IoU of ``pred_prob ≥ t`` against ``gt`` for every threshold.

    Args:
        pred_prob: occupancy probabilities ``(B, R, R, R)`` (or one ``(R, R, R)`` grid).
        gt: ground truth of the same shape, bool or {0, 1} (values ≥ 0.5 count as occupied).
        thresholds: the ``t`` values (inclusive comparison, as the official code).

    Returns:
        ``(B, T)`` float32 IoU; 1.0 where prediction and ground truth are both empty.
    """
    pred_prob, gt = _as_tensor(pred_prob), _as_tensor(gt)
    if pred_prob.shape != gt.shape:
        raise ValueError(f"iou: prediction {tuple(pred_prob.shape)} and ground truth {tuple(gt.shape)} differ in shape")
    if pred_prob.dim() == 3:
        pred_prob, gt = pred_prob.unsqueeze(0), gt.unsqueeze(0)
    if pred_prob.dim() != 4:
        raise ValueError(f"iou: expected (B, R, R, R) volumes, got {tuple(pred_prob.shape)}")
    g = (gt if gt.dtype == torch.bool else gt >= 0.5).flatten(1)
    p_flat = pred_prob.detach().flatten(1)
    if p_flat.device.type == "cpu":
        return _iou_numpy(p_flat, g.detach(), thresholds)
    return _iou_torch(p_flat, g, thresholds)


def _iou_numpy(p_flat: torch.Tensor, g: torch.Tensor, thresholds: Sequence[float]) -> torch.Tensor:
    """CPU IoU ``(B, T)`` of flat ``(B, N)`` grids. numpy's ``count_nonzero`` on bool arrays is
    ~20x faster than torch's bool sums (a 256³ grid: 0.07 s instead of 1.6 s)."""
    if p_flat.dtype not in (torch.float16, torch.float32, torch.float64):
        p_flat = p_flat.float()  # bfloat16 and integers have no numpy twin
    pn, gn = p_flat.numpy(), g.numpy()
    out = np.ones((pn.shape[0], len(thresholds)))
    for b in range(pn.shape[0]):
        n_gt = np.count_nonzero(gn[b])
        for j, t in enumerate(thresholds):
            above = pn[b] >= t
            inter = np.count_nonzero(above & gn[b])
            union = np.count_nonzero(above) + n_gt - inter
            if union:
                out[b, j] = inter / union
    return torch.from_numpy(out).float()


def _iou_torch(p_flat: torch.Tensor, g: torch.Tensor, thresholds: Sequence[float]) -> torch.Tensor:
    """The same on any device (used for GPU tensors, where it is fast)."""
    out = torch.empty(p_flat.shape[0], len(thresholds), dtype=torch.float64, device=p_flat.device)
    n_gt = g.sum(1, dtype=torch.int64)
    for j, t in enumerate(thresholds):
        above = p_flat >= t
        inter = (above & g).sum(1, dtype=torch.int64)
        union = above.sum(1, dtype=torch.int64) + n_gt - inter
        out[:, j] = torch.where(union > 0, inter.double() / union.clamp_min(1).double(), torch.ones_like(inter, dtype=torch.float64))
    return out.float().cpu()


def upsample_volume(
    prob: torch.Tensor, size: int = 256, mode: str = "trilinear", chunk_size: int = 4, dtype: torch.dtype | None = None
) -> torch.Tensor:
    """Resample probability grids ``(B, r, r, r)`` → ``(B, size, size, size)`` over the same cube.

    The high-resolution protocol of the paper upsamples 64³/128³ predictions to 256³ and
    computes IoU there. ``mode="trilinear"`` interpolates the probabilities with
    ``align_corners=False``, which maps voxel centres exactly as docs/conventions.md places
    them (output centre ``(j+0.5)/size`` of the cube ↔ input index ``(j+0.5)·r/size − 0.5``)
    and replicates the border; thresholding it gives smoother surfaces than repeating voxels.
    ``mode="nearest"`` repeats voxels (``nearest-exact``), i.e. the thresholded volume is
    the low-resolution one, only finer sampled. Works ``chunk_size`` samples at a time so
    that only the output (``B · size³`` values of ``dtype``, default the input's) is held.
    """
    prob = _as_tensor(prob)
    if prob.dim() != 4:
        raise ValueError(f"upsample_volume: expected (B, R, R, R), got {tuple(prob.shape)}")
    if mode not in ("trilinear", "nearest"):
        raise ValueError(f"upsample_volume: mode must be 'trilinear' or 'nearest', got {mode!r}")
    dtype = dtype or (prob.dtype if prob.is_floating_point() else torch.float32)
    b = prob.shape[0]
    out = torch.empty((b, size, size, size), dtype=dtype, device=prob.device)
    for s in range(0, b, max(1, chunk_size)):
        x = prob[s : s + chunk_size].unsqueeze(1).float()
        if mode == "trilinear":
            y = F.interpolate(x, size=(size,) * 3, mode="trilinear", align_corners=False)
        else:
            y = F.interpolate(x, size=(size,) * 3, mode="nearest-exact")
        out[s : s + chunk_size] = y.squeeze(1).to(dtype)
    return out


def iou_upsampled(
    pred_prob: torch.Tensor,
    gt_high: torch.Tensor,
    thresholds: Sequence[float] = IOU_THRESHOLDS,
    mode: str = "trilinear",
    chunk_size: int = 2,
) -> torch.Tensor:
    """IoU of low-resolution predictions ``(B, r, r, r)`` upsampled to the ground truth's ``(B, S, S, S)``.

    Upsamples ``chunk_size`` samples at a time, so memory stays at ``chunk_size · S³``
    floats whatever the batch size. Returns ``(B, T)`` as :func:`iou`.
    """
    pred_prob, gt_high = _as_tensor(pred_prob), _as_tensor(gt_high)
    if pred_prob.dim() != 4 or gt_high.dim() != 4 or pred_prob.shape[0] != gt_high.shape[0]:
        raise ValueError(f"iou_upsampled: expected (B, r, r, r) and (B, S, S, S), got {tuple(pred_prob.shape)}, {tuple(gt_high.shape)}")
    size = gt_high.shape[-1]
    parts = []
    for s in range(0, pred_prob.shape[0], max(1, chunk_size)):
        up = upsample_volume(pred_prob[s : s + chunk_size], size, mode, chunk_size)
        parts.append(iou(up, gt_high[s : s + chunk_size], thresholds))
    return torch.cat(parts, 0)


# --------------------------------------------------------------------------- F-Score


def surface_mesh(volume: np.ndarray, level: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Marching-cubes surface of ``volume[x, y, z]`` at ``level`` in voxel-index units.

    The grid is padded by one voxel of zeros so that the surface closes at the border;
    vertex coordinates are returned in the unpadded index space (voxel centre ``i`` at ``i``).
    Returns ``(vertices (V, 3) float64, faces (F, 3) int)`` or ``None`` when no voxel reaches
    ``level`` (no surface).
    """
    from skimage.measure import marching_cubes

    v = np.asarray(volume, dtype=np.float32)
    if v.ndim != 3:
        raise ValueError(f"surface_mesh: expected an (R, R, R) grid, got {v.shape}")
    if not v.size or float(v.max()) <= level:
        # Every value at or below the level: marching cubes would give at best a degenerate
        # sheet of zero area, i.e. nothing is occupied (IoU uses ≥, but a surface needs a crossing).
        return None
    padded = np.pad(v, 1, mode="constant", constant_values=0.0)
    verts, faces, _, _ = marching_cubes(padded, level=level)
    if not len(faces):
        return None
    return verts.astype(np.float64) - 1.0, faces


def sample_surface(verts: np.ndarray, faces: np.ndarray, n_points: int, seed: int = 0) -> np.ndarray:
    """``n_points`` points ``(N, 3)`` drawn uniformly by area on a triangle mesh (seeded).

    Triangles are chosen with probability proportional to their area, then a point is drawn
    uniformly inside the triangle (the folded barycentric square). Returns an empty
    ``(0, 3)`` array when the mesh has no area.
    """
    tri = verts[faces]  # (F, 3, 3)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    area = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)
    cum = np.cumsum(area)
    if not len(cum) or cum[-1] <= 0:
        return np.zeros((0, 3))
    rng = np.random.default_rng(seed)
    # Sorted needles make searchsorted cache-friendly; the points' order carries no meaning.
    idx = np.searchsorted(cum, np.sort(rng.random(n_points)) * cum[-1], side="right")
    idx = np.minimum(idx, len(cum) - 1)
    uv = rng.random((n_points, 2))
    fold = uv.sum(1) > 1.0
    uv[fold] = 1.0 - uv[fold]
    return tri[idx, 0] + uv[:, :1] * e1[idx] + uv[:, 1:] * e2[idx]


def surface_points(volume: np.ndarray, level: float, n_points: int = FSCORE_POINTS, seed: int = 0) -> np.ndarray:
    """Points sampled on the marching-cubes surface of a grid, voxel-index units, ``(N, 3)`` or ``(0, 3)``."""
    mesh = surface_mesh(volume, level)
    if mesh is None:
        return np.zeros((0, 3))
    return sample_surface(mesh[0], mesh[1], n_points, seed)


def fscore_points(pred_points: np.ndarray, gt_points: np.ndarray, distance: float) -> tuple[float, float, float]:
    """``(F, precision, recall)`` of two point sets at ``distance`` (strict ``<`` as the paper).

    Both empty → (1, 1, 1); exactly one empty → (0, 0, 0).
    """
    from scipy.spatial import cKDTree

    if len(pred_points) == 0 or len(gt_points) == 0:
        v = 1.0 if len(pred_points) == len(gt_points) == 0 else 0.0
        return v, v, v
    # Unbalanced trees with larger leaves build ~2x faster for 8k points and query as fast;
    # distance_upper_bound prunes the search (misses come back as inf).
    opts = dict(leafsize=32, balanced_tree=False, compact_nodes=False)
    d_pred, _ = cKDTree(gt_points, **opts).query(pred_points, k=1, distance_upper_bound=distance)
    d_gt, _ = cKDTree(pred_points, **opts).query(gt_points, k=1, distance_upper_bound=distance)
    p = float(np.mean(d_pred < distance))
    r = float(np.mean(d_gt < distance))
    f = 2 * p * r / (p + r) if p + r > 0 else 0.0
    return f, p, r


def fscore(
    pred_prob,
    gt,
    threshold_fraction: float = FSCORE_FRACTION,
    n_points: int = FSCORE_POINTS,
    level: float = PAPER_THRESHOLD,
    seed: int = 0,
    return_pr: bool = False,
    workers: int = 1,
):
    """F-Score@``threshold_fraction`` of predicted probabilities against a binary ground truth.

    Args:
        pred_prob: ``(R, R, R)`` probabilities, or a batch ``(B, R, R, R)``.
        gt: ground truth of the same shape (occupied where ≥ 0.5).
        threshold_fraction: distance threshold as a fraction of the grid side; the distance
            is ``threshold_fraction · R`` voxels (1 % → 0.32 voxels at 32³).
        n_points: points sampled on each surface (8,192 in the paper).
        level: iso-level for the prediction's marching cubes (the IoU threshold, 0.3);
            the ground truth uses 0.5.
        seed: seed of the area-weighted sampler. Both surfaces are sampled with a generator
            seeded identically, so identical meshes give identical points (F = 1 exactly)
            and a result does not depend on its position in the batch.
        return_pr: also return precision and recall.
        workers: threads for a batch (marching cubes and the KD-tree queries release the
            GIL, so 2 threads give ~2x on 2 cores).

    Returns:
        ``float`` for one grid, ``np.ndarray (B,)`` for a batch; with ``return_pr`` a tuple
        ``(F, P, R)`` of those. A prediction without surface scores 0 unless the ground
        truth is empty too (then 1).
    """
    pred_np, gt_np = _as_numpy(pred_prob), _as_numpy(gt)
    if pred_np.shape != gt_np.shape:
        raise ValueError(f"fscore: prediction {pred_np.shape} and ground truth {gt_np.shape} differ in shape")
    single = pred_np.ndim == 3
    if single:
        pred_np, gt_np = pred_np[None], gt_np[None]
    if pred_np.ndim != 4 or len(set(pred_np.shape[1:])) != 1:
        raise ValueError(f"fscore: expected cubic (R, R, R) or (B, R, R, R) grids, got {pred_np.shape}")
    distance = threshold_fraction * pred_np.shape[-1]

    def one(b: int) -> tuple[float, float, float]:
        g = gt_np[b] if gt_np.dtype == bool else gt_np[b] >= 0.5
        pp = surface_points(pred_np[b], level, n_points, seed)
        gp = surface_points(g.astype(np.float32), 0.5, n_points, seed)
        return fscore_points(pp, gp, distance)

    n = pred_np.shape[0]
    if workers > 1 and n > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(min(workers, n)) as ex:
            res = np.array(list(ex.map(one, range(n))), dtype=np.float64)
    else:
        res = np.array([one(b) for b in range(n)], dtype=np.float64)
    if single:
        return tuple(float(v) for v in res[0]) if return_pr else float(res[0, 0])
    return (res[:, 0], res[:, 1], res[:, 2]) if return_pr else res[:, 0]


# --------------------------------------------------------------------------- accumulation


MetricKey = Hashable
"""A result group: a string (``"pix2vox_a"``) or a tuple such as ``(route, n_views)``."""


def key_to_str(key: MetricKey) -> str:
    """JSON key of a result group: tuples are joined with ``/`` (``("F", 4)`` → ``"F/4"``)."""
    if isinstance(key, tuple):
        return "/".join(str(k) for k in key)
    return str(key)


@dataclass
class _Group:
    taxonomy: list[str] = field(default_factory=list)
    sample_ids: list[str | None] = field(default_factory=list)
    values: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    # Index into `taxonomy` of each value, per metric (a metric may be missing for some samples).
    rows: dict[str, list[int]] = field(default_factory=lambda: defaultdict(list))


class MetricAccumulator:
    """Collects per-sample metrics by group and category; summarises them as JSON-ready dicts.

    A group is any hashable key: the route/model, the number of views, or a tuple of both
    (``("pix2vox_a", 4)``), so the ``eval`` and ``compare`` commands share one class.

    ``summary()`` gives, per group and metric, the mean over samples (what the official
    code reports as the overall number), the mean over categories (each category weighted
    equally), and the mean within every category.
    """

    def __init__(self, taxonomy_names: Mapping[str, str] | None = None):
        self.taxonomy_names = dict(taxonomy_names or {})
        self._groups: dict[MetricKey, _Group] = {}

    def add(
        self,
        taxonomy_ids: Sequence[str],
        metrics: Mapping[str, Sequence[float] | np.ndarray | torch.Tensor],
        key: MetricKey = "all",
        sample_ids: Sequence[str] | None = None,
    ) -> None:
        """Add a batch of samples: ``taxonomy_ids`` (B,) and ``metrics`` name → values ``(B,)``.

        Every call adds new samples: pass all metrics of a sample in the same call. A metric
        absent from a call is missing for those samples (its means skip them). A single
        string for ``taxonomy_ids`` / ``sample_ids`` means one sample.
        """
        if isinstance(taxonomy_ids, str):
            taxonomy_ids = [taxonomy_ids]
        if isinstance(sample_ids, str):
            sample_ids = [sample_ids]
        b = len(taxonomy_ids)
        if sample_ids is not None and len(sample_ids) != b:
            raise ValueError(f"MetricAccumulator.add: {len(sample_ids)} sample ids for {b} samples")
        arrays = {}
        for name, vals in metrics.items():
            a = _as_numpy(vals).astype(np.float64).reshape(-1)
            if a.shape[0] != b:
                raise ValueError(f"MetricAccumulator.add: metric {name!r} has {a.shape[0]} values for {b} samples")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"MetricAccumulator.add: metric {name!r} has non-finite values")
            arrays[name] = a
        g = self._groups.setdefault(key, _Group())
        start = len(g.taxonomy)
        g.taxonomy.extend(str(t) for t in taxonomy_ids)
        g.sample_ids.extend(sample_ids if sample_ids is not None else [None] * b)
        for name, a in arrays.items():
            g.values[name].extend(a.tolist())
            g.rows[name].extend(range(start, start + b))

    def add_iou(
        self,
        taxonomy_ids: Sequence[str],
        ious: torch.Tensor | np.ndarray,
        thresholds: Sequence[float] = IOU_THRESHOLDS,
        key: MetricKey = "all",
        sample_ids: Sequence[str] | None = None,
        extra: Mapping[str, Sequence[float] | np.ndarray | torch.Tensor] | None = None,
    ) -> None:
        """Add the ``(B, T)`` output of :func:`iou` as metrics ``iou@t``, plus ``extra`` (B,) metrics
        of the same samples (e.g. ``{"fscore@1%": f}``)."""
        a = _as_numpy(ious).reshape(len(taxonomy_ids), len(thresholds))
        metrics = {metric_name("iou", t): a[:, j] for j, t in enumerate(thresholds)}
        metrics.update(extra or {})
        self.add(taxonomy_ids, metrics, key, sample_ids)

    def keys(self) -> list[MetricKey]:
        return list(self._groups)

    def __len__(self) -> int:
        return sum(len(g.taxonomy) for g in self._groups.values())

    def _per_category(self, g: _Group, name: str) -> dict[str, tuple[float, int]]:
        tax = np.array(g.taxonomy)[np.asarray(g.rows[name], dtype=np.int64)]
        vals = np.asarray(g.values[name])
        return {t: (float(vals[tax == t].mean()), int((tax == t).sum())) for t in sorted(set(tax.tolist()))}

    def mean(self, metric: str, key: MetricKey = "all", over: str = "samples") -> float:
        """Mean of one metric in one group, ``over="samples"`` or ``"categories"``."""
        g = self._groups[key]
        if not g.values.get(metric):
            raise KeyError(f"no values of metric {metric!r} in group {key_to_str(key)!r}")
        if over == "samples":
            return float(np.mean(g.values[metric]))
        if over == "categories":
            return float(np.mean([m for m, _ in self._per_category(g, metric).values()]))
        raise ValueError(f"over must be 'samples' or 'categories', got {over!r}")

    def summary(self) -> dict:
        """JSON-ready summary::

            {group: {"key": [...] (tuple keys only), "n_samples": N, "n_categories": C,
                     "mean_over_samples": {metric: x}, "mean_over_categories": {metric: x},
                     "per_category": {taxonomy_id: {"name": ..., "n": n, metric: x}}}}
        """
        out: dict = {}
        for key, g in self._groups.items():
            entry: dict = {}
            if isinstance(key, tuple):
                entry["key"] = list(key)
            entry["n_samples"] = len(g.taxonomy)
            entry["n_categories"] = len(set(g.taxonomy))
            entry["mean_over_samples"] = {m: self.mean(m, key, "samples") for m in g.values}
            entry["mean_over_categories"] = {m: self.mean(m, key, "categories") for m in g.values}
            cats: dict[str, dict] = {}
            for t in sorted(set(g.taxonomy)):
                cats[t] = {"name": self.taxonomy_names.get(t, t), "n": g.taxonomy.count(t)}
            for m in g.values:
                for t, (v, _) in self._per_category(g, m).items():
                    cats[t][m] = v
            entry["per_category"] = cats
            out[key_to_str(key)] = entry
        return out

    def records(self) -> list[dict]:
        """One dict per sample: ``{"group", "taxonomy_id", "sample_id", metric: value, ...}``."""
        out = []
        for key, g in self._groups.items():
            rows: list[dict] = [
                {"group": key_to_str(key), "taxonomy_id": t, "sample_id": s} for t, s in zip(g.taxonomy, g.sample_ids)
            ]
            for m, vals in g.values.items():
                for i, v in zip(g.rows[m], vals):
                    rows[i][m] = v
            out.extend(rows)
        return out
