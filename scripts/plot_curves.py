"""Learning curves: validation IoU against samples seen, one line per run across its legs.

Reads each run's ``log.csv`` (the trainer writes every leg there: a fresh start, a resume, a
run started with ``--init`` from another's weights, which inherits that run's rows), or
the ``curve`` kept in a checkpoint's metadata (bundled weights carry theirs). Draws one
panel per run with markers coloured by leg, and the category-mean floor when given.

    python scripts/plot_curves.py runs/f32-s1 runs/lsm-mctx --floor 0.47 --out docs/images/curves.png \
        --json docs/results/curves.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path


def load_curve(source: Path) -> tuple[list[dict], list[dict]]:
    """(rows, legs) of a run folder (log.csv + last.json) or a checkpoint stem (its metadata)."""
    from p2v.train import read_curve

    if source.is_dir():
        rows = read_curve(source / "log.csv")
        legs = []
        if (source / "last.json").is_file():
            legs = json.loads((source / "last.json").read_text()).get("legs", [])
        return rows, legs
    meta_path = source.with_suffix(".json")
    meta = json.loads(meta_path.read_text())
    return list(meta.get("curve", [])), list(meta.get("legs", []))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="run folders (log.csv) or checkpoint stems (NAME for NAME.json)")
    ap.add_argument("--labels", nargs="*", help="one label per run (default: the folder names)")
    ap.add_argument("--floor", type=float, nargs="*", default=[], help="category-mean floor per run (IoU@0.3), drawn dashed")
    ap.add_argument("--out", required=True, help="PNG")
    ap.add_argument("--json", help="also write the curves as JSON")
    args = ap.parse_args(argv)

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from p2v.io import atomic_path, write_json

    runs = [Path(r) for r in args.runs]
    labels = args.labels or [r.name for r in runs]
    fig = Figure(figsize=(5.2 * len(runs), 3.8), dpi=130)
    FigureCanvasAgg(fig)
    out_json = {}
    for i, (run, label) in enumerate(zip(runs, labels)):
        rows, legs = load_curve(run)
        pts = [r for r in rows if isinstance(r.get("val_iou"), float) and math.isfinite(r["val_iou"])]
        ax = fig.add_subplot(1, len(runs), i + 1)
        for leg in sorted({int(r["leg"]) for r in pts}):
            sel = [r for r in pts if int(r["leg"]) == leg]
            machine = next((g.get("machine", "") for g in legs if int(g.get("leg", -1)) == leg), "")
            ax.plot([r["samples_seen"] / 1000 for r in sel], [r["val_iou"] for r in sel], marker="o", markersize=3, linewidth=1.2,
                    label=f"leg {leg}" + (f" ({machine})" if machine else ""))
        if i < len(args.floor):
            ax.axhline(args.floor[i], color="gray", linestyle="--", linewidth=1, label=f"category-mean floor {args.floor[i]:.3f}")
        ax.set_xlabel("samples seen (thousands)")
        ax.set_ylabel("validation IoU@0.3")
        ax.set_title(label)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
        out_json[label] = {"legs": legs, "points": [{k: r.get(k) for k in ("leg", "samples_seen", "stage", "val_iou", "lr", "seconds")} for r in pts]}
    fig.tight_layout()
    with atomic_path(args.out) as tmp:
        fig.savefig(tmp)
    if args.json:
        write_json(args.json, out_json)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
