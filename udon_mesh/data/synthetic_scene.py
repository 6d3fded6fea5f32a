"""Procedural furnished room for the built-in ``synthetic-room`` dataset: solids, textures, ray casting, GT mesh.

World frame: z up, metres, floor at z = 0, the room box centred on x = y = 0. Every solid is a convex polytope
{x : n_j . x <= h_j}: an axis-aligned box (6 planes) or a vertical cylinder approximated by a regular prism of
``CYLINDER_SEGMENTS`` sides. Rays are cast against exactly these polytopes (Cyrus-Beck clipping), and
:meth:`Scene.gt_mesh` triangulates exactly the same polytopes, so depth back-projections lie on the mesh up to
float rounding. (A 64-gon deviates from its circle by r (1 - cos(pi / 64)) = 1.2e-3 r, 0.24 mm for r = 0.2 m.)

Shading is view independent: ``albedo(pattern) * (0.75 + 0.25 n.l)`` with one fixed light direction, so the
colour of a surface point is the same in every frame.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
import trimesh

from udon_mesh.data.frame import Intrinsics

CYLINDER_SEGMENTS = 64  # sides of the prism that stands for a cylinder, in the ray caster and the mesh
LIGHT = np.array([0.3, 0.5, 1.0]) / np.linalg.norm([0.3, 0.5, 1.0])  # fixed light direction of the lambert term
PATTERNS = ("plain", "checker", "stripes_u", "stripes_v", "grid")


@dataclass(frozen=True)
class Material:
    """Two-colour procedural texture on a face's (u, v) coordinates in metres (v is height on vertical faces).

    ``pattern``: one of PATTERNS; ``scale``: tile / stripe width in metres. Below ``dado_height`` (v < it) the
    ``dado`` material is used instead (wall panelling).
    """

    base: tuple[float, float, float]
    alt: tuple[float, float, float]
    pattern: str = "plain"
    scale: float = 0.2
    dado_height: float = 0.0
    dado: Material | None = None

    def albedo(self, uv: np.ndarray) -> np.ndarray:
        """[M, 2] face coordinates -> [M, 3] albedo in [0, 1]."""
        s = np.floor(uv / self.scale)  # [M, 2] tile indices
        if self.pattern == "plain":
            alt = np.zeros(len(uv), dtype=bool)
        elif self.pattern == "checker":
            alt = (s[:, 0] + s[:, 1]) % 2 == 1
        elif self.pattern == "stripes_u":
            alt = s[:, 0] % 2 == 1
        elif self.pattern == "stripes_v":
            alt = s[:, 1] % 2 == 1
        elif self.pattern == "grid":
            frac = uv / self.scale - s  # [M, 2] position inside the tile
            alt = (frac < 0.15).any(axis=1)
        else:
            raise ValueError(f"unknown pattern {self.pattern!r}; use one of {PATTERNS}")
        col = np.where(alt[:, None], np.asarray(self.alt), np.asarray(self.base))  # [M, 3]
        if self.dado is not None:
            low = uv[:, 1] < self.dado_height
            col[low] = self.dado.albedo(uv[low])
        return col


@dataclass(frozen=True)
class Solid:
    """A convex polytope {x : normals @ x <= offsets} with a texture; ``kind`` says how faces are parametrised.

    Box faces are ordered -x, +x, -y, +y, -z, +z; cylinder faces are the ``segments`` sides (side j has outward
    normal at angle (j + 1/2) 2 pi / segments), then top, then bottom.
    """

    name: str
    kind: str  # "box" | "cylinder"
    normals: np.ndarray  # [P, 3] outward unit normals
    offsets: np.ndarray  # [P]
    lo: np.ndarray  # [3] bounding box
    hi: np.ndarray  # [3]
    material: Material
    centre: np.ndarray | None = None  # [2] cylinder axis (x, y)
    radius: float = 0.0  # cylinder circumradius (the prism's vertices lie on the circle)

    def uv(self, points: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """[M, 3] points on faces [M] -> [M, 2] texture coordinates (metres from the solid's corner)."""
        rel = points - self.lo  # [M, 3]
        if self.kind == "box":
            return _box_uv(rel, faces // 2)
        d = points[:, :2] - self.centre  # [M, 2]
        side = faces < len(self.normals) - 2
        arc = self.radius * np.mod(np.arctan2(d[:, 1], d[:, 0]), 2 * np.pi)
        return np.where(side[:, None], np.stack([arc, rel[:, 2]], 1), rel[:, :2])

    def triangles(self) -> np.ndarray:
        """[T, 3, 3] outward-wound triangles of the polytope's surface."""
        if self.kind == "box":
            return box_triangles(self.lo, self.hi, inward=False)
        n = len(self.normals) - 2
        ang = 2 * np.pi * np.arange(n) / n
        ring = self.centre + self.radius * np.stack([np.cos(ang), np.sin(ang)], 1)  # [n, 2]
        z0, z1 = self.lo[2], self.hi[2]
        bot = np.column_stack([ring, np.full(n, z0)])
        top = np.column_stack([ring, np.full(n, z1)])
        nxt = np.roll(np.arange(n), -1)
        c_top, c_bot = np.array([*self.centre, z1]), np.array([*self.centre, z0])
        tris = [
            np.stack([bot, bot[nxt], top[nxt]], 1),
            np.stack([bot, top[nxt], top], 1),
            np.stack([np.broadcast_to(c_top, (n, 3)), top, top[nxt]], 1),
            np.stack([np.broadcast_to(c_bot, (n, 3)), bot[nxt], bot], 1),
        ]
        return np.concatenate(tris)


def _box_uv(rel: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Texture coordinates [M, 2] of points ``rel`` [M, 3] (relative to the box corner) on faces normal to ``axis``
    [M]: (x, y) on horizontal faces, (horizontal coordinate, height) on vertical ones."""
    return np.stack([np.where(axis == 0, rel[:, 1], rel[:, 0]), np.where(axis == 2, rel[:, 1], rel[:, 2])], 1)


def box(name: str, lo, hi, material: Material) -> Solid:
    """Axis-aligned box [lo, hi]."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    normals = np.repeat(np.eye(3), 2, axis=0) * np.tile([-1.0, 1.0], 3)[:, None]  # [6, 3]
    offsets = np.stack([-lo, hi], 1).reshape(-1)  # [-lo_x, hi_x, -lo_y, ...]
    return Solid(name, "box", normals, offsets, lo, hi, material)


def cylinder(name: str, centre, radius: float, z0: float, z1: float, material: Material) -> Solid:
    """Vertical cylinder (a regular CYLINDER_SEGMENTS-gon prism inscribed in the circle) from z0 to z1."""
    n = CYLINDER_SEGMENTS
    c = np.asarray(centre, dtype=np.float64)
    ang = 2 * np.pi * (np.arange(n) + 0.5) / n
    sides = np.stack([np.cos(ang), np.sin(ang), np.zeros(n)], 1)  # [n, 3]
    normals = np.concatenate([sides, [[0, 0, 1.0], [0, 0, -1.0]]])
    offsets = np.concatenate([sides[:, :2] @ c + radius * np.cos(np.pi / n), [z1, -z0]])
    lo, hi = np.array([c[0] - radius, c[1] - radius, z0]), np.array([c[0] + radius, c[1] + radius, z1])
    return Solid(name, "cylinder", normals, offsets, lo, hi, material, centre=c, radius=float(radius))


def box_triangles(lo: np.ndarray, hi: np.ndarray, inward: bool) -> np.ndarray:
    """[12, 3, 3] triangles of the box surface, wound outward (or inward for the room), faces -x, +x, ... +z."""
    tris = []
    for axis in range(3):
        a, b = (axis + 1) % 3, (axis + 2) % 3
        for side, value in ((-1, lo[axis]), (1, hi[axis])):
            q = np.zeros((4, 3))
            q[:, axis] = value
            q[:, a] = [lo[a], hi[a], hi[a], lo[a]]
            q[:, b] = [lo[b], lo[b], hi[b], hi[b]]  # counter-clockwise around +axis
            if (side < 0) != inward:
                q = q[::-1]
            tris += [q[[0, 1, 2]], q[[0, 2, 3]]]
    return np.stack(tris)


@dataclass(frozen=True)
class Scene:
    """The room box [lo, hi] (seen from inside) with one material per face, and the furniture solids."""

    lo: np.ndarray  # [3]
    hi: np.ndarray  # [3]
    room_materials: tuple[Material, ...]  # 6: walls -x, +x, -y, +y, floor, ceiling
    solids: tuple[Solid, ...] = field(default=())

    def cast(self, origin: np.ndarray, dirs: np.ndarray, w2c: np.ndarray, intr: Intrinsics):
        """Nearest hit of rays origin + t dirs.

        ``dirs``: [H, W, 3] world directions of the pixels (z component 1 in the camera frame, so t is depth);
        ``w2c``/``intr`` only cull solids to their projected bounding rectangle. Returns t [H, W], the
        primitive id [H, W] (0 = room, k = solids[k - 1]) and the face id [H, W].
        """
        safe = np.where(np.abs(dirs) < 1e-12, 1e-12, dirs)  # [H, W, 3], no division by exactly 0
        t_faces = (np.where(safe > 0, self.hi, self.lo) - origin) / safe  # [H, W, 3] exit distance per axis
        axis = np.argmin(t_faces, axis=-1)
        t = np.take_along_axis(t_faces, axis[..., None], -1)[..., 0]
        face = 2 * axis + (np.take_along_axis(safe, axis[..., None], -1)[..., 0] > 0)
        prim = np.zeros(t.shape, dtype=np.int32)
        inv = 1.0 / safe  # [H, W, 3]
        for k, (solid, rect) in enumerate(zip(self.solids, _screen_rects(self.solids, w2c, intr)), start=1):
            if rect is None:
                continue
            v0, v1, u0, u1 = rect
            inv_sub, t_sub = inv[v0:v1, u0:u1], t[v0:v1, u0:u1]  # views [h, w, 3], [h, w]
            ta, tb = (solid.lo - origin) * inv_sub, (solid.hi - origin) * inv_sub  # slab test of the bounding box
            t_near = np.minimum(ta, tb)
            axis = np.argmax(t_near, axis=-1)
            t_enter = np.take_along_axis(t_near, axis[..., None], -1)[..., 0]
            hit = (t_enter <= np.maximum(ta, tb).min(axis=-1)) & (t_enter > 0) & (t_enter < t_sub)
            rows, cols = np.nonzero(hit)  # [M] each
            if solid.kind == "box":  # the bounding box is the solid: entering along +axis means the lo face
                a = axis[rows, cols]
                f_hit, t_hit = 2 * a + (inv_sub[rows, cols, a] < 0), t_enter[rows, cols]
            else:  # Cyrus-Beck clipping against every plane, for the rays that hit the bounding box
                sub = dirs[v0 + rows, u0 + cols]  # [M, 3]
                denom = sub @ solid.normals.T  # [M, P]
                num = solid.offsets - solid.normals @ origin  # [P]; > 0 where the origin is inside plane j
                with np.errstate(divide="ignore", invalid="ignore"):
                    tp = num / denom  # [M, P]
                t_in = np.where(denom < 0, tp, -np.inf)
                f_hit = np.argmax(t_in, axis=1)
                t_hit = t_in[np.arange(len(sub)), f_hit]
                t_exit = np.where(denom > 0, tp, np.inf).min(axis=1)
                ok = (t_hit <= t_exit) & (t_hit > 0) & ~((denom == 0) & (num < 0)).any(axis=1)
                ok &= t_hit < t_sub[rows, cols]
                rows, cols, f_hit, t_hit = rows[ok], cols[ok], f_hit[ok], t_hit[ok]
            t_sub[rows, cols] = t_hit
            prim[v0 + rows, u0 + cols] = k
            face[v0 + rows, u0 + cols] = f_hit
        return t, prim, face

    def shade(self, points: np.ndarray, prim: np.ndarray, face: np.ndarray) -> np.ndarray:
        """Colour of hit points [M, 3] on (prim [M], face [M]) -> [M, 3] in [0, 1]."""
        rgb = np.zeros_like(points)
        normal = np.zeros_like(points)
        for k in np.unique(prim):
            m = prim == k
            p, f = points[m], face[m]
            if k == 0:
                axis = f // 2
                normal[m] = np.eye(3)[axis] * np.where(f % 2 == 0, 1.0, -1.0)[:, None]  # room normals point in
                uv = _box_uv(p - self.lo, axis)
                col = np.zeros_like(p)
                for j in np.unique(f):
                    sel = f == j
                    col[sel] = self.room_materials[j].albedo(uv[sel])
                rgb[m] = col
            else:
                solid = self.solids[k - 1]
                normal[m] = solid.normals[f]
                rgb[m] = solid.material.albedo(solid.uv(p, f))
        return np.clip(rgb * (0.75 + 0.25 * normal @ LIGHT)[:, None], 0.0, 1.0)

    def render(self, c2w: np.ndarray, intr: Intrinsics, max_depth: float) -> tuple[np.ndarray, np.ndarray]:
        """RGB [H, W, 3] float64 in [0, 1] and depth [H, W] float64 (z distance, 0 beyond ``max_depth``)."""
        u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
        cam = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones(u.shape)], -1)  # [H, W, 3]
        dirs = cam @ c2w[:3, :3].T  # [H, W, 3] world directions, camera z component 1
        origin = c2w[:3, 3]
        t, prim, face = self.cast(origin, dirs, np.linalg.inv(c2w), intr)
        points = origin + t[..., None] * dirs  # [H, W, 3]
        rgb = self.shade(points.reshape(-1, 3), prim.reshape(-1), face.reshape(-1)).reshape(points.shape)
        depth = np.where(t <= max_depth, t, 0.0)
        return rgb, depth

    def gt_mesh(self) -> trimesh.Trimesh:
        """The visible boundary of room + solids as one mesh (room faces wound inwards, solids outwards).

        Where two boxes touch face to face, or a box touches the room boundary, both faces lose the shared
        rectangle; cylinder faces are dropped when another solid or the room boundary covers them completely.
        (The discs under cylinders that stand on other surfaces, a few hundred cm^2, stay in.)
        """
        boxes = [s for s in self.solids if s.kind == "box"]
        tris = []
        for f in range(6):  # room face f is covered by box faces f lying on it
            covers = [b for b in boxes if abs(_face_value(b, f) - _face_value(self, f)) < 1e-9]
            tris.append(_face_minus_covers(self.lo, self.hi, f, covers, inward=True))
        for s in boxes:
            for f in range(6):
                value = _face_value(s, f)
                if abs(value - _face_value(self, f)) < 1e-9:
                    continue  # on a wall, the floor or the ceiling
                covers = [b for b in boxes if b is not s and abs(_face_value(b, f ^ 1) - value) < 1e-9]
                tris.append(_face_minus_covers(s.lo, s.hi, f, covers, inward=False))
        for i, s in enumerate(self.solids):
            if s.kind != "box":
                tris.append(self._uncovered(i))
        tris = np.concatenate(tris)
        mesh = trimesh.Trimesh(tris.reshape(-1, 3), np.arange(len(tris) * 3).reshape(-1, 3), process=False)
        mesh.merge_vertices()
        return mesh

    def _uncovered(self, i: int) -> np.ndarray:
        """Triangles of solid i that no other solid and no room face covers completely."""
        s = self.solids[i]
        tris = s.triangles()  # [T, 3, 3]
        normal = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        outside = tris.mean(axis=1) + 1e-4 * normal  # [T, 3] just in front of each face
        covered = np.zeros(len(tris), dtype=bool)
        for j, o in enumerate(self.solids):
            if j != i:
                inside_v = (tris @ o.normals.T <= o.offsets + 1e-9).all(axis=(1, 2))
                covered |= inside_v & (outside @ o.normals.T <= o.offsets).all(axis=1)
        for bound, out in ((self.lo, outside < self.lo), (self.hi, outside > self.hi)):
            on_plane = (np.abs(tris - bound) < 1e-9).all(axis=1)  # [T, 3] all vertices on a room plane
            covered |= (on_plane & out).any(axis=1)
        return tris[~covered]


def _face_value(s, f: int) -> float:
    """Coordinate of the plane of box face f (faces -x, +x, -y, +y, -z, +z) of a Solid or Scene ``s``."""
    return float((s.hi if f % 2 else s.lo)[f // 2])


def _face_minus_covers(lo: np.ndarray, hi: np.ndarray, f: int, covers: list[Solid], inward: bool) -> np.ndarray:
    """Triangles of face f of box [lo, hi] minus the rectangles where the ``covers`` boxes touch it: the face is
    cut along every cover edge into a grid, and the cells inside a cover are dropped."""
    axis = f // 2
    a, b = (axis + 1) % 3, (axis + 2) % 3
    us = np.unique(np.clip([lo[a], hi[a], *[c.lo[a] for c in covers], *[c.hi[a] for c in covers]], lo[a], hi[a]))
    vs = np.unique(np.clip([lo[b], hi[b], *[c.lo[b] for c in covers], *[c.hi[b] for c in covers]], lo[b], hi[b]))
    cu, cv = np.meshgrid((us[:-1] + us[1:]) / 2, (vs[:-1] + vs[1:]) / 2, indexing="ij")  # cell centres
    free = np.ones(cu.shape, dtype=bool)
    for c in covers:
        free &= ~((cu > c.lo[a]) & (cu < c.hi[a]) & (cv > c.lo[b]) & (cv < c.hi[b]))
    tris = []
    for i, j in zip(*np.nonzero(free)):
        cell_lo, cell_hi = lo.copy(), hi.copy()
        cell_lo[a], cell_hi[a], cell_lo[b], cell_hi[b] = us[i], us[i + 1], vs[j], vs[j + 1]
        tris.append(box_triangles(cell_lo, cell_hi, inward)[2 * f : 2 * f + 2])
    return np.concatenate(tris) if tris else np.zeros((0, 3, 3))


def _screen_rects(solids: tuple[Solid, ...], w2c: np.ndarray, intr: Intrinsics) -> list:
    """Per solid, the pixel rows/columns (v0, v1, u0, u1) = [v0, v1) x [u0, u1) that can see its bounding box
    (all pixels when the box straddles the camera plane), or None when it is behind the camera or off screen."""
    if not solids:
        return []
    lo = np.stack([s.lo for s in solids])[:, None]  # [S, 1, 3]
    hi = np.stack([s.hi for s in solids])[:, None]
    pick = np.stack(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij"), -1).reshape(8, 3)  # [8, 3] corner codes
    corners = np.where(pick == 1, hi, lo)  # [S, 8, 3]
    cam = corners @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):  # rows with z <= 0 are not used below
        u = intr.fx * cam[..., 0] / z + intr.cx
        v = intr.fy * cam[..., 1] / z + intr.cy
        u0 = np.clip(np.floor(u.min(1)), 0, intr.width).astype(int)
        u1 = np.clip(np.ceil(u.max(1)) + 1, 0, intr.width).astype(int)
        v0 = np.clip(np.floor(v.min(1)), 0, intr.height).astype(int)
        v1 = np.clip(np.ceil(v.max(1)) + 1, 0, intr.height).astype(int)
    rects = []
    for k in range(len(solids)):
        if (z[k] <= 0).all():
            rects.append(None)
        elif (z[k] <= 1e-6).any():
            rects.append((0, intr.height, 0, intr.width))
        elif u0[k] >= u1[k] or v0[k] >= v1[k]:
            rects.append(None)
        else:
            rects.append((v0[k], v1[k], u0[k], u1[k]))
    return rects


# ----------------------------------------------------------------------------------------------------------------
# Procedural layout. Furniture is built in a local frame (x along the wall, y away from it, back at y = 0, floor at
# z = 0), turned by a multiple of 90 degrees (exactly, by swapping/negating coordinates) and moved into place.

PALETTE = (
    (0.80, 0.25, 0.20), (0.20, 0.45, 0.75), (0.25, 0.60, 0.30), (0.90, 0.75, 0.20), (0.55, 0.30, 0.65),
    (0.95, 0.55, 0.15), (0.15, 0.65, 0.65), (0.70, 0.70, 0.72), (0.45, 0.30, 0.20), (0.85, 0.45, 0.60),
    (0.35, 0.35, 0.40), (0.60, 0.75, 0.35), (0.30, 0.25, 0.60), (0.75, 0.60, 0.45),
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
    return [("box", (x, y, 0.0), (x + side, y + side, z1), DARK)
            for x in (inset, w - inset - side) for y in (inset, d - inset - side)]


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
        return [("box", (0, 0, 0.42), (s, s, 0.46), m), ("box", (0, 0, 0.46), (s, 0.04, rng.uniform(0.85, 0.95)), m),
                *_legs(s, s, 0.42, 0.04, 0.0)]
    if kind == "bed":
        length, w, m = rng.uniform(1.9, 2.1), rng.uniform(1.2, 1.6), mat()
        return [("box", (0, 0, 0), (0.06, w, 0.95), DARK), ("box", (0.06, 0, 0), (length, w, 0.3), m),
                ("box", (0.08, 0.03, 0.3), (length - 0.03, w - 0.03, 0.52), mat()),
                ("box", (0.12, 0.2, 0.52), (0.5, w - 0.2, 0.64), mat())]
    if kind == "sofa":
        w, d, m = rng.uniform(1.6, 2.2), rng.uniform(0.8, 0.95), mat()
        half = w / 2
        return [("box", (0, 0, 0), (w, 0.2, 0.8), m), ("box", (0, 0.2, 0), (0.15, d, 0.6), m),
                ("box", (w - 0.15, 0.2, 0), (w, d, 0.6), m), ("box", (0.15, 0.2, 0), (w - 0.15, d, 0.42), mat()),
                ("box", (0.15, 0.2, 0.42), (half, 0.35, 0.72), mat()),  # two back cushions
                ("box", (half, 0.2, 0.42), (w - 0.15, 0.35, 0.72), mat())]
    if kind == "shelf":
        w, d, h, t, m = rng.uniform(0.8, 1.4), 0.35, min(rng.uniform(1.6, 2.0), height - 0.3), 0.03, mat()
        parts = [("box", (0, 0, 0), (t, d, h), m), ("box", (w - t, 0, 0), (w, d, h), m),
                 ("box", (t, 0, 0), (w - t, 0.02, h), DARK)]
        levels = 4
        gap = (h - t) / levels
        for i in range(levels + 1):
            z = i * gap
            parts.append(("box", (t, 0.02, z), (w - t, d, z + t), m))
            if i < levels:  # a block of books on every board but the top
                x0 = rng.uniform(t, w / 2)
                x1 = min(w - t, x0 + rng.uniform(0.2, w / 2))
                top = z + t + rng.uniform(0.5, 0.85) * (gap - t)
                block = Material(PALETTE[rng.integers(len(PALETTE))], PALETTE[rng.integers(len(PALETTE))],
                                 "stripes_u", float(rng.uniform(0.06, 0.1)))
                parts.append(("box", (x0, 0.02, z + t), (x1, rng.uniform(0.2, d), top), block))
        return parts
    if kind == "cabinet":
        w, d, h = rng.uniform(0.6, 1.2), rng.uniform(0.4, 0.55), rng.uniform(0.7, 1.0)
        r = rng.uniform(0.05, 0.1)  # a vase on top
        return [("box", (0.04, 0, 0), (w - 0.04, d - 0.05, 0.08), DARK), ("box", (0, 0, 0.08), (w, d, h), mat()),
                ("cyl", (rng.uniform(r, w - r), rng.uniform(r, d - r)), r, h, h + rng.uniform(0.2, 0.35), mat())]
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
    ("bed|sofa", (0.0, 0.42), True), ("shelf", (0.3, 0.7), True), ("sofa|bed", (0.58, 1.0), True),
    ("shelf", (0.6, 1.0), True), ("cabinet", (0.3, 0.7), True), ("cabinet", (0.55, 1.0), True),
    ("cabinet", (0.0, 0.4), True), ("table", (0.05, 0.4), False), ("table", (0.3, 0.7), False),
    ("coffee_table", (0.6, 0.95), False), ("chair", (0.05, 0.4), False), ("chair", (0.3, 0.7), False),
    ("column", (0.35, 0.65), False), ("bin", (0.0, 0.4), False), ("bin", (0.6, 1.0), False),
    ("crates", (0.6, 1.0), False),
)


def furnished_room(seed: int, size: tuple[float, float, float], keep_clear: np.ndarray, clearance: float = 0.35,
                   tries: int = 200) -> Scene:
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
