"""Cull a ground-truth mesh to the part a trajectory could observe, before scoring (as Co-SLAM evaluates).

Method (``mode="frustum+occlusion"``):

1. Large faces are bisected until every edge is at most ``max_edge`` metres (``trimesh.remesh.subdivide_to_size``)
   so that culling is fine-grained on big walls; vertex colours are interpolated onto the new vertices.
2. For every ``stride``-th pose, each vertex is projected with the pinhole ``intrinsics`` (OpenCV axes). It is
   *in the frustum* when ``near < z < max_depth`` and its projection falls on the image (pixel centres at
   integer coordinates, so ``-0.5 <= u < W - 0.5``).
3. With occlusion, an in-frustum vertex is *observed* only when ``z <= depth[v, u] + eps`` at its nearest pixel.
   ``depth`` is the frame's depth map (``depth_fn(i)``, where a missing measurement, 0, observes nothing) or,
   when ``depth_fn`` is None, a z-buffer of the input mesh itself rendered from that pose by
   :func:`render_depth` (double-sided, exact perspective depth, triangles clipped at the near plane).
4. A face is kept when at least one of its three vertices is observed in at least one frame (the Co-SLAM
   convention, ``obs1 | obs2 | obs3``); unreferenced vertices are dropped.

``mode="frustum"`` skips step 3; ``mode="none"`` returns the input mesh unchanged.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal, get_args

import numpy as np
import trimesh

from udon_mesh.data.frame import Intrinsics
from udon_mesh.errors import ConfigError, DataError

CullMode = Literal["frustum+occlusion", "frustum", "none"]
NEAR_M = 0.01  # near plane of the frustum and of the z-buffer, metres (Co-SLAM renders with znear=0.01)


def _to_camera_rows(coords: np.ndarray, c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World coordinates as rows [3, N] -> camera x, y, z [N] each, OpenCV axes of camera-to-world ``c2w``.

    Written per axis: several times faster than an [N, 3] @ [3, 3] matmul."""
    r, t = c2w[:3, :3], c2w[:3, 3]
    d = [coords[k] - t[k] for k in range(3)]  # X - t, per axis
    x, y, z = (r[0, k] * d[0] + r[1, k] * d[1] + r[2, k] * d[2] for k in range(3))  # R^T (X - t)
    return x, y, z


