"""Contact sheet of procedural objects: one row per category, a few objects × views each."""

from __future__ import annotations

import os

import numpy as np

from p2v.synth.categories import TAXONOMY_NAMES
from p2v.synth.raycast import random_light, render_view
from p2v.synth.views import sample_r2n2_metadata

BACKGROUND = (240, 240, 240)


def contact_sheet(rows: list[tuple[str, list[np.ndarray]]], tile: int, label_width: int = 110) -> np.ndarray:
    """Compose labelled rows of RGBA tiles over a grey background → ``(H, W, 3) uint8``."""
    from PIL import Image, ImageDraw

    n_cols = max(len(imgs) for _, imgs in rows)
    sheet = Image.new("RGB", (label_width + n_cols * tile, len(rows) * tile), BACKGROUND)
    draw = ImageDraw.Draw(sheet)
    for r, (label, imgs) in enumerate(rows):
        draw.text((6, r * tile + tile // 2 - 6), label, fill=(0, 0, 0))
        for c, img in enumerate(imgs):
            im = Image.fromarray(img, "RGBA")
            if im.size != (tile, tile):
                im = im.resize((tile, tile), Image.Resampling.LANCZOS)
            bg = Image.new("RGBA", im.size, BACKGROUND + (255,))
            sheet.paste(Image.alpha_composite(bg, im).convert("RGB"), (label_width + c * tile, r * tile))
        draw.line([(0, (r + 1) * tile - 1), (sheet.width, (r + 1) * tile - 1)], fill=(200, 200, 200))
    return np.asarray(sheet)


def render_preview(path: str | os.PathLike, synsets: list[str], object_seeds: dict[str, list[int]], views: int = 3, size: int = 137, seed: int = 0) -> None:
    """Write ``path`` (PNG): for every synset, ``views`` R2N2-style views of each listed object."""
    from PIL import Image

    from p2v.io import atomic_path
    from p2v.synth.categories import make_object
    from calib.cameras import r2n2_camera

    rows = []
    rng = np.random.default_rng(seed)
    for sid in synsets:
        imgs = []
        for obj_seed in object_seeds[sid]:
            obj = make_object(sid, obj_seed)
            for az, el, ip, ratio, _ in sample_r2n2_metadata(rng, views):
                K, R, t = r2n2_camera(az, el, ip, ratio, size)
                imgs.append(render_view(obj, K, R, t, size, size, random_light(rng, R), supersample=2))
        rows.append((f"{sid}\n{TAXONOMY_NAMES[sid]}", imgs))
    sheet = contact_sheet(rows, size)
    with atomic_path(path) as tmp:
        Image.fromarray(sheet).save(tmp)
