"""Parametric generators for the 13 ShapeNet categories of the R2N2 benchmark, and 5 held out.

:data:`CATEGORIES` are the 13 R2N2 categories (what ``p2v render`` draws by default and the
models are trained on). :data:`HELDOUT_CATEGORIES` are 5 other ShapeNetCore categories
(bathtub, bed, bottle, guitar, mug) that no default data set contains: render them
(``p2v render --categories heldout``) to measure how a trained model transfers to
categories it never saw. :data:`FAMILIES` (:mod:`p2v.synth.families`) are shape families
that teach geometry rather than categories (``--categories geometry``) and one
out-of-distribution family kept out of training (``--categories ood``); they render like
categories but stay out of :data:`ALL_CATEGORIES` and :data:`SYNSET_NAMES` (the ShapeNet
categories): :data:`KNOWN_CATEGORIES` and :data:`TAXONOMY_NAMES` hold everything.

Each generator draws a random member of its class from primitives (:mod:`p2v.synth.shapes`)
in rough metric units (+Y up, floor at y = 0 for furniture, forward along +Z) and
:func:`make_object` normalises the result like ShapeNet v1 (bounding-box diagonal 1, centred).
Parts are grouped (all four legs, the back slats…); every group gets its own random solid
texture, drawn from a random stream separate from the geometry's.
"""

from __future__ import annotations

import hashlib
import itertools
import math

import numpy as np

from p2v.errors import P2VError
from p2v.synth.families import FAMILIES, FAMILY_GENERATORS, GEOMETRY_FAMILIES, OOD_FAMILIES, VALIDATION_FAMILIES, family_texture
from p2v.synth.shapes import Box, Capsule, Ellipsoid, Frustum, Primitive, ProceduralObject, Torus, frame_from_y, rotation
from p2v.synth.textures import random_texture