def _clip_near(tri: np.ndarray, near: float) -> np.ndarray:
    """Clip camera-space triangles [T, 3, 3] against the plane z = near; returns [T', 3, 3] with z >= near."""
    inside = tri[:, :, 2] >= near  # [T, 3]
    n_in = inside.sum(axis=1)  # [T]
    out = [tri[n_in == 3]]
    rows = np.arange(3)

    def cut(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Point of segment a -> b [K, 3] on the near plane (a inside, b outside)."""
        t = (near - a[:, 2]) / (b[:, 2] - a[:, 2])  # [K]
        return a + t[:, None] * (b - a)

    one = tri[n_in == 1]  # one vertex in front: a smaller triangle
    if len(one):
        k = np.argmax(inside[n_in == 1], axis=1)  # [K] the inside vertex
        order = (k[:, None] + rows) % 3  # [K, 3] rolled so that it comes first
        a, b, c = (one[np.arange(len(one)), order[:, i]] for i in range(3))
        out.append(np.stack([a, cut(a, b), cut(a, c)], axis=1))
    two = tri[n_in == 2]  # two vertices in front: a quad, split into two triangles
    if len(two):
        k = np.argmin(inside[n_in == 2], axis=1)  # [K] the outside vertex
        order = (k[:, None] + rows) % 3  # [K, 3] rolled so that it comes first
        c, a, b = (two[np.arange(len(two)), order[:, i]] for i in range(3))
        a2, b2 = cut(a, c), cut(b, c)
        out.append(np.stack([a, b, b2], axis=1))
        out.append(np.stack([a, b2, a2], axis=1))
    return np.concatenate(out, axis=0)


def render_depth(
    vertices: np.ndarray,
    faces: np.ndarray,
    c2w: np.ndarray,
    intrinsics: Intrinsics,
    near: float = NEAR_M,
    far: float = 10.0,
) -> np.ndarray:
    """Z-buffer of the mesh (``vertices`` [V, 3] world, ``faces`` [F, 3]) seen from ``c2w`` [4, 4].

    Returns [H, W] float64: the camera z (metres, not ray length) of the nearest surface at each pixel centre,
    ``inf`` where no face lies between ``near`` and ``far``. Faces are double-sided.
    """
    w, h = intrinsics.width, intrinsics.height
    zbuf = np.full(h * w, np.inf)  # [H * W]
    coords = np.asarray(vertices, dtype=np.float64).T  # [3, V]
    cam = np.stack(_to_camera_rows(coords, np.asarray(c2w, dtype=np.float64)), axis=1)  # [V, 3]
    tri = cam[faces]  # [F, 3, 3]
    tri = tri[(tri[:, :, 2] < far).any(axis=1)]
    tri = _clip_near(tri, near)  # [T, 3, 3]
    if len(tri) == 0:
        return zbuf.reshape(h, w)
    z = tri[:, :, 2]  # [T, 3]
    u = intrinsics.fx * tri[:, :, 0] / z + intrinsics.cx  # [T, 3] pixel coordinates
    v = intrinsics.fy * tri[:, :, 1] / z + intrinsics.cy  # [T, 3]
    u0, v0 = u[:, 0], v[:, 0]
    e1u, e1v, e2u, e2v = u[:, 1] - u0, v[:, 1] - v0, u[:, 2] - u0, v[:, 2] - v0  # [T] screen edges
    det = e1u * e2v - e2u * e1v  # [T] twice the signed screen area
    umin = np.maximum(np.ceil(u.min(axis=1)), 0).astype(np.int64)  # [T] pixel bounding boxes
    umax = np.minimum(np.floor(u.max(axis=1)), w - 1).astype(np.int64)
    vmin = np.maximum(np.ceil(v.min(axis=1)), 0).astype(np.int64)
    vmax = np.minimum(np.floor(v.max(axis=1)), h - 1).astype(np.int64)
    ok = (umin <= umax) & (vmin <= vmax) & (np.abs(det) > 1e-12)
    if not ok.any():
        return zbuf.reshape(h, w)
    # Barycentrics (b1, b2) and 1/z are affine in (u, v) on a planar triangle: coefficients per triangle.
    inv = 1.0 / det[ok]
    cu1, cv1 = e2v[ok] * inv, -e2u[ok] * inv  # b1 = cu1 (u - u0) + cv1 (v - v0)
    cu2, cv2 = -e1v[ok] * inv, e1u[ok] * inv  # b2 = cu2 (u - u0) + cv2 (v - v0)
    iz = 1.0 / z[ok]  # [T, 3]
    d1, d2 = iz[:, 1] - iz[:, 0], iz[:, 2] - iz[:, 0]  # 1/z = iz0 + b1 d1 + b2 d2
    coef = np.stack([u0[ok], v0[ok], cu1, cv1, cu2, cv2, iz[:, 0], d1, d2], axis=1)  # [T, 9]
    bw = umax[ok] - umin[ok] + 1  # [T] bounding box widths
    count = bw * (vmax[ok] - vmin[ok] + 1)  # [T] pixels per bounding box
    start = np.cumsum(count) - count  # [T]
    local = np.arange(count.sum()) - np.repeat(start, count)  # [N] pixel index inside its box
    bw_n = np.repeat(bw, count)  # [N]
    pu = np.repeat(umin[ok], count) + local % bw_n  # [N] candidate pixel columns
    pv = np.repeat(vmin[ok], count) + local // bw_n  # [N] candidate pixel rows
    c = np.repeat(coef, count, axis=0)  # [N, 9]
    du, dv = pu - c[:, 0], pv - c[:, 1]  # [N]
    b1 = c[:, 2] * du + c[:, 3] * dv
    b2 = c[:, 4] * du + c[:, 5] * dv
    tol = -1e-9  # pixel centres on a shared edge belong to both triangles: no cracks
    hit = (b1 >= tol) & (b2 >= tol) & (1.0 - b1 - b2 >= tol)  # [N]
    invz = c[:, 6] + b1 * c[:, 7] + b2 * c[:, 8]  # [N]
    hit &= invz * far >= 1.0  # in front of the far plane (and positive)
    np.minimum.at(zbuf, (pv * w + pu)[hit], 1.0 / invz[hit])
    return zbuf.reshape(h, w)


def _subdivide(mesh: trimesh.Trimesh, max_edge: float) -> trimesh.Trimesh:
    """``mesh`` with every edge at most ``max_edge`` metres, vertex colours interpolated (when it has them)."""
    vertices, faces, source = trimesh.remesh.subdivide_to_size(
        mesh.vertices, mesh.faces, max_edge=max_edge, max_iter=10, return_index=True
    )  # [V', 3], [F', 3], [F'] original face of each new face
    out = trimesh.Trimesh(vertices, faces, process=False)
    if mesh.visual.kind == "vertex":
        colors = np.asarray(mesh.visual.vertex_colors, dtype=np.float64)  # [V, 4]
        corners = np.asarray(mesh.vertices)[mesh.faces[source]]  # [F', 3, 3] source triangle of each new face
        bary = trimesh.triangles.points_to_barycentric(
            np.repeat(corners, 3, axis=0), vertices[faces.reshape(-1)]
        )  # [3 F', 3]
        src_colors = colors[mesh.faces[source]]  # [F', 3, 4]
        interp = np.einsum("nk,nkc->nc", np.clip(bary, 0.0, 1.0), np.repeat(src_colors, 3, axis=0))  # [3 F', 4]
        vc = np.zeros((len(vertices), 4))
        vc[faces.reshape(-1)] = interp
        out.visual.vertex_colors = np.round(np.clip(vc, 0, 255)).astype(np.uint8)
    return out


def cull_mesh(
    mesh: trimesh.Trimesh,
    poses: np.ndarray,
    intrinsics: Intrinsics,
    depth_fn: Callable[[int], np.ndarray] | None = None,
    stride: int = 1,
    eps: float = 0.03,
    mode: CullMode = "frustum+occlusion",
    max_depth: float = 10.0,
    max_edge: float = 0.05,
) -> trimesh.Trimesh:
    """The faces of ``mesh`` that the cameras ``poses`` could observe (method in the module docstring).

    Args:
        mesh: ground-truth mesh, world metres.
        poses: [n, 4, 4] camera-to-world, OpenCV axes.
        intrinsics: pinhole intrinsics of the frames (and of the depth maps).
        depth_fn: index i into ``poses`` -> [H, W] depth of that frame in metres (0 = missing), used for the
            occlusion test; None renders a z-buffer of ``mesh`` instead.
        stride: use poses 0, stride, 2 stride, ...
        eps: occlusion tolerance in metres (a vertex up to ``eps`` behind the surface still counts as seen).
        mode: "frustum+occlusion", "frustum" (no occlusion test) or "none" (return ``mesh`` unchanged).
        max_depth: farthest camera z in metres that counts as observed (Co-SLAM renders with far = 10 m).
        max_edge: longest edge in metres after subdivision.
    """
    if mode not in get_args(CullMode):
        raise ConfigError(f"unknown culling mode {mode!r}; use one of {', '.join(get_args(CullMode))}")
    if mode == "none":
        return mesh
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise DataError(f"culling needs poses of shape [n, 4, 4], got {poses.shape}")
    if stride < 1:
        raise ConfigError(f"culling stride must be >= 1, got {stride}")
    if len(mesh.faces) == 0:
        return mesh
    fine = _subdivide(mesh, max_edge)
    coords = np.ascontiguousarray(np.asarray(fine.vertices, dtype=np.float64).T)  # [3, V] x, y, z rows
    observed = np.zeros(coords.shape[1], dtype=bool)  # [V]
    w, h = intrinsics.width, intrinsics.height
    for i in range(0, len(poses), stride):
        todo = np.flatnonzero(~observed)  # [P] vertices not yet observed
        if len(todo) == 0:
            break
        x, y, z = _to_camera_rows(coords[:, todo], poses[i])  # [P] each
        with np.errstate(divide="ignore", invalid="ignore"):
            u = intrinsics.fx * x / z + intrinsics.cx  # [P]
            v = intrinsics.fy * y / z + intrinsics.cy
        seen = (z > NEAR_M) & (z < max_depth) & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
        if mode == "frustum+occlusion" and seen.any():
            if depth_fn is None:
                depth = render_depth(mesh.vertices, mesh.faces, poses[i], intrinsics, far=max_depth)  # [H, W]
            else:
                depth = np.asarray(depth_fn(i), dtype=np.float64)
                if depth.shape != (h, w):
                    raise DataError(
                        f"depth map of frame {i} is {depth.shape}, intrinsics say ({h}, {w}); pass the "
                        "intrinsics of the depth maps (Intrinsics.scaled) or resize the maps"
                    )
            idx = np.flatnonzero(seen)
            pu = np.clip(np.round(u[idx]).astype(np.int64), 0, w - 1)
            pv = np.clip(np.round(v[idx]).astype(np.int64), 0, h - 1)
            d = depth[pv, pu]  # [S] surface depth at each vertex's pixel
            seen[idx] = (d > 0) & (z[idx] <= d + eps)
        observed[todo[seen]] = True
    keep = observed[fine.faces].any(axis=1)  # [F'] at least one observed vertex (Co-SLAM)
    out = trimesh.Trimesh(fine.vertices, fine.faces[keep], process=False)
    if fine.visual.kind == "vertex":
        out.visual.vertex_colors = fine.visual.vertex_colors
    out.remove_unreferenced_vertices()
    return out
