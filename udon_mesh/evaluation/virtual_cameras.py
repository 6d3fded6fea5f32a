"""Virtual cameras for Co-SLAM's culling: extra views that observe parts of the scene which the trajectory's
cameras had only in their frustum, hidden behind something (under tables, behind furniture).

Co-SLAM's evaluation places them by hand (neural_slam_eval ``create_virtual_cameras_replica.py``: an Open3D
window on a TSDF mesh, '.' saves the view) and ships them per scene as ``virtual_cameras/<k>.txt``, a 4 x 4
camera-to-world matrix in OpenCV axes. :func:`load_virtual_cameras` reads such a folder.
:func:`place_virtual_cameras` places them automatically, for any dataset:

1. candidate positions on a grid of ``spacing`` metres over the scene bounds, kept when some frame saw through
   them (observed free space) and no measured surface point lies within ``clearance`` metres;
2. ``n_positions`` of them by farthest-point sampling, starting from the cameras' own positions: each new one is
   the candidate farthest from every camera centre and from every position chosen before (views the trajectory
   did not have);
3. five views per position, with the frames' intrinsics: towards the centroid of the measured surface and at
   90, 180 and 270 degrees from it around the up axis, all pitched 35 degrees down, and one straight down.
   "Up" is the direction orthogonal to the cameras' x axes (cameras rarely roll), on the side of their up
   vectors (-y of the OpenCV camera).

A virtual camera only ever sees what a real camera could have seen from observed free space: a surface behind a
wall stays hidden behind the wall.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from udon_mesh.data.frame import Intrinsics, SceneBounds
from udon_mesh.errors import DataError
from udon_mesh.evaluation.observed import depth_points, in_observed_free_space

YAWS_DEG = (0.0, 90.0, 180.0, 270.0)  # views per position around the up axis, from the direction to the centroid
PITCH_DEG = -35.0  # those views look this far down
SPACING_M = 0.25  # candidate grid spacing, metres
CLEARANCE_M = 0.3  # a virtual camera is at least this far from every measured surface point, metres


def load_virtual_cameras(folder: str | Path) -> np.ndarray:
    """[m, 4, 4] camera-to-world poses (OpenCV axes) from ``folder``/<k>.txt files, in the order of k, as
    neural_slam_eval stores them (its ``.png`` previews are ignored)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(
            f"virtual camera folder {folder} does not exist; pass a folder of <k>.txt poses "
            "(neural_slam_eval's eval_data/<scene>/virtual_cameras) or leave it out"
        )
    files = [p for p in folder.glob("*.txt") if p.stem.isdigit()]
    if not files:
        raise DataError(f"{folder} holds no <k>.txt pose files (4 x 4 camera-to-world matrices, OpenCV axes)")
    poses = []
    for path in sorted(files, key=lambda p: int(p.stem)):
        try:
            pose = np.loadtxt(path, dtype=np.float64).reshape(4, 4)
        except ValueError as err:
            raise DataError(f"{path} is not a 4 x 4 matrix of numbers ({err})") from None
        if not np.isfinite(pose).all():
            raise DataError(f"{path} holds non-finite numbers")
        poses.append(pose)
    return np.stack(poses)


def _look(position: np.ndarray, forward: np.ndarray, up: np.ndarray, side: np.ndarray) -> np.ndarray:
    """[4, 4] camera-to-world at ``position`` looking along ``forward`` (OpenCV axes: x right, y down, z forward);
    ``side`` is the x axis to use when ``forward`` is parallel to ``up``."""
    z = forward / np.linalg.norm(forward)
    x = np.cross(z, up)
    x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-6 else side
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    pose[:3, 3] = position
    return pose


def _views(position: np.ndarray, centroid: np.ndarray, up: np.ndarray) -> list[np.ndarray]:
    """The five views of one virtual camera position (module docstring, step 3)."""
    ahead = centroid - position
    ahead = ahead - up * (ahead @ up)  # horizontal direction to the centroid
    if np.linalg.norm(ahead) < 1e-6:
        ahead = np.cross(up, [1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.cross(up, [0.0, 1.0, 0.0])
    ahead = ahead / np.linalg.norm(ahead)
    left = np.cross(up, ahead)  # ahead rotated by +90 degrees about up
    pitch = math.radians(PITCH_DEG)
    views = []
    for yaw in map(math.radians, YAWS_DEG):
        horizontal = math.cos(yaw) * ahead + math.sin(yaw) * left
        views.append(_look(position, math.cos(pitch) * horizontal + math.sin(pitch) * up, up, -left))
    views.append(_look(position, -up, up, -left))  # straight down; image x = the first view's right
    return views


def _up(poses: np.ndarray) -> np.ndarray:
    """[3] unit "up" of a trajectory: the direction orthogonal to every camera's x axis (cameras rarely roll),
    signed like the mean of the cameras' up vectors; that mean itself when the x axes are all parallel."""
    rights = poses[:, :3, 0]  # [n, 3]
    ups = -poses[:, :3, 1]  # [n, 3] OpenCV y points down in the image
    vals, vecs = np.linalg.eigh(rights.T @ rights)  # ascending eigenvalues
    up = vecs[:, 0] if vals[1] > 1e-3 * len(poses) else ups.mean(axis=0)
    up = up * (1.0 if up @ ups.mean(axis=0) >= 0 else -1.0)
    if np.linalg.norm(up) < 1e-6:
        raise DataError(
            "the cameras' up vectors cancel out; cannot orient virtual cameras (pass a folder of "
            "virtual camera poses instead)"
        )
    return up / np.linalg.norm(up)


def place_virtual_cameras(
    poses: np.ndarray,
    intrinsics: Intrinsics,
    depths: Sequence[np.ndarray],
    bounds: SceneBounds,
    n_positions: int,
    spacing: float = SPACING_M,
    clearance: float = CLEARANCE_M,
) -> np.ndarray:
    """[5 k, 4, 4] virtual camera poses (OpenCV camera-to-world) for the frames ``poses`` [n, 4, 4] with depth maps
    ``depths``; k <= ``n_positions`` (fewer when observed free space has fewer candidates). Method: module
    docstring. Deterministic."""
    poses = np.asarray(poses, dtype=np.float64)
    if n_positions <= 0 or len(poses) == 0:
        return np.zeros((0, 4, 4))
    surface = depth_points(poses, intrinsics, depths)  # [M, 3]
    if len(surface) == 0:
        return np.zeros((0, 4, 4))
    lo, hi = bounds.as_array()
    axes = [np.arange(a + clearance, b - clearance + 1e-9, spacing) for a, b in zip(lo, hi)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)  # [C, 3]
    if len(grid) == 0:
        return np.zeros((0, 4, 4))
    grid = grid[in_observed_free_space(grid, poses, intrinsics, depths)]
    if len(grid):
        gap, _ = cKDTree(surface).query(grid, k=1)  # [C] distance to the nearest measured point
        grid = grid[gap >= clearance]
    centres = poses[:, :3, 3]  # [n, 3]
    dist = cKDTree(centres).query(grid, k=1)[0] if len(grid) else np.zeros(0)  # [C] to the nearest camera
    chosen = []
    for _ in range(min(n_positions, len(grid))):
        j = int(np.argmax(dist))
        chosen.append(grid[j])
        dist = np.minimum(dist, np.linalg.norm(grid - grid[j], axis=1))
    up = _up(poses)
    centroid = surface.mean(axis=0)
    views = [v for p in chosen for v in _views(p, centroid, up)]
    return np.stack(views) if views else np.zeros((0, 4, 4))