# FACTS §1, in the order of the official split file.
CATEGORIES: list[tuple[str, str]] = [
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
# ShapeNetCore categories outside the 13 (ShapeNetCore v1 synset ids), for transfer tests:
# never in a default data set, never in the bundled models' training data.
HELDOUT_CATEGORIES: list[tuple[str, str]] = [
    ("02808440", "bathtub"),
    ("02818832", "bed"),
    ("02876657", "bottle"),
    ("03467517", "guitar"),
    ("03797390", "mug"),
]
ALL_CATEGORIES: list[tuple[str, str]] = CATEGORIES + HELDOUT_CATEGORIES  # the order of every data set's categories
# The official ShapeNet.json's taxonomy names (Pix2Vox), where they differ from the above.
OFFICIAL_NAMES = {"02691156": "aeroplane"}
_ALIASES = {
    "aeroplane": "02691156",
    "plane": "02691156",
    "monitor": "03211117",
    "loudspeaker": "03691459",
    "phone": "04401088",
    "boat": "04530566",
    "vessel": "04530566",
    "bath": "02808440",
    "tub": "02808440",
}
# Keywords of :func:`resolve_categories`: the default 13, the held-out 5, the geometry
# families (training), the out-of-distribution family (evaluation only) and the validation
# family (choices on a validation split only).
CATEGORY_SETS = {
    "all": CATEGORIES,
    "heldout": HELDOUT_CATEGORIES,
    "held-out": HELDOUT_CATEGORIES,
    "geometry": GEOMETRY_FAMILIES,
    "ood": OOD_FAMILIES,
    "validation": VALIDATION_FAMILIES,
}
SYNSET_NAMES = dict(ALL_CATEGORIES)  # the ShapeNet categories only
KNOWN_CATEGORIES: list[tuple[str, str]] = ALL_CATEGORIES + FAMILIES  # every renderable class, in data-set order
TAXONOMY_NAMES = dict(KNOWN_CATEGORIES)


def resolve_category(category: str) -> str:
    """Synset id of a category given by synset id, name or alias (case-insensitive), held-out ones and families included."""
    key = str(category).strip().lower()
    if key in TAXONOMY_NAMES:
        return key
    for sid, name in KNOWN_CATEGORIES:
        if key == name:
            return sid
    if key in _ALIASES:
        return _ALIASES[key]
    known = ", ".join(f"{s} ({n})" for s, n in KNOWN_CATEGORIES)
    raise P2VError(f"unknown category {category!r}; known: {known}")


def resolve_categories(text: str) -> tuple[str, ...]:
    """Synset ids of a comma-separated list of categories and keywords, duplicates dropped.

    ``all`` stands for the 13 R2N2 categories, ``heldout`` (or ``held-out``) for
    :data:`HELDOUT_CATEGORIES`, ``geometry`` for the training shape families, ``ood`` for
    the out-of-distribution family; the rest go through :func:`resolve_category`. The ids
    come in the order given (data sets order them by :data:`KNOWN_CATEGORIES`).
    """
    out: list[str] = []
    for token in str(text).split(","):
        key = token.strip().lower()
        if key in CATEGORY_SETS:
            out.extend(s for s, _ in CATEGORY_SETS[key])
        elif key:
            out.append(resolve_category(token.strip()))
    return tuple(dict.fromkeys(out))


class Parts:
    """Collects primitives with a texture group each."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.items: list[tuple[Primitive, str]] = []

    def u(self, lo: float, hi: float) -> float:
        return float(self.rng.uniform(lo, hi))

    def chance(self, p: float) -> bool:
        return bool(self.rng.random() < p)

    def pick(self, options):
        return options[int(self.rng.integers(len(options)))]

    def add(self, prim: Primitive, group: str) -> Primitive:
        self.items.append((prim, group))
        return prim

    def box(self, c, size, group, R=None, r=0.0) -> Primitive:
        size = np.asarray(size, dtype=np.float64)
        return self.add(Box(np.asarray(c, float), np.eye(3) if R is None else R, size / 2, r), group)

    def cyl(self, a, b, radius, group) -> Primitive:
        return self.cone(a, b, radius, radius, group)

    def cone(self, a, b, ra, rb, group) -> Primitive:
        a, b = np.asarray(a, float), np.asarray(b, float)
        return self.add(Frustum((a + b) / 2, frame_from_y(b - a), np.linalg.norm(b - a) / 2, ra, rb), group)

    def capsule(self, a, b, radius, group) -> Primitive:
        a, b = np.asarray(a, float), np.asarray(b, float)
        return self.add(Capsule((a + b) / 2, frame_from_y(b - a), np.linalg.norm(b - a) / 2, radius), group)

    def ellipsoid(self, c, radii, group, R=None) -> Primitive:
        return self.add(Ellipsoid(np.asarray(c, float), np.eye(3) if R is None else R, np.asarray(radii, float)), group)

    def sphere(self, c, radius, group) -> Primitive:
        return self.ellipsoid(c, [radius] * 3, group)

    def torus(self, c, major, minor, group, R=None) -> Primitive:
        return self.add(Torus(np.asarray(c, float), np.eye(3) if R is None else R, major, minor), group)


# --------------------------------------------------------------------------- furniture


def _legs(P: Parts, corners, top_y: float, style: str, thick: float, group="legs", taper=1.0) -> None:
    for x, z in corners:
        if style == "box":
            P.box([x, top_y / 2, z], [thick, top_y, thick], group)
        elif style == "round":
            P.cyl([x, 0, z], [x, top_y, z], thick / 2, group)
        else:  # tapered
            P.cone([x, 0, z], [x, top_y, z], thick / 2 * taper, thick / 2, group)


def chair(P: Parts) -> None:
    w, d = P.u(0.4, 0.56), P.u(0.4, 0.55)
    sh, st = P.u(0.38, 0.5), P.u(0.03, 0.09)
    seat_r = P.u(0.0, 0.02)
    P.box([0, sh - st / 2, 0], [w, st, d], "seat", r=seat_r)
    legs = P.pick(["four", "four", "pedestal", "sled", "panel"])
    lt = P.u(0.03, 0.06)
    inset = P.u(0.0, 0.04)
    corners = [(sx * (w / 2 - lt / 2 - inset), sz * (d / 2 - lt / 2 - inset)) for sx in (-1, 1) for sz in (-1, 1)]
    if legs == "four":
        style = P.pick(["box", "round", "tapered"])
        _legs(P, corners, sh - st, style, lt, taper=P.u(0.5, 0.9))
        if P.chance(0.5):  # stretchers
            y = P.u(0.08, 0.2)
            for (x0, z0), (x1, z1) in ((corners[0], corners[1]), (corners[2], corners[3]), (corners[0], corners[2]), (corners[1], corners[3])):
                P.cyl([x0, y, z0], [x1, y, z1], lt * 0.3, "legs")
    elif legs == "pedestal":
        P.cyl([0, 0.08, 0], [0, sh - st, 0], P.u(0.02, 0.04), "legs")
        n = int(P.rng.integers(4, 6))
        reach = P.u(0.25, 0.33)
        for k in range(n):
            a = 2 * math.pi * k / n
            P.capsule([0, 0.06, 0], [reach * math.cos(a), 0.03, reach * math.sin(a)], 0.022, "base")
            if P.chance(0.8):
                P.sphere([reach * math.cos(a), 0.025, reach * math.sin(a)], 0.025, "base")
    elif legs == "sled":
        for sx in (-1, 1):
            x = sx * (w / 2 - 0.02)
            P.capsule([x, 0.015, -d / 2], [x, 0.015, d / 2], 0.015, "legs")
            P.capsule([x, 0.015, -d / 2 + 0.03], [x, sh - st, -d / 2 + 0.05], 0.015, "legs")
            P.capsule([x, 0.015, d / 2 - 0.03], [x, sh - st, d / 2 - 0.05], 0.015, "legs")
    else:  # panel sides
        for sx in (-1, 1):
            P.box([sx * (w / 2 - 0.015), (sh - st) / 2, 0], [0.03, sh - st, d * P.u(0.7, 1.0)], "legs")
    # Back.
    bh = P.u(0.3, 0.55)
    tilt = P.u(0.0, 0.3)
    Rb = rotation("x", -tilt)
    back = P.pick(["solid", "slats", "frame", "round", "spindles"])
    bt = P.u(0.025, 0.06)
    base = np.array([0, sh, -d / 2 + bt / 2])
    up = Rb @ np.array([0, 1.0, 0])
    top = base + up * bh
    if back == "solid":
        P.box(base + up * bh / 2, [w, bh, bt], "back", R=Rb, r=P.u(0, 0.012))
    elif back == "round":
        P.ellipsoid(base + up * bh * 0.6, [w / 2, bh * 0.5, bt], "back", R=Rb)
        P.box(base + up * bh * 0.1, [w * 0.3, bh * 0.25, bt * 0.8], "back", R=Rb)
    else:
        for sx in (-1, 1):
            P.box(base + up * bh / 2 + np.array([sx * (w / 2 - 0.02), 0, 0]), [0.04, bh, bt], "back", R=Rb)
        P.box(top - up * 0.04, [w, P.u(0.05, 0.12), bt], "back", R=Rb)
        n = int(P.rng.integers(2, 6))
        for k in range(n):
            x = -w / 2 + 0.04 + (k + 0.5) * (w - 0.08) / n
            if back == "slats":
                P.box(base + up * bh / 2 + np.array([x, 0, 0]), [(w - 0.08) / n * 0.5, bh, bt * 0.7], "slats", R=Rb)
            elif back == "spindles":
                P.cyl(base + np.array([x, 0, 0]), top + np.array([x, 0, 0]) - up * 0.04, 0.01, "slats")
            else:  # frame: horizontal rails
                if k < 3:
                    P.box(base + up * bh * (0.2 + 0.2 * k) + np.array([0, 0, 0]), [w, 0.03, bt * 0.6], "slats", R=Rb)
    if P.chance(0.4):  # arms
        ah = P.u(0.18, 0.28)
        aw = P.u(0.04, 0.07)
        for sx in (-1, 1):
            x = sx * (w / 2 + aw / 2 * P.pick([-1.0, 1.0]))
            P.box([x, sh + ah, 0.0], [aw, 0.035, d * 0.9], "arms", r=0.01)
            P.box([x, sh + ah / 2, d / 2 - 0.06], [0.03, ah, 0.03], "arms")


def table(P: Parts) -> None:
    round_top = P.chance(0.35)
    w = P.u(0.8, 1.8)
    d = w if round_top else P.u(0.5, 1.0)
    h, tt = P.u(0.45, 0.8), P.u(0.025, 0.07)
    if round_top:
        P.cyl([0, h - tt, 0], [0, h, 0], w / 2, "top")
    else:
        P.box([0, h - tt / 2, 0], [w, tt, d], "top", r=P.u(0, 0.01))
    support = P.pick(["legs", "legs", "pedestal", "trestle"])
    if round_top and support == "trestle":
        support = "legs"
    lt = P.u(0.04, 0.09)
    if support == "legs":
        if round_top:
            n = int(P.rng.integers(3, 5))
            rr = w / 2 * P.u(0.55, 0.85)
            corners = [(rr * math.cos(2 * math.pi * k / n + 0.3), rr * math.sin(2 * math.pi * k / n + 0.3)) for k in range(n)]
        else:
            inset = P.u(0.02, 0.12)
            corners = [(sx * (w / 2 - lt / 2 - inset), sz * (d / 2 - lt / 2 - inset)) for sx in (-1, 1) for sz in (-1, 1)]
        _legs(P, corners, h - tt, P.pick(["box", "round", "tapered"]), lt, taper=P.u(0.4, 0.9))
        if not round_top and P.chance(0.5):  # apron
            ah = P.u(0.06, 0.12)
            P.box([0, h - tt - ah / 2, 0], [w - 2 * 0.04, ah, d - 2 * 0.04], "apron")
        if not round_top and P.chance(0.35):  # lower shelf
            P.box([0, P.u(0.1, 0.25), 0], [w * 0.85, 0.025, d * 0.85], "shelf")
    elif support == "pedestal":
        P.cyl([0, 0.03, 0], [0, h - tt, 0], P.u(0.04, 0.1), "legs")
        if P.chance(0.5):
            P.cone([0, 0, 0], [0, 0.06, 0], min(w, d) * P.u(0.25, 0.4), 0.06, "base")
        else:
            for k in range(4):
                a = math.pi / 2 * k + math.pi / 4
                P.box([0.25 * min(w, d) * math.cos(a), 0.025, 0.25 * min(w, d) * math.sin(a)], [0.5 * min(w, d), 0.05, 0.06], "base", R=rotation("y", -a))
    else:  # trestle: two slab ends and a stretcher
        for sx in (-1, 1):
            P.box([sx * (w / 2 - 0.1), (h - tt) / 2, 0], [0.05, h - tt, d * 0.8], "legs")
            P.box([sx * (w / 2 - 0.1), 0.03, 0], [0.1, 0.06, d * 0.9], "legs")
        P.box([0, h * 0.4, 0], [w - 0.2, 0.06, 0.05], "apron")


def sofa(P: Parts) -> None:
    w, d = P.u(1.3, 2.4), P.u(0.75, 1.0)
    sh = P.u(0.35, 0.48)
    base_y = P.u(0.05, 0.15) if P.chance(0.6) else 0.0
    P.box([0, (base_y + sh - 0.1) / 2 + 0.0, 0], [w, sh - 0.1 - base_y, d], "frame", r=0.02) if sh - 0.1 - base_y > 0.05 else None
    bh = P.u(0.3, 0.5)
    bt = P.u(0.12, 0.25)
    P.box([0, sh + bh / 2 - 0.1, -d / 2 + bt / 2], [w, bh + sh - base_y - 0.1, bt], "frame", r=P.u(0.02, 0.05))
    n = int(P.rng.integers(1, 4))
    arm_w = P.u(0.1, 0.25) if P.chance(0.85) else 0.0
    inner = w - 2 * arm_w
    for k in range(n):  # seat cushions
        cw = inner / n
        P.box([-inner / 2 + (k + 0.5) * cw, sh - 0.05, bt / 2], [cw * 0.98, 0.12, d - bt], "cushions", r=0.04)
        if P.chance(0.6):  # back cushions
            P.box([-inner / 2 + (k + 0.5) * cw, sh + bh * 0.4, -d / 2 + bt + 0.06], [cw * 0.96, bh * 0.7, 0.12], "cushions", r=0.05)
    if arm_w > 0:
        ah = P.u(0.12, 0.25)
        for sx in (-1, 1):
            P.box([sx * (w / 2 - arm_w / 2), (base_y + sh + ah) / 2, 0], [arm_w, sh + ah - base_y, d], "arms", r=P.u(0.02, arm_w / 2.2))
    if P.chance(0.25):  # chaise: L-shape extension
        sx = P.pick([-1, 1])
        ext = P.u(0.5, 0.8)
        P.box([sx * (w / 2 - 0.35), sh - 0.1 - (sh - 0.1 - base_y) / 2, d / 2 + ext / 2], [0.7, sh - 0.1 - base_y, ext], "frame", r=0.02)
        P.box([sx * (w / 2 - 0.35), sh - 0.05, d / 2 + ext / 2], [0.68, 0.12, ext], "cushions", r=0.04)
    if base_y > 0:
        for sx in (-1, 1):
            for sz in (-1, 1):
                P.cone([sx * (w / 2 - 0.08), 0, sz * (d / 2 - 0.08)], [sx * (w / 2 - 0.08), base_y, sz * (d / 2 - 0.08)], 0.015, 0.025, "legs")


def bench(P: Parts) -> None:
    w, d = P.u(1.0, 2.0), P.u(0.3, 0.5)
    sh = P.u(0.38, 0.5)
    if P.chance(0.5):
        P.box([0, sh - 0.025, 0], [w, 0.05, d], "seat", r=0.005)
    else:
        n = int(P.rng.integers(3, 7))
        sw = d / n
        for k in range(n):
            P.box([0, sh - 0.02, -d / 2 + (k + 0.5) * sw], [w, 0.04, sw * 0.8], "seat", r=0.005)
    legs = P.pick(["panels", "four", "aframe"])
    if legs == "panels":
        for sx in (-1, 1):
            P.box([sx * (w / 2 - 0.1), (sh - 0.05) / 2, 0], [0.05, sh - 0.05, d * 0.95], "legs")
    elif legs == "four":
        corners = [(sx * (w / 2 - 0.08), sz * (d / 2 - 0.05)) for sx in (-1, 1) for sz in (-1, 1)]
        _legs(P, corners, sh - 0.05, P.pick(["box", "round"]), P.u(0.035, 0.06))
        if P.chance(0.5):
            P.box([0, 0.12, 0], [w - 0.16, 0.03, 0.03], "legs")
    else:
        for sx in (-1, 1):
            x = sx * (w / 2 - 0.12)
            P.capsule([x, 0.02, -d / 2], [x, sh - 0.05, 0], 0.02, "legs")
            P.capsule([x, 0.02, d / 2], [x, sh - 0.05, 0], 0.02, "legs")
    if P.chance(0.5):  # backrest
        bh = P.u(0.25, 0.45)
        tilt = P.u(0.05, 0.3)
        Rb = rotation("x", -tilt)
        up = Rb @ np.array([0, 1.0, 0])
        base = np.array([0, sh, -d / 2 + 0.02])
        for k in range(int(P.rng.integers(2, 5))):
            P.box(base + up * (0.08 + 0.09 * k), [w, 0.06, 0.025], "back", R=Rb)
        for sx in (-1, 1):
            P.box(base + up * bh / 2 + np.array([sx * (w / 2 - 0.1), 0, 0]), [0.05, bh, 0.04], "legs", R=Rb)
        if P.chance(0.5):  # arms
            for sx in (-1, 1):
                P.box([sx * (w / 2 - 0.05), sh + 0.2, 0], [0.05, 0.04, d], "legs")
                P.box([sx * (w / 2 - 0.05), sh + 0.1, d / 2 - 0.04], [0.04, 0.2, 0.04], "legs")


def cabinet(P: Parts) -> None:
    w, h, d = P.u(0.5, 1.6), P.u(0.5, 1.9), P.u(0.35, 0.65)
    lift = P.u(0.05, 0.18) if P.chance(0.5) else 0.0
    P.box([0, lift + h / 2, 0], [w, h, d], "body", r=P.u(0, 0.01))
    if P.chance(0.5):
        P.box([0, lift + h + 0.015, 0.01], [w + 0.04, 0.03, d + 0.03], "top")
    front = d / 2
    layout = P.pick(["doors", "drawers", "mixed"])
    handle = P.pick(["knob", "bar"])

    def add_handle(x, y):
        if handle == "knob":
            P.sphere([x, y, front + 0.03], 0.018, "handles")
        else:
            P.capsule([x, y - 0.05, front + 0.025], [x, y + 0.05, front + 0.025], 0.008, "handles")

    def drawers(y0, y1):
        n = int(P.rng.integers(2, 6))
        hh = (y1 - y0) / n
        for k in range(n):
            yc = y0 + (k + 0.5) * hh
            P.box([0, yc, front + 0.008], [w - 0.04, hh - 0.02, 0.016], "fronts")
            if handle == "knob":
                P.sphere([0, yc, front + 0.03], 0.018, "handles")
            else:
                P.capsule([-0.08, yc, front + 0.025], [0.08, yc, front + 0.025], 0.008, "handles")

    def doors(y0, y1):
        n = 1 if w < 0.7 else 2
        dw = (w - 0.03) / n
        for k in range(n):
            xc = -w / 2 + 0.015 + (k + 0.5) * dw
            P.box([xc, (y0 + y1) / 2, front + 0.008], [dw - 0.015, y1 - y0 - 0.02, 0.016], "fronts")
            add_handle(xc + (dw / 2 - 0.06) * (1 if k == 0 and n == 2 else -1), (y0 + y1) / 2)

    y0, y1 = lift + 0.02, lift + h - 0.02
    if layout == "doors":
        doors(y0, y1)
    elif layout == "drawers":
        drawers(y0, y1)
    else:
        split = y0 + (y1 - y0) * P.u(0.35, 0.7)
        doors(y0, split)
        drawers(split, y1)
    if lift > 0:
        if P.chance(0.5):
            _legs(P, [(sx * (w / 2 - 0.05), sz * (d / 2 - 0.05)) for sx in (-1, 1) for sz in (-1, 1)], lift, "tapered", 0.04, taper=0.6)
        else:
            P.box([0, lift / 2, 0], [w - 0.05, lift, d - 0.05], "legs")


# --------------------------------------------------------------------------- devices


def display(P: Parts) -> None:
    w = P.u(0.5, 0.9)
    h = w * P.u(0.5, 0.8)
    t = P.u(0.02, 0.05)
    yc = P.u(0.3, 0.45) + h / 2
    tilt = P.u(-0.05, 0.2)
    Rs = rotation("x", -tilt)
    P.box([0, yc, 0], [w, h, t], "frame", R=Rs, r=P.u(0.003, 0.015))
    P.box(Rs @ np.array([0, 0, t / 2]) + np.array([0, yc, 0]), [w * 0.94, h * 0.9, 0.006], "screen", R=Rs)
    if P.chance(0.3):  # CRT or thick back
        depth = P.u(0.15, 0.45)
        P.box(Rs @ np.array([0, 0, -t / 2 - depth / 2]) + np.array([0, yc, 0]), [w * 0.75, h * 0.75, depth], "back", R=Rs, r=0.02)
    stand = P.pick(["neck", "neck", "arm", "legs"])
    if stand == "neck":
        P.box([0, (yc - h / 2 + 0.05) / 2 + 0.01, -t], [P.u(0.04, 0.12), yc - h / 2 + 0.05, 0.03], "stand")
        if P.chance(0.5):
            P.box([0, 0.01, 0], [w * P.u(0.3, 0.6), 0.02, P.u(0.15, 0.25)], "stand", r=0.005)
        else:
            P.cyl([0, 0, -t], [0, 0.02, -t], P.u(0.1, 0.15), "stand")
    elif stand == "arm":
        P.capsule([0, 0.02, -0.12], [0, yc, -t - 0.02], 0.02, "stand")
        P.cyl([0, 0, -0.12], [0, 0.02, -0.12], P.u(0.1, 0.14), "stand")
    else:
        for sx in (-1, 1):
            P.capsule([sx * w * 0.35, 0.01, 0.03], [sx * w * 0.3, yc - h / 2 + 0.02, -0.01], 0.012, "stand")
            P.box([sx * w * 0.36, 0.008, 0.0], [0.03, 0.016, 0.12], "stand")


def speaker(P: Parts) -> None:
    kind = P.pick(["bookshelf", "tower", "sub", "cylinder"])
    if kind == "cylinder":
        r, h = P.u(0.06, 0.15), P.u(0.2, 0.6)
        P.cyl([0, 0, 0], [0, h, 0], r, "body")
        P.cyl([0, h, 0], [0, h + 0.01, 0], r * 0.9, "grille")
        for k in range(int(P.rng.integers(1, 3))):
            y = h * (0.3 + 0.4 * k)
            P.torus([0, y, 0], r, 0.008, "trim")
        return
    w, h, d = {"bookshelf": (P.u(0.18, 0.3), P.u(0.28, 0.45), P.u(0.2, 0.3)), "tower": (P.u(0.18, 0.3), P.u(0.8, 1.2), P.u(0.25, 0.35)), "sub": (P.u(0.3, 0.45),) * 2 + (P.u(0.3, 0.45),)}[kind]
    base = P.u(0.03, 0.08) if P.chance(0.4) else 0.0
    P.box([0, base + h / 2, 0], [w, h, d], "body", r=P.u(0.0, 0.02))
    n = 1 if kind == "sub" else int(P.rng.integers(2, 4))
    ys = np.linspace(base + h * 0.78, base + h * 0.25, n) if n > 1 else [base + h / 2]
    for k, y in enumerate(ys):
        r = (w * 0.4 if kind == "sub" else w * (0.18 if k == 0 else 0.38)) * P.u(0.8, 1.0)
        P.cone([0, y, d / 2 - 0.01], [0, y, d / 2 + 0.03], r, r * 0.45, "cones")
        P.torus([0, y, d / 2 + 0.005], r * 1.02, 0.008 + r * 0.05, "trim", R=rotation("x", math.pi / 2))
    if base > 0:
        for sx in (-1, 1):
            for sz in (-1, 1):
                P.cyl([sx * (w / 2 - 0.03), 0, sz * (d / 2 - 0.03)], [sx * (w / 2 - 0.03), base, sz * (d / 2 - 0.03)], 0.015, "feet")
    if kind == "bookshelf" and P.chance(0.3):  # stand
        P.box([0, -0.3, 0], [0.05, 0.6, 0.05], "feet")
        P.box([0, -0.6, 0], [w, 0.02, d], "feet")


def telephone(P: Parts) -> None:
    kind = P.pick(["smartphone", "smartphone", "desk", "cordless"])
    if kind == "smartphone":
        w, h, t = P.u(0.06, 0.085), P.u(0.12, 0.17), P.u(0.007, 0.012)
        P.box([0, 0, 0], [w, h, t], "body", r=t * 0.45)
        P.box([0, 0, t / 2], [w * 0.92, h * 0.88, 0.001], "screen")
        if P.chance(0.7):
            P.cyl([-w * 0.25, h * 0.38, -t / 2], [-w * 0.25, h * 0.38, -t / 2 - 0.0015], P.u(0.005, 0.012), "camera")
        if P.chance(0.5):  # home button
            P.cyl([0, -h * 0.46, t / 2], [0, -h * 0.46, t / 2 + 0.0008], 0.005, "camera")
        return
    if kind == "desk":
        w, d, h = P.u(0.16, 0.24), P.u(0.18, 0.24), P.u(0.05, 0.09)
        P.box([0, h / 2, 0], [w, h, d], "body", r=0.012, R=rotation("x", 0.1))
        # Handset: grip and two ends.
        hy = h + 0.03
        L = w * 0.5
        P.capsule([-L, hy, -d * 0.2], [L, hy, -d * 0.2], 0.018, "handset")
        for sx in (-1, 1):
            P.ellipsoid([sx * L, hy - 0.01, -d * 0.2], [0.03, 0.02, 0.035], "handset")
        keys_y, keys_z = h + 0.004, d * 0.15
        for i in range(3):
            for j in range(4):
                P.box([(i - 1) * 0.025, keys_y, keys_z + (j - 1.5) * 0.02 - 0.01], [0.018, 0.008, 0.014], "keys")
        return
    # cordless / feature phone with keypad
    w, h, t = P.u(0.045, 0.06), P.u(0.12, 0.16), P.u(0.015, 0.025)
    P.box([0, 0, 0], [w, h, t], "body", r=t * 0.3)
    P.box([0, h * 0.2, t / 2], [w * 0.8, h * 0.3, 0.002], "screen")
    for i in range(3):
        for j in range(4):
            P.box([(i - 1) * w * 0.28, -h * 0.1 - j * h * 0.09, t / 2], [w * 0.2, h * 0.06, 0.003], "keys", r=0.001)
    if P.chance(0.6):
        P.capsule([w * 0.3, h / 2, 0], [w * 0.3, h / 2 + P.u(0.02, 0.06), 0], 0.005, "keys")


def lamp(P: Parts) -> None:
    floor = P.chance(0.4)
    height = P.u(1.2, 1.8) if floor else P.u(0.35, 0.7)
    base_r = P.u(0.08, 0.2) if not floor else P.u(0.15, 0.25)
    bt = P.u(0.02, 0.05)
    if P.chance(0.6):
        P.cyl([0, 0, 0], [0, bt, 0], base_r, "base")
    elif P.chance(0.5):
        P.box([0, bt / 2, 0], [base_r * 1.6, bt, base_r * 1.6], "base", r=0.005)
    else:
        P.cone([0, 0, 0], [0, bt * 3, 0], base_r, base_r * 0.3, "base")
    stem = P.pick(["straight", "straight", "bent", "arc"])
    sr = P.u(0.008, 0.02) * (1.5 if floor else 1)
    if stem == "straight":
        top = np.array([0, height, 0])
        P.cyl([0, bt, 0], top, sr, "stem")
        shade_dir = np.array([0, -1.0, 0])
    elif stem == "bent":
        p1 = np.array([0, bt + height * P.u(0.4, 0.6), P.u(-0.1, 0.1)])
        top = np.array([0, height, height * P.u(0.25, 0.45)])
        P.capsule([0, bt, 0], p1, sr, "stem")
        P.capsule(p1, top, sr, "stem")
        P.sphere(p1, sr * 1.8, "stem")
        shade_dir = np.array([0, -1.0, 0.6])
    else:
        pts = [np.array([0, bt, 0])]
        R_arc = height * 0.45
        for k in range(1, 6):
            a = math.pi / 2 * k / 5
            pts.append(np.array([0, bt + R_arc * 1.6 * math.sin(a), R_arc * (1 - math.cos(a))]))
        for a, b in itertools.pairwise(pts):
            P.capsule(a, b, sr, "stem")
        top = pts[-1]
        shade_dir = np.array([0, -1.0, 0.0])
    shade_dir = shade_dir / np.linalg.norm(shade_dir)
    shade = P.pick(["cone", "drum", "globe", "dome"])
    s = (P.u(0.12, 0.22) if floor else P.u(0.08, 0.16))
    if shade == "cone":
        P.cone(top - shade_dir * s * 0.3, top + shade_dir * s, s * 0.4, s, "shade")
    elif shade == "drum":
        P.cyl(top - shade_dir * s * 0.5, top + shade_dir * s * 0.7, s * 0.8, "shade")
    elif shade == "globe":
        P.sphere(top + shade_dir * s * 0.5, s * 0.8, "shade")
    else:
        P.cone(top, top + shade_dir * s * 0.7, s * 0.25, s * 1.1, "shade")
        P.sphere(top + shade_dir * s * 0.5, s * 0.3, "bulb")


# --------------------------------------------------------------------------- vehicles & others


def car(P: Parts) -> None:
    L = P.u(3.6, 5.0)
    W = P.u(1.6, 2.0)
    kind = P.pick(["sedan", "hatch", "suv", "pickup", "sports"])
    wr = P.u(0.3, 0.42) * (1.15 if kind in ("suv", "pickup") else 1)
    clear = wr * P.u(0.6, 0.9)
    body_h = P.u(0.5, 0.75) * (1.2 if kind in ("suv", "pickup") else 0.85 if kind == "sports" else 1)
    P.box([0, clear + body_h / 2, 0], [W, body_h, L], "body", r=P.u(0.08, 0.2))
    cab_h = P.u(0.4, 0.6) * (0.75 if kind == "sports" else 1.0)
    cab_len = {"sedan": 0.45, "hatch": 0.55, "suv": 0.6, "pickup": 0.3, "sports": 0.35}[kind] * L
    cab_z = {"sedan": -0.05, "hatch": -0.12, "suv": -0.1, "pickup": 0.1, "sports": -0.05}[kind] * L
    P.box([0, clear + body_h + cab_h / 2 - 0.05, cab_z], [W * P.u(0.82, 0.95), cab_h + 0.1, cab_len], "cabin", r=P.u(0.08, 0.2))
    if kind != "pickup":  # sloped windscreen / rear window as tilted slabs
        a = P.u(0.4, 0.8)
        P.box([0, clear + body_h + cab_h * 0.3, cab_z + cab_len / 2 + 0.1], [W * 0.85, cab_h * 0.9, 0.1], "cabin", R=rotation("x", a), r=0.04)
    else:  # bed walls
        for sx in (-1, 1):
            P.box([sx * (W / 2 - 0.05), clear + body_h + 0.15, -L * 0.3], [0.1, 0.3, L * 0.35], "body")
    tz = L / 2 - wr * P.u(1.2, 1.8)
    for sx in (-1, 1):
        for sz in (-1, 1):
            c = np.array([sx * (W / 2 - 0.12), wr, sz * tz])
            a, b = c - np.array([0.12, 0, 0]), c + np.array([0.12, 0, 0])
            P.cyl(a, b, wr, "tyres")
            P.cyl(c + np.array([sx * 0.12, 0, 0]), c + np.array([sx * 0.14, 0, 0]), wr * 0.6, "hubs")
    if kind == "sports" and P.chance(0.6):  # spoiler
        P.box([0, clear + body_h + 0.2, -L / 2 + 0.15], [W * 0.9, 0.04, 0.3], "trim")
        for sx in (-1, 1):
            P.box([sx * W * 0.3, clear + body_h + 0.1, -L / 2 + 0.15], [0.05, 0.2, 0.1], "trim")
    for sz in (-1, 1):  # bumpers
        P.box([0, clear + 0.1, sz * (L / 2 + 0.02)], [W * 0.95, 0.15, 0.1], "trim", r=0.04)


def airplane(P: Parts) -> None:
    L = 1.0
    fr = P.u(0.04, 0.08)
    P.ellipsoid([0, 0, 0], [fr, fr * P.u(1.0, 1.3), L / 2], "fuselage")
    if P.chance(0.5):  # longer cylindrical body with a nose and a tail cone
        P.cyl([0, 0, -L * 0.3], [0, 0, L * 0.3], fr, "fuselage")
        P.cone([0, 0, L * 0.3], [0, 0, L * 0.48], fr, fr * 0.25, "fuselage")
    span = P.u(0.7, 1.3)
    chord = P.u(0.1, 0.25)
    sweep = math.radians(P.u(-5, 40))
    dihedral = math.radians(P.u(-4, 8))
    wz = P.u(-0.08, 0.1)
    wy = P.pick([-0.6, 0.0, 0.6]) * fr
    wt = P.u(0.012, 0.025)
    for sx in (-1, 1):
        Rw = rotation("y", sx * sweep) @ rotation("z", sx * dihedral)
        c = np.array([0, wy, wz]) + Rw @ np.array([sx * span / 4, 0, 0])
        P.box(c, [span / 2, wt, chord], "wings", R=Rw, r=wt * 0.45)
    engines = P.pick([0, 2, 2, 4, "rear"])
    if engines == "rear":
        for sx in (-1, 1):
            c = np.array([sx * fr * 1.6, fr * 0.4, -L * 0.3])
            P.cyl(c - [0, 0, 0.08], c + [0, 0, 0.08], fr * 0.5, "engines")
    elif engines:
        pos = [0.3] if engines == 2 else [0.25, 0.6]
        er = P.u(0.025, 0.045)
        for f in pos:
            for sx in (-1, 1):
                Rw = rotation("y", sx * sweep)
                c = np.array([0, wy - er - wt, wz]) + Rw @ np.array([sx * span / 2 * f, 0, 0]) + [0, 0, chord * 0.3]
                P.cone(c - [0, 0, 0.1], c + [0, 0, 0.06], er * 0.75, er, "engines")
                P.box(c + [0, er * 0.7, -0.01], [0.008, er * 0.8, 0.08], "engines")
    # Tail: vertical fin and horizontal stabilisers (conventional or T-tail).
    fin_h = P.u(0.1, 0.2)
    fin_c = P.u(0.1, 0.18)
    fin_sweep = P.u(0.2, 0.7)
    Rf = rotation("x", fin_sweep)
    P.box(np.array([0, fr * 0.5 + fin_h / 2, -L * 0.43]), [wt * 0.8, fin_h, fin_c], "tail", R=Rf, r=0.004)
    tail_y = fr * 0.3 if P.chance(0.7) else fr * 0.5 + fin_h * 0.9
    tail_z = -L * 0.45 if tail_y < fr else -L * 0.45 - fin_h * 0.6 * math.tan(fin_sweep)
    ts = span * P.u(0.25, 0.4)
    for sx in (-1, 1):
        Rt = rotation("y", sx * sweep * 0.8)
        P.box(np.array([0, tail_y, tail_z]) + Rt @ np.array([sx * ts / 4, 0, 0]), [ts / 2, wt * 0.8, chord * 0.6], "tail", R=Rt, r=0.004)


def rifle(P: Parts) -> None:
    # Along +Z (muzzle forward), +Y up.
    rl = P.u(0.2, 0.32)
    rh = P.u(0.05, 0.09)
    P.box([0, 0, 0], [0.04, rh, rl], "receiver", r=0.004)
    bl = P.u(0.35, 0.7)
    br = P.u(0.008, 0.014)
    P.cyl([0, rh * 0.2, rl / 2], [0, rh * 0.2, rl / 2 + bl], br, "barrel")
    if P.chance(0.7):  # handguard
        P.box([0, rh * 0.05, rl / 2 + bl * 0.25], [0.045, rh * 0.8, bl * P.u(0.3, 0.55)], "handguard", r=0.006)
    # Stock
    sl = P.u(0.22, 0.35)
    drop = P.u(0.0, 0.35)
    Rs = rotation("x", -drop)
    P.box(Rs @ np.array([0, 0, -sl / 2]) + np.array([0, -rh * 0.1, -rl / 2]), [0.035, rh * P.u(1.0, 1.6), sl], "stock", R=Rs, r=0.008)
    # Grip and magazine.
    Rg = rotation("x", P.u(0.2, 0.5))
    P.box(np.array([0, -rh / 2 - 0.045, -rl * 0.3]), [0.03, 0.1, 0.04], "grip", R=Rg, r=0.006)
    if P.chance(0.7):
        Rm = rotation("x", P.u(-0.3, 0.05))
        P.box(np.array([0, -rh / 2 - 0.06, rl * 0.15]), [0.025, P.u(0.08, 0.16), 0.05], "magazine", R=Rm, r=0.004)
    if P.chance(0.5):  # scope
        sy = rh / 2 + 0.035
        sz = P.u(-0.02, 0.05)
        P.cyl([0, sy, sz - 0.1], [0, sy, sz + 0.1], 0.017, "scope")
        P.cone([0, sy, sz + 0.1], [0, sy, sz + 0.15], 0.017, 0.025, "scope")
        P.cone([0, sy, sz - 0.1], [0, sy, sz - 0.14], 0.017, 0.022, "scope")
        for dz in (-0.05, 0.05):
            P.box([0, rh / 2 + 0.015, sz + dz], [0.015, 0.03, 0.015], "scope")
    if P.chance(0.3):  # bipod
        z = rl / 2 + bl * 0.4
        for sx in (-1, 1):
            P.capsule([0, rh * 0.1 - 0.02, z], [sx * 0.05, -0.17, z + 0.04], 0.005, "barrel")


def watercraft(P: Parts) -> None:
    kind = P.pick(["sail", "motor", "ship", "canoe"])
    L = 1.0
    beam = P.u(0.12, 0.25) * (0.5 if kind == "canoe" else 1)
    depth = P.u(0.06, 0.12)
    P.ellipsoid([0, 0, 0], [beam / 2, depth, L / 2], "hull")
    if kind != "canoe":
        P.box([0, depth * 0.2, -L * 0.05], [beam * 0.85, depth * 0.4, L * 0.7], "hull", r=0.01)
    if kind == "canoe":
        if P.chance(0.5):
            P.box([0, depth * 0.2, 0], [beam * 0.9, 0.01, 0.04], "deck")
        return
    deck_y = depth * 0.4
    if kind == "sail":
        mh = P.u(0.5, 0.9)
        mz = P.u(0.0, 0.15)
        P.cyl([0, deck_y, mz], [0, deck_y + mh, mz], 0.006, "mast")
        P.cyl([0, deck_y + 0.06, mz], [0, deck_y + 0.06, mz - P.u(0.3, 0.45)], 0.004, "mast")  # boom
        # Main sail: a thin slab leaning back from the mast; jib forward.
        sl = P.u(0.25, 0.4)
        P.box([0, deck_y + 0.06 + mh * 0.45, mz - sl / 2], [0.004, mh * 0.85, sl], "sails", R=rotation("x", 0.0))
        if P.chance(0.7):
            P.box([0, deck_y + mh * 0.35, mz + 0.12], [0.004, mh * 0.6, 0.18], "sails", R=rotation("x", -0.35))
        if P.chance(0.5):
            P.box([0, deck_y + 0.03, -L * 0.25], [beam * 0.5, 0.06, 0.15], "cabin", r=0.01)
    elif kind == "motor":
        P.box([0, deck_y + 0.05, P.u(-0.1, 0.1)], [beam * 0.7, P.u(0.06, 0.12), P.u(0.2, 0.35)], "cabin", r=0.015)
        if P.chance(0.5):
            P.box([0, deck_y + 0.13, 0.0], [beam * 0.6, 0.01, 0.2], "cabin")
        if P.chance(0.6):
            P.box([0, deck_y + 0.02, -L * 0.47], [0.05, 0.1, 0.05], "engine", r=0.01)
    else:  # ship: decks, bridge, funnels
        n = int(P.rng.integers(1, 4))
        y = deck_y
        for k in range(n):
            hgt = P.u(0.04, 0.07)
            P.box([0, y + hgt / 2, -0.05 - 0.03 * k], [beam * (0.8 - 0.1 * k), hgt, L * (0.5 - 0.1 * k)], "cabin")
            y += hgt
        for k in range(int(P.rng.integers(1, 4))):
            z = -0.1 + 0.1 * k - 0.05
            P.cone([0, y, z], [0, y + P.u(0.06, 0.12), z - 0.02], 0.025, 0.02, "funnels")
        if P.chance(0.6):
            P.cyl([0, y, 0.15], [0, y + P.u(0.1, 0.2), 0.15], 0.004, "mast")


# --------------------------------------------------------------------------- held-out categories
# Not among the 13 (HELDOUT_CATEGORIES): same conventions, for transfer to unseen categories.


def _ring(P: Parts, a: float, b: float, n: int, y0: float, heights, thick: float, group: str) -> list[np.ndarray]:
    """``n`` upright staves of thickness ``thick`` along the ellipse ``(a, b)`` (outer semi-axes) in the XZ plane.

    Stave ``k`` spans ``y0`` to ``heights(angle)`` (angle of its middle); a hollow oval wall,
    since there is no CSG. Returns the staves' top midpoints (on the wall's centreline).
    """
    ac, bc = a - thick / 2, b - thick / 2
    tops = []
    for k in range(n):
        t0, t1 = 2 * math.pi * k / n, 2 * math.pi * (k + 1) / n
        p0 = np.array([ac * math.cos(t0), bc * math.sin(t0)])
        p1 = np.array([ac * math.cos(t1), bc * math.sin(t1)])
        mid, seg = (p0 + p1) / 2, p1 - p0
        top = float(heights((t0 + t1) / 2))
        R = rotation("y", -math.atan2(seg[1], seg[0]))
        P.box([mid[0], (y0 + top) / 2, mid[1]], [float(np.linalg.norm(seg)) + thick * 0.6, top - y0, thick], group, R=R)
        tops.append(np.array([mid[0], top, mid[1]]))
    return tops


def bathtub(P: Parts) -> None:
    # Long axis along X, the open top up; floor at y = 0.
    L, W = P.u(1.4, 1.8), P.u(0.65, 0.85)
    kind = P.pick(["built-in", "built-in", "freestanding", "clawfoot"])
    wt = P.u(0.04, 0.08)
    end = P.pick([-1.0, 1.0])  # the end with the tap
    if kind == "built-in":  # rectangular: a floor slab and four walls (a real hollow)
        H, tb = P.u(0.45, 0.6), P.u(0.05, 0.1)
        r = P.u(0.005, 0.02)
        P.box([0, tb / 2, 0], [L, tb, W], "tub", r=r)
        front = "panel" if P.chance(0.5) else "tub"
        for sz in (-1, 1):
            P.box([0, H / 2, sz * (W / 2 - wt / 2)], [L, H, wt], front if sz > 0 else "tub", r=r)
        for sx in (-1, 1):
            P.box([sx * (L / 2 - wt / 2), H / 2, 0], [wt, H, W], "tub", r=r)
        if P.chance(0.6):  # wider rim on top of the walls
            lip, rt = P.u(0.01, 0.04), P.u(0.015, 0.03)
            for sz in (-1, 1):
                P.box([0, H - rt / 2, sz * (W / 2 - wt / 2)], [L + 2 * lip, rt, wt + 2 * lip], "rim", r=0.005)
            for sx in (-1, 1):
                P.box([sx * (L / 2 - wt / 2), H - rt / 2, 0], [wt + 2 * lip, rt, W + 2 * lip], "rim", r=0.005)
        if P.chance(0.5):  # sloped back rest at the far end from the tap
            sl = P.u(0.15, 0.3)
            pb = np.array([-end * (L / 2 - wt - sl), tb])
            pt = np.array([-end * (L / 2 - wt), H - 0.03])
            (dx, dy), (cx, cy) = pt - pb, (pb + pt) / 2
            P.box([cx, cy, 0], [0.04, math.hypot(dx, dy), W - 2 * wt], "tub", R=rotation("z", math.atan2(-dx, dy)))
        top, xe = H, end * (L / 2 - wt / 2)
        P.cyl([xe - end * P.u(0.12, 0.2), tb, 0], [xe - end * 0.15, tb + 0.003, 0], 0.022, "tap")  # drain
    else:  # oval tub of staves over a rounded underside
        a, b = L / 2, W / 2
        H = P.u(0.55, 0.72)
        db = P.u(0.04, 0.08)
        lift = P.u(0.08, 0.18)
        profile = P.pick(["flat", "slipper", "double"])
        if kind == "clawfoot":
            base = P.u(0.08, 0.15)
        else:
            base = P.u(0.0, 0.12)
        yb = base + db

        def heights(t: float) -> float:
            c = math.cos(t)
            if profile == "slipper":
                return H + lift * max(0.0, -end * c) ** 3
            if profile == "double":
                return H + lift * abs(c) ** 3
            return H

        tops = _ring(P, a, b, 28, yb - 0.005, heights, wt, "tub")
        P.ellipsoid([0, yb, 0], [a, db, b], "tub")
        if P.chance(0.6):  # rolled rim
            rr = wt * P.u(0.55, 0.8)
            for p, q in zip(tops, tops[1:] + tops[:1]):
                P.capsule(p, q, rr, "rim")
        if kind == "clawfoot":
            fr = P.u(0.025, 0.04)
            style = P.pick(["ball", "ball", "block"])
            for sx in (-1, 1):
                for sz in (-1, 1):
                    x, z = sx * a * 0.68, sz * b * 0.55
                    yu = yb - db * math.sqrt(max(0.0, 1 - 0.68**2 - 0.55**2)) + 0.02
                    if style == "ball":
                        P.cone([x * 1.08, fr * 0.8, z * 1.08], [x, yu, z], fr * 0.6, fr, "feet")
                        P.sphere([x * 1.08, fr * 0.8, z * 1.08], fr * 0.8, "feet")
                    else:
                        P.box([x, yu / 2, z], [fr * 2, yu, fr * 2.5], "feet", r=0.005)
        elif base > 0:  # plinth
            P.box([0, (base + db * 0.5) / 2, 0], [L * 0.55, base + db * 0.5, W * 0.5], "feet", r=P.u(0.005, 0.03))
        top, xe = H, end * (a - wt / 2)
    if P.chance(0.7):  # tap on the rim of one end: spout and two handles
        sh = P.u(0.08, 0.16)
        P.capsule([xe, top, 0], [xe, top + sh, 0], 0.012, "tap")
        P.capsule([xe, top + sh, 0], [xe - end * P.u(0.08, 0.15), top + sh, 0], 0.012, "tap")
        for sz in (-1, 1):
            P.sphere([xe, top + 0.03, sz * P.u(0.06, 0.09)], 0.02, "tap")


def bed(P: Parts) -> None:
    # Width along X, headboard at -Z, foot at +Z; floor at y = 0.
    W, L = P.u(0.9, 2.0), P.u(1.95, 2.2)
    leg_h = P.u(0.08, 0.3) if P.chance(0.7) else 0.0
    fh = P.u(0.12, 0.3)
    P.box([0, leg_h + fh / 2, 0], [W, fh, L], "frame", r=P.u(0.0, 0.02))
    yf = leg_h + fh
    if leg_h > 0:
        lt = P.u(0.04, 0.09)
        inset = P.u(0.0, 0.08)
        corners = [(sx * (W / 2 - lt / 2 - inset), sz * (L / 2 - lt / 2 - inset)) for sx in (-1, 1) for sz in (-1, 1)]
        if W > 1.4 and P.chance(0.5):  # middle legs of a wide bed
            corners += [(0.0, sz * (L / 2 - lt / 2 - inset)) for sz in (-1, 1)]
        _legs(P, corners, leg_h + fh / 2, P.pick(["box", "round", "tapered"]), lt, taper=P.u(0.5, 0.9))
    # Mattress, sunk a little into the frame, bedding and pillows.
    mi, mt = P.u(0.0, 0.04), P.u(0.15, 0.3)
    sink = fh * P.u(0.0, 0.5)
    ym = yf - sink + mt
    P.box([0, ym - mt / 2, 0], [W - 2 * mi, mt, L - 2 * mi], "mattress", r=P.u(0.02, 0.06))
    if P.chance(0.6):  # duvet over the foot end, hanging over the sides
        bt, lb = P.u(0.03, 0.06), (L - 2 * mi) * P.u(0.55, 0.8)
        drop = mt * P.u(0.4, 0.8) + bt
        P.box([0, ym + bt - drop / 2, L / 2 - mi - lb / 2 + 0.02], [W - 2 * mi + 0.04, drop, lb + 0.04], "bedding", r=bt * 0.45)
    n = 1 if W < 1.3 or P.chance(0.2) else 2
    ph, pd = P.u(0.08, 0.16), P.u(0.32, 0.5)
    pw = (W - 2 * mi) / n * P.u(0.75, 0.9)
    for k in range(n):
        x = -(W - 2 * mi) / 2 + (k + 0.5) * (W - 2 * mi) / n
        P.box([x, ym + ph / 2 - 0.02, -L / 2 + mi + pd / 2 + 0.05], [pw, ph, pd], "pillows", r=ph * 0.45)

    def board(z: float, top: float, style: str, t: float) -> None:
        if style == "panel":
            P.box([0, top / 2, z], [W + 0.04, top, t], "boards", r=P.u(0.0, t * 0.45))
        elif style == "arched":
            arch = min(P.u(0.08, 0.25), top * 0.4)
            P.box([0, (top - arch) / 2, z], [W + 0.04, top - arch, t], "boards", r=0.005)
            P.ellipsoid([0, top - arch, z], [W / 2 + 0.02, arch, t / 2], "boards")
        else:  # posts, rails and slats
            pt = max(t, 0.05)
            for sx in (-1, 1):
                P.box([sx * (W / 2 + pt / 2), (top + 0.05) / 2, z], [pt, top + 0.05, pt], "boards", r=0.005)
            rh = P.u(0.04, 0.08)
            P.box([0, top - rh / 2, z], [W, rh, t * 0.8], "boards")
            lo = max(yf - 0.05, 0.05)
            P.box([0, lo + rh / 2, z], [W, rh, t * 0.8], "boards")
            k = int(P.rng.integers(3, 9))
            for i in range(k):
                P.box([-W / 2 + (i + 0.5) * W / k, (lo + top) / 2, z], [W / k * 0.4, top - lo, t * 0.5], "slats")

    ht = P.u(0.03, 0.09)
    board(-L / 2 - ht / 2, ym + P.u(0.25, 0.8), P.pick(["panel", "panel", "arched", "slats"]), ht)
    if P.chance(0.45):  # footboard
        board(L / 2 + ht / 2, max(ym + P.u(-0.05, 0.3), yf + 0.1), P.pick(["panel", "arched", "slats"]), ht)
    if P.chance(0.12):  # four-poster
        ph = P.u(1.8, 2.2)
        pr = P.u(0.02, 0.04)
        for sx in (-1, 1):
            for sz in (-1, 1):
                P.cyl([sx * (W / 2 + pr), 0, sz * (L / 2 + pr)], [sx * (W / 2 + pr), ph, sz * (L / 2 + pr)], pr, "posts")
        if P.chance(0.6):  # canopy frame
            for sx in (-1, 1):
                P.box([sx * (W / 2 + pr), ph - 0.02, 0], [0.04, 0.04, L + 4 * pr], "posts")
            for sz in (-1, 1):
                P.box([0, ph - 0.02, sz * (L / 2 + pr)], [W + 4 * pr, 0.04, 0.04], "posts")


def bottle(P: Parts) -> None:
    H = P.u(0.18, 0.34)
    kind = P.pick(["round", "round", "square", "flask"])
    rb = H * P.u(0.11, 0.19)
    hb = H * P.u(0.45, 0.7)
    rn = max(rb * P.u(0.22, 0.4), 0.009)
    # Body: half extents (hx, hz) of its top, where the shoulder starts.
    if kind == "round":
        hx = hz = rb
        if P.chance(0.5):  # bevelled foot
            bev = P.u(0.005, 0.015)
            P.cone([0, 0, 0], [0, bev, 0], rb * P.u(0.85, 0.95), rb, "body")
            P.cyl([0, bev, 0], [0, hb, 0], rb, "body")
        else:
            P.cyl([0, 0, 0], [0, hb, 0], rb, "body")
    else:
        hx, hz = (rb, rb * P.u(0.6, 1.0)) if kind == "square" else (rb * 1.25, rb * P.u(0.45, 0.6))
        P.box([0, hb / 2, 0], [2 * hx, hb, 2 * hz], "body", r=min(hx, hz) * (P.u(0.05, 0.3) if kind == "square" else 0.9))
    sh = H * P.u(0.08, 0.2)
    if P.chance(0.5):
        P.cone([0, hb, 0], [0, hb + sh, 0], min(hx, hz), rn, "body")
        y0 = hb + sh * 0.9
    else:
        P.ellipsoid([0, hb, 0], [hx, sh, hz], "body")
        y0 = hb + sh * 0.7
    yt = max(H, hb + sh + 0.02)
    P.cone([0, y0, 0], [0, yt, 0], rn, rn * P.u(0.8, 1.0), "body")  # neck
    if P.chance(0.6):  # lip
        P.torus([0, yt - 0.004, 0], rn * 0.95, P.u(0.0025, 0.005), "body")
    closure = P.pick(["cap", "cap", "cork", "none"])
    if closure == "cap":
        cl = P.u(0.012, 0.03)
        P.cyl([0, yt - cl * 0.4, 0], [0, yt + cl * 0.6, 0], rn * P.u(1.08, 1.25), "cap")
    elif closure == "cork":
        P.cyl([0, yt - 0.01, 0], [0, yt + P.u(0.005, 0.02), 0], rn * 0.8, "cap")
    if P.chance(0.6):  # label
        y1 = hb * P.u(0.1, 0.35)
        y2 = hb * P.u(0.6, 0.9)
        if kind == "round":
            P.cyl([0, y1, 0], [0, y2, 0], rb * 1.006, "label")
        else:
            P.box([0, (y1 + y2) / 2, hz + 0.001], [2 * hx * 0.8, y2 - y1, 0.002], "label")


def guitar(P: Parts) -> None:
    # Upright: the neck along +Y, body at the bottom (y = 0), the soundboard facing +Z.
    kind = P.pick(["acoustic", "acoustic", "classical", "electric"])
    electric = kind == "electric"
    L = P.u(0.95, 1.1) if not electric else P.u(0.95, 1.05)
    rl = P.u(0.16, 0.2) if not electric else P.u(0.14, 0.17)  # lower bout radius
    ru = rl * P.u(0.72, 0.85)  # upper bout
    yl = rl
    yu = yl + (rl + ru) * P.u(0.55, 0.68)
    bl = yu + ru  # body length
    d = P.u(0.08, 0.12) if not electric else P.u(0.035, 0.05)
    if electric:  # flat slab, asymmetric double cutaway
        off = P.u(-0.03, 0.03)
        for y, r, x in ((yl, rl, 0.0), (yu, ru, off)):
            P.cyl([x, y, -d / 2], [x, y, d / 2], r, "body")
        for sx in (-1, 1):  # horns
            c = [sx * ru * 0.62 + off, yu + ru * P.u(0.55, 0.9), 0]
            P.ellipsoid(c, [ru * 0.3, ru * 0.75, d / 2], "body", R=rotation("z", -sx * 0.25))
    else:
        for y, r in ((yl, rl), (yu, ru)):
            if P.chance(0.75):
                P.cyl([0, y, -d / 2], [0, y, d / 2], r, "body")
            else:  # rounded edges
                P.ellipsoid([0, y, 0], [r, r * P.u(1.0, 1.08), d / 2], "body")
                P.cyl([0, y, -d * 0.3], [0, y, d * 0.3], r * 0.97, "body")
    top = d / 2
    # Neck, fretboard, head and tuning pegs.
    nw, nt = (P.u(0.05, 0.06) if kind == "classical" else P.u(0.042, 0.052)), P.u(0.02, 0.028)
    hl = P.u(0.14, 0.2)
    y0, y1 = bl - P.u(0.04, 0.08), L - hl
    zn = top - nt * 0.2
    P.box([0, (y0 + y1) / 2, zn], [nw, y1 - y0, nt], "neck", r=0.004)
    fb0 = yu + ru * 0.25 if not electric else bl - 0.02
    P.box([0, (fb0 + y1) / 2, max(top, zn + nt / 2) + 0.003], [nw * 0.98, y1 - fb0, 0.006], "fretboard")
    a = P.u(0.12, 0.3) if not electric else P.u(0.0, 0.1)
    Rh = rotation("x", -a)
    base = np.array([0, y1 - 0.005, zn])
    hw = nw * P.u(1.35, 1.8) if not electric else nw * P.u(1.1, 1.4)
    P.box(base + Rh @ np.array([0, hl / 2, 0]), [hw, hl, P.u(0.014, 0.02)], "head", R=Rh, r=0.004)
    sides = [(sx, j / 3) for sx in (-1, 1) for j in range(3)] if not electric else [(P.pick([-1, 1]), j / 6) for j in range(6)]
    for sx, f in sides:
        p = base + Rh @ np.array([sx * hw / 2, hl * (0.2 + 0.75 * f), 0])
        P.cyl(p - [sx * 0.005, 0, 0], p + [sx * 0.018, 0, 0], 0.0035, "pegs")
        P.ellipsoid(p + [sx * 0.024, 0, 0], [0.008, 0.011, 0.004], "pegs", R=Rh)
    # Soundboard details.
    if electric:
        for k in range(int(P.rng.integers(1, 4))):
            P.box([0, yl + rl * (0.25 + 0.35 * k), top + 0.004], [0.075, 0.022, 0.008], "pickups", r=0.002)
        P.box([0, yl - rl * 0.1, top + 0.004], [0.08, 0.03, 0.008], "bridge", r=0.002)
        for k in range(int(P.rng.integers(2, 5))):
            P.cyl([rl * 0.55, yl - rl * 0.25 + 0.045 * k, top], [rl * 0.55, yl - rl * 0.25 + 0.045 * k, top + 0.014], 0.009, "pickups")
    else:
        hole = ru * P.u(0.28, 0.38)
        P.cyl([0, yu - ru * 0.3, top - 0.001], [0, yu - ru * 0.3, top + 0.0015], hole, "soundhole")
        if P.chance(0.5):  # rosette
            P.torus([0, yu - ru * 0.3, top], hole * 1.15, 0.004, "bridge", R=rotation("x", math.pi / 2))
        P.box([0, yl + rl * 0.05, top + 0.004], [rl * P.u(0.6, 0.85), P.u(0.025, 0.04), 0.01], "bridge", r=0.003)


def mug(P: Parts) -> None:
    r, h = P.u(0.035, 0.05), P.u(0.07, 0.12)
    shape = P.pick(["straight", "straight", "tapered", "conical", "bellied"])
    r_bot = r
    if shape == "tapered":  # narrow foot
        r_bot = r * P.u(0.7, 0.88)
    elif shape == "conical":  # wide foot
        r_bot = r * P.u(1.1, 1.25)
    if shape == "bellied":
        P.cyl([0, 0, 0], [0, h, 0], r * 0.88, "body")
        P.ellipsoid([0, h * 0.45, 0], [r, h * 0.38, r], "body")
        r_bot = r_top = r * 0.88
    else:
        P.cone([0, 0, 0], [0, h, 0], r_bot, r, "body")
        r_top = r
    if P.chance(0.4):  # foot ring
        P.cyl([0, 0, 0], [0, P.u(0.004, 0.01), 0], r_bot * 1.03, "body")
    if P.chance(0.5):  # rounded rim
        rim = P.u(0.002, 0.004)
        P.torus([0, h, 0], r_top - rim, rim, "body")
    if P.chance(0.8):  # the inside seen from above, as a disc (no CSG)
        P.cyl([0, h - 0.002, 0], [0, h + 0.0008, 0], r_top - P.u(0.003, 0.006), "inside")
    # Handle on +X: the body's smallest radius over its height range, so it always enters the body.
    yc = h * P.u(0.45, 0.6)
    hh = min(h * P.u(0.25, 0.35), h * 0.95 - yc, yc - h * 0.08)
    if shape == "bellied":
        ra = r * 0.88
    else:
        ra = r_bot + (r - r_bot) * (yc - hh if r > r_bot else yc + hh) / h
    t = P.u(0.005, 0.009)
    out = P.u(0.018, 0.035)
    style = P.pick(["ring", "ear", "ear", "square"])
    if style == "ring":
        out = min(out, 2 * hh - 2 * t)
        P.torus([ra + out - hh, yc, 0], hh, t, "handle", R=rotation("x", math.pi / 2))
    elif style == "ear":  # half ellipse of capsules
        angles = np.linspace(-math.pi / 2, math.pi / 2, 7)
        pts = [np.array([ra - t + (out + t) * math.cos(th), yc + hh * math.sin(th), 0.0]) for th in angles]
        for p, q in itertools.pairwise(pts):
            P.capsule(p, q, t, "handle")
    else:  # squared: two arms and a grip, the grip maybe slanted
        xb = ra + out * P.u(0.6, 1.0)
        P.capsule([ra - t, yc + hh, 0], [ra + out, yc + hh, 0], t, "handle")
        P.capsule([ra + out, yc + hh, 0], [xb, yc - hh, 0], t, "handle")
        P.capsule([xb, yc - hh, 0], [ra - t, yc - hh, 0], t, "handle")


GENERATORS = {
    "02691156": airplane,
    "02828884": bench,
    "02933112": cabinet,
    "02958343": car,
    "03001627": chair,
    "03211117": display,
    "03636649": lamp,
    "03691459": speaker,
    "04090263": rifle,
    "04256520": sofa,
    "04379243": table,
    "04401088": telephone,
    "04530566": watercraft,
    # held out
    "02808440": bathtub,
    "02818832": bed,
    "02876657": bottle,
    "03467517": guitar,
    "03797390": mug,
}


def _rng(*key) -> np.random.Generator:
    digest = hashlib.sha256(":".join(str(k) for k in key).encode()).digest()
    return np.random.default_rng(np.frombuffer(digest[:16], dtype=np.uint32).tolist())


def make_object(category: str, seed: int) -> ProceduralObject:
    """A random member of ``category`` (synset id or name), fully determined by ``seed``.

    Returns a :class:`ProceduralObject` normalised like ShapeNet v1: +Y up, centred,
    bounding-box diagonal 1. Shape families (:data:`FAMILIES`) draw their textures with
    :func:`p2v.synth.families.family_texture`.
    """
    synset = resolve_category(category)
    if synset in FAMILY_GENERATORS:
        P = Parts(_rng("geometry", synset, int(seed)))
        FAMILY_GENERATORS[synset](P)
        trng = _rng("texture", synset, int(seed))
        textures: dict[str, object] = {}
        for _, g in P.items:
            if g not in textures:
                textures[g] = family_texture(synset, trng)
        return ProceduralObject(synset, int(seed), [p for p, _ in P.items], [textures[g] for _, g in P.items])
    P = Parts(_rng("geometry", synset, int(seed)))
    GENERATORS[synset](P)
    trng = _rng("texture", synset, int(seed))
    groups: dict[str, object] = {}
    for _, g in P.items:
        if g not in groups:
            groups[g] = random_texture(trng)
    return ProceduralObject(synset, int(seed), [p for p, _ in P.items], [groups[g] for _, g in P.items])
