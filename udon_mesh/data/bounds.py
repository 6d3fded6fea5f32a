"""Scene bounds from depth: back-project a few frames into world points and take a robust box around them."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from udon_mesh.data.frame import Intrinsics, SceneBounds
from udon_mesh.errors import DataError

BOUNDS_PERCENTILE = 0.5  # per axis, the lowest and highest 0.5 % of points are ignored (flying pixels, windows)


def up_axis(poses: np.ndarray) -> tuple[int, int]:
    """(index, sign +1 / -1) of the world axis closest to the cameras' mean up direction (-y of OpenCV camera
    axes) over ``poses`` [n, 4, 4]: +z for ScanNet and the synthetic room, -y for 7-Scenes."""
    up = -poses[:, :3, 1].mean(axis=0)  # [3]
    u = int(np.argmax(np.abs(up)))
    return u, 1 if up[u] >= 0 else -1


def sample_indices(n: int, k: int) -> list[int]:
    """Up to ``k`` frame indices spread evenly over [0, n), first and last included."""
    if n <= k:
        return list(range(n))
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, k)})


def backproject(depth: np.ndarray, intr: Intrinsics, c2w: np.ndarray, pixel_stride: int = 1) -> np.ndarray:
    """Depth [H, W] metres (0 = missing) -> world points [N, 3] of every ``pixel_stride``-th valid pixel.

    Pixel (u, v) centre looks along ((u - cx) / fx, (v - cy) / fy, 1) in OpenCV camera axes; ``c2w`` [4, 4].
    """
    v, u = np.mgrid[0 : depth.shape[0] : pixel_stride, 0 : depth.shape[1] : pixel_stride]  # [h, w] each
    z = depth[v, u]  # [h, w]
    keep = z > 0
    z, u, v = z[keep], u[keep], v[keep]  # [N]
    cam = np.stack([(u - intr.cx) / intr.fx * z, (v - intr.cy) / intr.fy * z, z], axis=-1)  # [N, 3]
    return cam @ c2w[:3, :3].T + c2w[:3, 3]  # [N, 3]


def bounds_from_depth(
    samples: Iterable[tuple[np.ndarray, np.ndarray]],
    intr: Intrinsics,
    *,
    margin: float = 0.1,
    pixel_stride: int = 4,
    name: str = "dataset",
) -> SceneBounds:
    """Box around the back-projected points of ``samples`` (depth [H, W], c2w [4, 4]) and the camera centres.

    The lowest and highest ``BOUNDS_PERCENTILE`` % of points per axis are ignored, then ``margin`` metres are
    added on every side.
    """
    points, centres = [], []
    for depth, c2w in samples:
        points.append(backproject(depth, intr, c2w, pixel_stride))
        centres.append(c2w[:3, 3])
    cloud = np.concatenate(points) if points else np.zeros((0, 3))  # [N, 3]
    if cloud.shape[0] == 0:
        raise DataError(
            f"cannot compute scene bounds of '{name}': the sampled frames have no valid depth; "
            f"set `bounds = [[x_lo, y_lo, z_lo], [x_hi, y_hi, z_hi]]` in [datasets.{name}] of agents.toml"
        )
    lo = np.percentile(cloud, BOUNDS_PERCENTILE, axis=0)  # [3]
    hi = np.percentile(cloud, 100.0 - BOUNDS_PERCENTILE, axis=0)  # [3]
    cams = np.stack(centres)  # [F, 3]
    lo = np.minimum(lo, cams.min(axis=0)) - margin
    hi = np.maximum(hi, cams.max(axis=0)) + margin
    return SceneBounds(tuple(float(x) for x in lo), tuple(float(x) for x in hi))
