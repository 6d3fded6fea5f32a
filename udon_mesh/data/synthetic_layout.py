"""The furnished room's procedural layout: walls, floor and furniture of the built-in ``synthetic-room`` as the
solids of :mod:`udon_mesh.data.synthetic_scene`, drawn from a seed.

Furniture is built in a local frame (x along the wall, y away from it, back at y = 0, floor at z = 0), turned by a
multiple of 90 degrees (exactly, by swapping/negating coordinates) and moved into place.
"""

from __future__ import annotations

import functools

import numpy as np

from udon_mesh.data.synthetic_scene import Material, Scene, Solid, box, cylinder

PALETTE = (
    (0.80, 0.25, 0.20),
    (0.20, 0.45, 0.75),
    (0.25, 0.60, 0.30),
    (0.90, 0.75, 0.20),
    (0.55, 0.30, 0.65),
    (0.95, 0.55, 0.15),
    (0.15, 0.65, 0.65),
    (0.70, 0.70, 0.72),
    (0.45, 0.30, 0.20),
    (0.85, 0.45, 0.60),
    (0.35, 0.35, 0.40),
    (0.60, 0.75, 0.35),
    (0.30, 0.25, 0.60),
    (0.75, 0.60, 0.45),
)
DARK = Material((0.15, 0.13, 0.12), (0.15, 0.13, 0.12))  # legs and frames


def _random_material(rng: np.random.Generator) -> Material:
    base = np.asarray(PALETTE[rng.integers(len(PALETTE))])
    toward = 1.0 if base.mean() < 0.55 else 0.0  # the second colour is lighter for dark bases, darker for light
    alt = base + rng.uniform(0.35, 0.5) * (toward - base)
    pattern = ("checker", "stripes_u", "stripes_v", "grid")[rng.integers(4)]
    return Material(tuple(base), tuple(alt), pattern, float(rng.uniform(0.08, 0.2)))


def _room_materials(rng: np.random.Generator) -> tuple[Material, ...]:
    hues = rng.permutation(len(PALETTE))[:5]
    walls = []
    for k in range(4):
        base = 0.55 * np.asarray(PALETTE[hues[k]]) + 0.45  # pastel wall colour
        dado = Material(tuple(0.8 * np.asarray(PALETTE[hues[4]])), (0.9, 0.88, 0.82), "stripes_v", 0.15)
        pattern, scale = (("stripes_u", 0.3), ("grid", 0.5))[k % 2]
        walls.append(Material(tuple(base), tuple(0.75 * base), pattern, scale, float(rng.uniform(0.8, 1.0)), dado))
    floor = Material((0.76, 0.62, 0.45), (0.45, 0.32, 0.22), "checker", 0.5)
    ceiling = Material((0.93, 0.93, 0.9), (0.7, 0.7, 0.72), "grid", 0.6)
    return (*walls, floor, ceiling)


def _legs(w: float, d: float, z1: float, side: float = 0.05, inset: float = 0.04) -> list:
    return [
        ("box", (x, y, 0.0), (x + side, y + side, z1), DARK)
        for x in (inset, w - inset - side)
        for y in (inset, d - inset - side)
    ]


def _table(rng, w, d, h) -> list:
    parts = [("box", (0.0, 0.0, h - 0.04), (w, d, h), _random_material(rng)), *_legs(w, d, h - 0.04)]
    r = rng.uniform(0.06, 0.12)  # a bowl on the table
    c = (rng.uniform(r, w - r), rng.uniform(r, d - r))
    return parts + [("cyl", c, r, h, h + rng.uniform(0.06, 0.15), _random_material(rng))]


