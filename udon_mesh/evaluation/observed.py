"""What a trajectory's depth frames observed: back-projected surface points, observed free space, and the
``fast`` protocol's sensor-depth mask.

All functions take camera-to-world poses [n, 4, 4] (OpenCV axes), one :class:`Intrinsics` for every frame and
depth maps [H, W] in metres (0 = no measurement), in the conventions of ``udon_mesh.data.frame``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
import torch

from udon_mesh.data.frame import Intrinsics
from udon_mesh.evaluation.zbuffer import camera_coords

POINTS_PER_FRAME = 4096  # back-projected depth points kept per frame (every k-th pixel on a grid)


def depth_points(
    poses: np.ndarray, intrinsics: Intrinsics, depths: Sequence[np.ndarray], per_frame: int = POINTS_PER_FRAME
) -> np.ndarray:
    """[M, 3] world points of the measured depth of every frame, about ``per_frame`` per frame (every k-th
    pixel in both directions); pixels without depth give none."""
    k = intrinsics
    step = max(1, math.ceil(math.sqrt(k.width * k.height / per_frame)))
    vs, us = np.mgrid[0 : k.height : step, 0 : k.width : step]  # [h, w] pixel grid
    rays = np.stack([(us - k.cx) / k.fx, (vs - k.cy) / k.fy, np.ones(us.shape)], -1).reshape(-1, 3)  # [P, 3]
    out = []
    for c2w, depth in zip(poses, depths):
        d = np.asarray(depth, dtype=np.float64)[vs, us].reshape(-1)  # [P] camera z
        ok = d > 0
        cam = rays[ok] * d[ok, None]  # [P', 3]
        out.append(cam @ np.asarray(c2w)[:3, :3].T + np.asarray(c2w)[:3, 3])
    return np.concatenate(out, axis=0) if out else np.zeros((0, 3))


def in_observed_free_space(
    points: np.ndarray, poses: np.ndarray, intrinsics: Intrinsics, depths: Sequence[np.ndarray], near: float = 0.1
) -> np.ndarray:
    """[N] bool: some frame saw through ``points`` [N, 3], i.e. the point projects onto a pixel with depth d and
    lies between ``near`` and d in front of the camera (free space that frame measured)."""
    k = intrinsics
    coords = np.ascontiguousarray(np.asarray(points, dtype=np.float64).T)  # [3, N]
    free = np.zeros(coords.shape[1], dtype=bool)
    for c2w, depth in zip(poses, depths):
        x, y, z = camera_coords(coords, np.asarray(c2w, dtype=np.float64))
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.round(k.fx * x / z + k.cx)
            v = np.round(k.fy * y / z + k.cy)
        inside = (z > near) & (u >= 0) & (u <= k.width - 1) & (v >= 0) & (v <= k.height - 1)
        idx = np.flatnonzero(inside)
        d = np.asarray(depth)[v[idx].astype(np.int64), u[idx].astype(np.int64)]  # [S]
        free[idx[(d > 0) & (z[idx] < d)]] = True
    return free


def observed_mask_fn(
    poses: np.ndarray, intrinsics: Intrinsics, depths: Sequence[np.ndarray], margin: float
) -> Callable[[torch.Tensor], torch.Tensor]:
    """Points [N, 3] -> bool [N]: seen by at least one frame, i.e. inside its frustum and in front of (or at most
    ``margin`` behind) the surface its depth map measured at that pixel. Pixels without depth see nothing.

    The ``fast`` protocol's mask of the reconstruction (the counterpart of its GT culling, frustum + occlusion).
    Computed in numpy (one core): elementwise work that torch's thread pool only slows down on a busy machine.
    """
    poses = np.asarray(poses, dtype=np.float64)
    depth_maps = [np.asarray(d, dtype=np.float32) for d in depths]  # [H, W] each
    k = intrinsics

    def mask(points: torch.Tensor) -> torch.Tensor:
        coords = np.ascontiguousarray(points.detach().to("cpu", torch.float64).numpy().T)  # [3, N]
        seen = np.zeros(coords.shape[1], dtype=bool)
        for c2w, depth in zip(poses, depth_maps):
            x, y, z = camera_coords(coords, c2w)  # [N] each
            zc = np.maximum(z, 1e-6)
            u = np.round(x / zc * k.fx + k.cx)
            v = np.round(y / zc * k.fy + k.cy)
            idx = np.flatnonzero((z > 0) & (u >= 0) & (u <= k.width - 1) & (v >= 0) & (v <= k.height - 1))
            d = depth[v[idx].astype(np.int64), u[idx].astype(np.int64)]  # [S]
            seen[idx[(d > 0) & (z[idx] <= d + margin)]] = True
        return torch.from_numpy(seen).to(points.device)

    return mask
