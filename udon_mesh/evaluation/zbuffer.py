"""A mesh's depth map seen from a pinhole camera: a z-buffer rasteriser in numpy (no GPU, no OpenGL).

The culling rules of every evaluation protocol test a vertex against "the surface the camera sees at its
pixel"; Co-SLAM's evaluation renders that surface with pyrender (OpenGL). This renderer gives the same z-buffer:

- the camera z (metres along the optical axis, not the ray length) of the nearest face at each sample point;
- faces double-sided (the reference renders both windings and keeps the nearer hit);
- triangles clipped at the ``near`` plane, samples beyond ``far`` dropped (OpenGL's near/far clipping);
- a pixel's sample point at integer pixel coordinates (u, v) = (column, row) of ``intrinsics``. Pass
  ``intrinsics`` with cx, cy lowered by 0.5 to sample where OpenGL does, at pixel centres (i + 0.5, j + 0.5).

What differs from OpenGL: exact float64 depth (OpenGL stores 24-bit depth, about 0.2 mm at 5 m with
near = 0.01 m), and a sample exactly on an edge shared by two faces counts for both (no top-left rule); neither
changes a culling decision with a 3 cm tolerance except by chance.
"""

from __future__ import annotations

import numpy as np

from udon_mesh.data.frame import Intrinsics

NEAR_M = 0.01  # near plane, metres (Co-SLAM's cull_mesh.py renders with znear = 0.01)
FAR_M = 10.0  # far plane, metres (Co-SLAM's cull_mesh.py renders with zfar = 10)


def camera_coords(coords: np.ndarray, c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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


def _visible_triangles(cam: np.ndarray, faces: np.ndarray, k: Intrinsics, near: float, far: float) -> np.ndarray:
    """Camera-space triangles [T, 3, 3] that can cover a sample point: not wholly behind the near plane, beyond
    the far plane, or outside one side plane of the frustum (planes through the camera centre, one pixel wide
    of the image). ``cam`` [V, 3] camera-space vertices, ``faces`` [F, 3]."""
    x, y, z = (cam[:, i].astype(np.float32) for i in range(3))  # float32: a one-pixel margin hides rounding
    out = np.zeros(len(cam), dtype=np.uint8)  # [V] bit per half-space the vertex lies outside of
    for bit, outside in enumerate(
        (
            z < near,
            z > far,
            k.fx * x < (-1.0 - k.cx) * z,  # left of u = -1
            k.fx * x > (k.width - k.cx) * z,  # right of u = W
            k.fy * y < (-1.0 - k.cy) * z,  # above v = -1
            k.fy * y > (k.height - k.cy) * z,
        )
    ):  # below v = H
        out |= outside.view(np.uint8) << bit
    f = out[faces]  # [F, 3]
    keep = (f[:, 0] & f[:, 1] & f[:, 2]) == 0  # no half-space holds all three corners
    return cam[faces[keep]]  # [T, 3, 3]


def render_depth(
    vertices: np.ndarray,
    faces: np.ndarray,
    c2w: np.ndarray,
    intrinsics: Intrinsics,
    near: float = NEAR_M,
    far: float = FAR_M,
) -> np.ndarray:
    """Z-buffer of the mesh (``vertices`` [V, 3] world, ``faces`` [F, 3]) seen from ``c2w`` [4, 4].

    Returns [H, W] float64: the camera z (metres, not ray length) of the nearest surface at each pixel's sample
    point, ``inf`` where no face lies between ``near`` and ``far``. Faces are double-sided.
    """
    w, h = intrinsics.width, intrinsics.height
    zbuf = np.full(h * w, np.inf)  # [H * W]
    coords = np.asarray(vertices, dtype=np.float64).T  # [3, V]
    cam = np.stack(camera_coords(coords, np.asarray(c2w, dtype=np.float64)), axis=1)  # [V, 3]
    tri = _visible_triangles(cam, np.asarray(faces, dtype=np.int64).reshape(-1, 3), intrinsics, near, far)
    tri = _clip_near(tri, near)  # [T, 3, 3]
    if len(tri) == 0:
        return zbuf.reshape(h, w)
    z = tri[:, :, 2]  # [T, 3]
    u = intrinsics.fx * tri[:, :, 0] / z + intrinsics.cx  # [T, 3] pixel coordinates
    v = intrinsics.fy * tri[:, :, 1] / z + intrinsics.cy  # [T, 3]
    u0, v0 = u[:, 0], v[:, 0]
    e1u, e1v, e2u, e2v = u[:, 1] - u0, v[:, 1] - v0, u[:, 2] - u0, v[:, 2] - v0  # [T] screen edges
    det = e1u * e2v - e2u * e1v  # [T] twice the signed screen area
    lo_u, hi_u = np.minimum(np.minimum(u0, u[:, 1]), u[:, 2]), np.maximum(np.maximum(u0, u[:, 1]), u[:, 2])
    lo_v, hi_v = np.minimum(np.minimum(v0, v[:, 1]), v[:, 2]), np.maximum(np.maximum(v0, v[:, 1]), v[:, 2])
    umin = np.maximum(np.ceil(lo_u), 0).astype(np.int64)  # [T] pixel bounding boxes
    umax = np.minimum(np.floor(hi_u), w - 1).astype(np.int64)
    vmin = np.maximum(np.ceil(lo_v), 0).astype(np.int64)
    vmax = np.minimum(np.floor(hi_v), h - 1).astype(np.int64)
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
    owner = np.repeat(np.arange(len(count)), count)  # [N] triangle of each candidate pixel
    local = np.arange(count.sum()) - start[owner]  # [N] pixel index inside its box
    pu = umin[ok][owner] + local % bw[owner]  # [N] candidate pixel columns
    pv = vmin[ok][owner] + local // bw[owner]  # [N] candidate pixel rows
    c = coef[owner]  # [N, 9]
    du, dv = pu - c[:, 0], pv - c[:, 1]  # [N]
    b1 = c[:, 2] * du + c[:, 3] * dv
    b2 = c[:, 4] * du + c[:, 5] * dv
    tol = -1e-9  # pixel centres on a shared edge belong to both triangles: no cracks
    hit = (b1 >= tol) & (b2 >= tol) & (1.0 - b1 - b2 >= tol)  # [N]
    invz = c[:, 6] + b1 * c[:, 7] + b2 * c[:, 8]  # [N]
    hit &= invz * far >= 1.0  # in front of the far plane (and positive)
    np.minimum.at(zbuf, (pv * w + pu)[hit], 1.0 / invz[hit])
    return zbuf.reshape(h, w)