def _furniture(kind: str, rng: np.random.Generator, height: float) -> list:
    """Parts of one piece of furniture in its local frame: ("box", lo, hi, mat) | ("cyl", (x, y), r, z0, z1, mat)."""
    mat = functools.partial(_random_material, rng)
    if kind == "table":
        return _table(rng, rng.uniform(0.8, 1.3), rng.uniform(0.6, 0.8), rng.uniform(0.72, 0.76))
    if kind == "coffee_table":
        return _table(rng, rng.uniform(0.8, 1.1), rng.uniform(0.45, 0.6), rng.uniform(0.4, 0.45))
    if kind == "chair":
        s, m = 0.44, mat()
        return [
            ("box", (0, 0, 0.42), (s, s, 0.46), m),
            ("box", (0, 0, 0.46), (s, 0.04, rng.uniform(0.85, 0.95)), m),
            *_legs(s, s, 0.42, 0.04, 0.0),
        ]
    if kind == "bed":
        length, w, m = rng.uniform(1.9, 2.1), rng.uniform(1.2, 1.6), mat()
        return [
            ("box", (0, 0, 0), (0.06, w, 0.95), DARK),
            ("box", (0.06, 0, 0), (length, w, 0.3), m),
            ("box", (0.08, 0.03, 0.3), (length - 0.03, w - 0.03, 0.52), mat()),
            ("box", (0.12, 0.2, 0.52), (0.5, w - 0.2, 0.64), mat()),
        ]
    if kind == "sofa":
        w, d, m = rng.uniform(1.6, 2.2), rng.uniform(0.8, 0.95), mat()
        half = w / 2
        return [
            ("box", (0, 0, 0), (w, 0.2, 0.8), m),
            ("box", (0, 0.2, 0), (0.15, d, 0.6), m),
            ("box", (w - 0.15, 0.2, 0), (w, d, 0.6), m),
            ("box", (0.15, 0.2, 0), (w - 0.15, d, 0.42), mat()),
            ("box", (0.15, 0.2, 0.42), (half, 0.35, 0.72), mat()),  # two back cushions
            ("box", (half, 0.2, 0.42), (w - 0.15, 0.35, 0.72), mat()),
        ]
    if kind == "shelf":
        w, d, h, t, m = rng.uniform(0.8, 1.4), 0.35, min(rng.uniform(1.6, 2.0), height - 0.3), 0.03, mat()
        parts = [
            ("box", (0, 0, 0), (t, d, h), m),
            ("box", (w - t, 0, 0), (w, d, h), m),
            ("box", (t, 0, 0), (w - t, 0.02, h), DARK),
        ]
        levels = 4
        gap = (h - t) / levels
        for i in range(levels + 1):
            z = i * gap
            parts.append(("box", (t, 0.02, z), (w - t, d, z + t), m))
            if i < levels:  # a block of books on every board but the top
                x0 = rng.uniform(t, w / 2)
                x1 = min(w - t, x0 + rng.uniform(0.2, w / 2))
                top = z + t + rng.uniform(0.5, 0.85) * (gap - t)
                block = Material(
                    PALETTE[rng.integers(len(PALETTE))],
                    PALETTE[rng.integers(len(PALETTE))],
                    "stripes_u",
                    float(rng.uniform(0.06, 0.1)),
                )
                parts.append(("box", (x0, 0.02, z + t), (x1, rng.uniform(0.2, d), top), block))
        return parts
    if kind == "cabinet":
        w, d, h = rng.uniform(0.6, 1.2), rng.uniform(0.4, 0.55), rng.uniform(0.7, 1.0)
        r = rng.uniform(0.05, 0.1)  # a vase on top
        return [
            ("box", (0.04, 0, 0), (w - 0.04, d - 0.05, 0.08), DARK),
            ("box", (0, 0, 0.08), (w, d, h), mat()),
            ("cyl", (rng.uniform(r, w - r), rng.uniform(r, d - r)), r, h, h + rng.uniform(0.2, 0.35), mat()),
        ]
    if kind == "column":
        r = rng.uniform(0.12, 0.2)
        return [("cyl", (r, r), r, 0.0, height, mat())]
    if kind == "bin":
        r = rng.uniform(0.12, 0.2)
        return [("cyl", (r, r), r, 0.0, rng.uniform(0.3, 0.6), mat())]
    if kind == "crates":
        a, h = rng.uniform(0.4, 0.6), rng.uniform(0.3, 0.5)
        b = rng.uniform(0.5, 0.8) * a
        return [("box", (0, 0, 0), (a, a, h), mat()), ("box", (0.05, 0.05, h), (0.05 + b, 0.05 + b, h + b), mat())]
    raise ValueError(f"unknown furniture kind {kind!r}")


def _rotate(k: int, x: float, y: float) -> tuple[float, float]:
    """(x, y) turned by k * 90 degrees counter-clockwise, exactly."""
    return ((x, y), (-y, x), (-x, -y), (y, -x))[k % 4]


