"""Culling rules: the part of a mesh a trajectory could observe, kept before scoring.

Three rules, one per evaluation protocol (``protocols.py``):

- :func:`cull_mesh` (the ``fast`` protocol's GT culling): vertices observed by the frames' *sensor depth*.
  1. Large faces are bisected until every edge is at most ``max_edge`` metres
     (``trimesh.remesh.subdivide_to_size``), vertex colours interpolated onto the new vertices.
  2. For every ``stride``-th pose, a vertex is *in the frustum* when ``near < z < max_depth`` and its projection
     falls on the image (pixel centres at integer coordinates, so ``-0.5 <= u < W - 0.5``).
  3. With occlusion, an in-frustum vertex is *observed* only when ``z <= depth[v, u] + eps`` at its nearest
     pixel; ``depth`` is the frame's depth map (``depth_fn(i)``; 0 observes nothing) or, when ``depth_fn`` is
     None, a z-buffer of the mesh itself (:func:`zbuffer.render_depth`).
  4. A face is kept when at least one of its vertices is observed in at least one frame.
- :func:`coslam_cull` (Co-SLAM / neural_slam_eval ``cull_mesh.py --remove_occlusion --virtual_cameras``): the
  mesh's *own rendered depth* from the cameras and from extra virtual cameras, 3 cm tolerance; a face is kept
  when some vertex is in a real camera's frustum and some vertex is observed (real or virtual camera).
- :func:`frustum_cull` (NICE-SLAM ``src/tools/cull_mesh.py``, and the frustum test of its mesher): a face is
  kept when some vertex projects strictly inside some camera's image in front of it; no occlusion test.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal, get_args

import numpy as np
import trimesh

from udon_mesh.data.frame import Intrinsics
from udon_mesh.errors import ConfigError, DataError
from udon_mesh.evaluation.zbuffer import FAR_M, NEAR_M, camera_coords, render_depth

CullMode = Literal["frustum+occlusion", "frustum", "none"]


def subdivide(mesh: trimesh.Trimesh, max_edge: float) -> trimesh.Trimesh:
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
    fine = subdivide(mesh, max_edge)
    coords = np.ascontiguousarray(np.asarray(fine.vertices, dtype=np.float64).T)  # [3, V] x, y, z rows
    observed = np.zeros(coords.shape[1], dtype=bool)  # [V]
    w, h = intrinsics.width, intrinsics.height
    for i in range(0, len(poses), stride):
        todo = np.flatnonzero(~observed)  # [P] vertices not yet observed
        if len(todo) == 0:
            break
        x, y, z = camera_coords(coords[:, todo], poses[i])  # [P] each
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
    return keep_faces(fine, observed[fine.faces].any(axis=1))  # at least one observed vertex (Co-SLAM)


def keep_faces(mesh: trimesh.Trimesh, keep: np.ndarray) -> trimesh.Trimesh:
    """``mesh`` with only the faces where ``keep`` [F] is True, vertex colours kept, unused vertices dropped."""
    out = trimesh.Trimesh(mesh.vertices, mesh.faces[keep], process=False)
    if mesh.visual.kind == "vertex":
        out.visual.vertex_colors = mesh.visual.vertex_colors
    out.remove_unreferenced_vertices()
    return out


def _check_poses(poses: np.ndarray, what: str) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4) if np.size(poses) else np.zeros((0, 4, 4))
    if not np.isfinite(poses).all():
        raise DataError(f"{what} contain non-finite values; check the dataset's poses")
    return poses


def coslam_cull(
    mesh: trimesh.Trimesh,
    poses: np.ndarray,
    intrinsics: Intrinsics,
    virtual_poses: np.ndarray | None = None,
    eps: float = 0.03,
    max_edge: float | None = None,
) -> trimesh.Trimesh:
    """Co-SLAM's culling (neural_slam_eval ``cull_mesh.py``, frustum + occlusion + virtual cameras) of ``mesh``.

    For every camera (``poses`` [n, 4, 4], then ``virtual_poses`` [m, 4, 4], camera-to-world, OpenCV axes):

    1. ``mesh`` is rendered from the camera (double-sided, near 0.01 m, far 10 m) with samples at OpenGL's pixel
       centres (u, v) = (i + 0.5, j + 0.5); a pixel without a surface reads depth 0.
    2. Each vertex is projected, ``px = (fx x + cx z) / (z + 1e-8)`` (likewise ``py``, ``pz = z + 1e-8``). It is
       *in the frustum* when ``0 <= px <= W - 1``, ``0 <= py <= H - 1`` and ``pz > 0``, and *observed* when also
       ``pz < depth[int(py), int(px)] + eps`` (the pixel containing the projection).
    3. A face is kept when one of its vertices is in the frustum of a real camera (virtual cameras do not count
       here) and one of its vertices (the same or another) is observed by a real or virtual camera.

    ``max_edge``: when given, faces are first bisected to edges of at most ``max_edge`` metres (the reference
    does not; its meshes are dense already), so that a large GT face is culled in parts. The rendering uses the
    unsubdivided mesh (the same surface). Returns the kept faces (vertex colours kept, unused vertices dropped).
    """
    poses = _check_poses(poses, "culling poses")
    virtual = _check_poses(virtual_poses if virtual_poses is not None else np.zeros((0, 4, 4)), "virtual cameras")
    if len(mesh.faces) == 0:
        return mesh
    fine = subdivide(mesh, max_edge) if max_edge is not None else mesh
    k = intrinsics
    at_centres = Intrinsics(k.fx, k.fy, k.cx - 0.5, k.cy - 0.5, k.width, k.height)  # samples at (i+.5, j+.5)
    coords = np.ascontiguousarray(np.asarray(fine.vertices, dtype=np.float64).T)  # [3, V]
    in_frustum = np.zeros(coords.shape[1], dtype=bool)  # [V] in some real camera's frustum
    observed = np.zeros(coords.shape[1], dtype=bool)  # [V] observed by some camera
    for i, c2w in enumerate(np.concatenate([poses, virtual])):
        todo = np.flatnonzero(~observed)  # [P] an observed vertex is in a real frustum too (real cameras first)
        x, y, z = camera_coords(coords[:, todo], c2w)  # [P] each
        pz = z + 1e-8
        with np.errstate(divide="ignore", invalid="ignore"):
            px, py = (k.fx * x + k.cx * z) / pz, (k.fy * y + k.cy * z) / pz
        inside = (px >= 0) & (px <= k.width - 1) & (py >= 0) & (py <= k.height - 1) & (pz > 0)  # [P]
        if i < len(poses):  # virtual cameras only observe: they add no frustum
            in_frustum[todo[inside]] = True
        look = np.flatnonzero(inside)  # [S] in view, not yet observed
        if len(look) == 0:
            continue
        depth = render_depth(mesh.vertices, mesh.faces, c2w, at_centres, NEAR_M, FAR_M)  # [H, W], inf: none
        depth[~np.isfinite(depth)] = 0.0  # pyrender reads 0 where nothing was drawn
        d = depth[py[look].astype(np.int64), px[look].astype(np.int64)]  # [S] truncation = int() of a px >= 0
        observed[todo[look[pz[look] < d + eps]]] = True
    keep = in_frustum[fine.faces].any(axis=1) & observed[fine.faces].any(axis=1)  # [F']
    return keep_faces(fine, keep)


def frustum_cull(mesh: trimesh.Trimesh, poses: np.ndarray, intrinsics: Intrinsics) -> trimesh.Trimesh:
    """NICE-SLAM's frustum culling (``src/tools/cull_mesh.py``) of ``mesh`` with the cameras ``poses`` [n, 4, 4].

    A vertex is seen by a camera when ``0 < u < W`` and ``0 < v < H`` (strict, no margin) with
    ``u = (fx x + cx z) / (z - 1e-5)`` and likewise v, and ``z >= 1e-5`` (in front); a face is kept when one of
    its vertices is seen by some camera (NICE-SLAM removes the faces whose three vertices no camera sees).
    """
    poses = _check_poses(poses, "culling poses")
    if len(mesh.faces) == 0:
        return mesh
    k = intrinsics
    coords = np.ascontiguousarray(np.asarray(mesh.vertices, dtype=np.float64).T)  # [3, V]
    seen = np.zeros(coords.shape[1], dtype=bool)  # [V]
    for c2w in poses:
        todo = np.flatnonzero(~seen)  # [P]
        if len(todo) == 0:
            break
        x, y, z = camera_coords(coords[:, todo], c2w)  # [P] each
        with np.errstate(divide="ignore", invalid="ignore"):
            u, v = (k.fx * x + k.cx * z) / (z - 1e-5), (k.fy * y + k.cy * z) / (z - 1e-5)
        seen[todo[(z >= 1e-5) & (u > 0) & (u < k.width) & (v > 0) & (v < k.height)]] = True
    return keep_faces(mesh, seen[mesh.faces].any(axis=1))
