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

from dataclasses import dataclass, field

import numpy as np

from udon_common.lazy import lazy
from udon_mesh.data.frame import Intrinsics

trimesh = lazy("trimesh")  # only for the ground-truth mesh: rendering a frame needs none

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