def _place(parts: list, k: int, offset: np.ndarray, name: str, lo: np.ndarray, hi: np.ndarray) -> list[Solid]:
    """Turn local ``parts`` by k * 90 degrees, shift by ``offset`` [2]; coordinates within 1e-9 of a wall snap to it."""

    def snap(v: float, axis: int) -> float:
        return lo[axis] if abs(v - lo[axis]) < 1e-9 else hi[axis] if abs(v - hi[axis]) < 1e-9 else v

    solids = []
    for j, p in enumerate(parts):
        if p[0] == "box":
            (x0, y0), (x1, y1) = _rotate(k, p[1][0], p[1][1]), _rotate(k, p[2][0], p[2][1])
            blo = [snap(min(x0, x1) + offset[0], 0), snap(min(y0, y1) + offset[1], 1), p[1][2]]
            bhi = [snap(max(x0, x1) + offset[0], 0), snap(max(y0, y1) + offset[1], 1), p[2][2]]
            solids.append(box(f"{name}/{j}", blo, bhi, p[3]))
        else:
            cx, cy = _rotate(k, *p[1])
            solids.append(cylinder(f"{name}/{j}", (cx + offset[0], cy + offset[1]), p[2], p[3], p[4], p[5]))
    return solids


# (kind, x-fraction range of its centre, against a wall?) in placement order; zone A ~ 0.2, B ~ 0.5, C ~ 0.8
LAYOUT = (
    ("bed|sofa", (0.0, 0.42), True),
    ("shelf", (0.3, 0.7), True),
    ("sofa|bed", (0.58, 1.0), True),
    ("shelf", (0.6, 1.0), True),
    ("cabinet", (0.3, 0.7), True),
    ("cabinet", (0.55, 1.0), True),
    ("cabinet", (0.0, 0.4), True),
    ("table", (0.05, 0.4), False),
    ("table", (0.3, 0.7), False),
    ("coffee_table", (0.6, 0.95), False),
    ("chair", (0.05, 0.4), False),
    ("chair", (0.3, 0.7), False),
    ("column", (0.35, 0.65), False),
    ("bin", (0.0, 0.4), False),
    ("bin", (0.6, 1.0), False),
    ("crates", (0.6, 1.0), False),
)


def furnished_room(
    seed: int, size: tuple[float, float, float], keep_clear: np.ndarray, clearance: float = 0.35, tries: int = 200
) -> Scene:
    """A seeded room of ``size`` (x, y, z metres) furnished after LAYOUT, every footprint at least ``clearance``
    (in x, y) from the points ``keep_clear`` [K, 3] (the camera path, which nobody walks through furniture on);
    furniture that finds no place in ``tries`` is left out."""
    rng = np.random.default_rng(seed)
    length, width, height = size
    lo, hi = np.array([-length / 2, -width / 2, 0.0]), np.array([length / 2, width / 2, height])
    room_materials = _room_materials(rng)
    a_first, a_second = ("bed", "sofa") if rng.integers(2) == 0 else ("sofa", "bed")
    footprints: list[tuple[np.ndarray, np.ndarray]] = []  # xy boxes of placed furniture
    solids: list[Solid] = []
    for n, (kind, (f0, f1), at_wall) in enumerate(LAYOUT):
        kind = {"bed|sofa": a_first, "sofa|bed": a_second}.get(kind, kind)
        for _ in range(tries):
            parts = _furniture(kind, rng, height)
            k = int(rng.integers(4))  # at a wall: which wall (0: -y, 1: +x, 2: +y, 3: -x); else the heading
            placed = _place(parts, k, np.zeros(2), kind, lo, hi)
            plo = np.min([s.lo for s in placed], axis=0)
            phi = np.max([s.hi for s in placed], axis=0)
            ext = phi[:2] - plo[:2]
            centre = np.array([lo[0] + length * rng.uniform(f0, f1), rng.uniform(lo[1], hi[1])])
            corner = np.clip(centre - ext / 2, lo[:2], hi[:2] - ext)  # footprint lower corner, inside the room
            if at_wall:  # back against wall k: walls -y / +y fix the y corner, walls +x / -x the x corner
                axis = 1 - k % 2
                corner[axis] = lo[axis] if k in (0, 3) else hi[axis] - ext[axis]
            offset = corner - plo[:2]
            flo, fhi = plo[:2] + offset, phi[:2] + offset
            if (fhi - flo > hi[:2] - lo[:2]).any() or phi[2] > hi[2] + 1e-9:
                continue
            if any((flo < o_hi + 0.08).all() and (o_lo < fhi + 0.08).all() for o_lo, o_hi in footprints):
                continue
            gap = np.linalg.norm(np.maximum(np.maximum(flo - keep_clear[:, :2], keep_clear[:, :2] - fhi), 0), axis=1)
            if gap.min() < clearance:
                continue
            footprints.append((flo, fhi))
            solids += _place(parts, k, offset, f"{kind}{n}", lo, hi)
            break
    return Scene(lo, hi, room_materials, tuple(solids))
