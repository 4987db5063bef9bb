"""Result figures and tables: IoU against the number of views (the paper's multi-view figure)
and Markdown tables.

Figures are drawn with matplotlib's object API on an Agg canvas (no pyplot, no global
backend switch, no display) and written atomically; the format follows the extension
(.png, .pdf, .svg).
"""

from __future__ import annotations

import math
import numbers
import os
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path

from p2v.io import atomic_path

_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*", "<", ">")


def plot_iou_vs_views(
    results: Mapping[str, Mapping[int, float]],
    path: str | os.PathLike,
    title: str = "",
    ylabel: str = "IoU",
    dpi: int = 150,
    dashed: Collection[str] = (),
) -> Path:
    """One line per route/model: ``results = {label: {n_views: value}}``.

    The x axis is the number of views on a log2 scale (like the paper's figure) with ticks
    at exactly the view counts present; markers on the measured points, a grid, a legend.
    Labels in ``dashed`` are drawn dashed (reference lines: the visual hull, a floor).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import FixedLocator, NullLocator

    path = Path(path)
    fig = Figure(figsize=(6.4, 4.2), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    views: set[int] = set()
    for k, (label, series) in enumerate(results.items()):
        pts = sorted((int(n), float(v)) for n, v in series.items() if v is not None and math.isfinite(float(v)))
        if not pts:
            continue
        views.update(n for n, _ in pts)
        style = "--" if label in dashed else "-"
        ax.plot([n for n, _ in pts], [v for _, v in pts], style, marker=_MARKERS[k % len(_MARKERS)], linewidth=1.6, markersize=5, label=str(label))
    if any(n <= 0 for n in views):
        raise ValueError(f"plot_iou_vs_views: view counts must be positive, got {sorted(views)}")
    ax.set_xscale("log", base=2)
    ticks = sorted(views)
    if ticks:
        ax.xaxis.set_major_locator(FixedLocator(ticks))
        ax.set_xticklabels([str(t) for t in ticks])
        ax.xaxis.set_minor_locator(NullLocator())
        lo, hi = ticks[0], ticks[-1]
        ax.set_xlim(lo / 2**0.25, hi * 2**0.25)
    ax.set_xlabel("number of views")
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.grid(True, which="major", alpha=0.35)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", frameon=True)
    fig.tight_layout()
    fmt = path.suffix.lower().lstrip(".") or "png"
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=fmt)
    return path


def _cell(v, floatfmt: str) -> str:
    if v is None or isinstance(v, bool):
        return "–" if v is None else str(v)
    if isinstance(v, numbers.Real) and not isinstance(v, numbers.Integral):  # also numpy floats
        return format(float(v), floatfmt) if math.isfinite(float(v)) else "–"
    if hasattr(v, "item") and getattr(v, "ndim", 1) == 0:  # 0-d numpy / torch values
        return _cell(v.item(), floatfmt)
    return str(v).replace("|", "\\|")


def markdown_table(
    rows: Sequence[Sequence | Mapping], headers: Sequence[str], floatfmt: str = ".3f", align: Sequence[str] | None = None
) -> str:
    """A GitHub Markdown table. ``rows`` are sequences (in ``headers`` order) or dicts keyed by header.

    Floats use ``floatfmt``; ``None``/NaN print as "–". ``align`` per column: "l", "r" or
    "c" (default: the first column left, the others right).
    """
    headers = [str(h) for h in headers]
    align = list(align) if align is not None else ["l"] + ["r"] * (len(headers) - 1)
    if len(align) != len(headers):
        raise ValueError(f"markdown_table: {len(align)} alignments for {len(headers)} columns")
    body = []
    for r in rows:
        vals = [r.get(h) for h in headers] if isinstance(r, Mapping) else list(r)
        if len(vals) != len(headers):
            raise ValueError(f"markdown_table: row {vals!r} has {len(vals)} cells for {len(headers)} columns")
        body.append([_cell(v, floatfmt) for v in vals])
    rule = {"l": ":---", "r": "---:", "c": ":---:"}
    lines = ["| " + " | ".join(headers) + " |", "| " + " | ".join(rule[a] for a in align) + " |"]
    lines += ["| " + " | ".join(cells) + " |" for cells in body]
    return "\n".join(lines) + "\n"
