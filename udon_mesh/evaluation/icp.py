"""Rigid ICP alignment of a reconstruction to the ground truth before scoring, as NICE-SLAM's and
neural_slam_eval's ``eval_recon.py`` do (``get_align_transformation``).

The reference calls Open3D's ``registration_icp(rec_vertices, gt_vertices, 0.1, identity,
TransformationEstimationPointToPoint())`` on the vertices of the two (culled) meshes. The same algorithm here,
with SciPy and NumPy:

1. correspondences: each source point's nearest target point, if within ``max_distance`` (0.1 m);
   fitness = matched share of the source points, rmse = root mean squared distance of the matches;
2. repeat up to ``max_iteration`` (30) times: the rigid transform that best maps the matched source points onto
   their targets (Umeyama / Kabsch, no scaling) is applied, correspondences are found again, and the loop stops
   once fitness and rmse both change by less than 1e-6 (Open3D's ``ICPConvergenceCriteria`` defaults).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

MAX_DISTANCE_M = 0.1  # correspondence distance, metres (eval_recon.py: threshold = 0.1)
MAX_ITERATION = 30  # Open3D ICPConvergenceCriteria.max_iteration
RELATIVE_CHANGE = 1e-6  # Open3D ICPConvergenceCriteria.relative_fitness and relative_rmse


@dataclass(frozen=True)
class IcpResult:
    """The alignment found by :func:`icp`."""

    transform: np.ndarray  # [4, 4] source-to-target rigid transform
    fitness: float  # share of source points with a target point within max_distance, after the last step
    rmse: float  # RMS distance of those matches, metres
    iterations: int  # transform updates made


def rigid_fit(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """[4, 4] rotation + translation minimising sum ||R src_i + t - dst_i||^2 over pairs ``src``, ``dst`` [N, 3]
    (Umeyama 1991 without scaling)."""
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    cov = (dst - mu_d).T @ (src - mu_s) / len(src)  # [3, 3]
    u, _, vt = np.linalg.svd(cov)
    s = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        s[2, 2] = -1.0  # a reflection otherwise
    out = np.eye(4)
    out[:3, :3] = u @ s @ vt
    out[:3, 3] = mu_d - out[:3, :3] @ mu_s
    return out


def _match(tree: cKDTree, pts: np.ndarray, max_distance: float) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(source indices, target indices, fitness, rmse) of the correspondences of ``pts`` [N, 3]."""
    dist, idx = tree.query(pts, k=1, distance_upper_bound=max_distance, workers=-1)  # inf / n when none
    ok = np.isfinite(dist)
    if not ok.any():
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), 0.0, 0.0
    return np.flatnonzero(ok), idx[ok], float(ok.mean()), float(np.sqrt(np.mean(dist[ok] ** 2)))


def icp(
    source: np.ndarray,
    target: np.ndarray,
    max_distance: float = MAX_DISTANCE_M,
    max_iteration: int = MAX_ITERATION,
) -> IcpResult:
    """Point-to-point ICP of ``source`` [N, 3] onto ``target`` [M, 3] from the identity (module docstring)."""
    source = np.asarray(source, dtype=np.float64).reshape(-1, 3)
    target = np.asarray(target, dtype=np.float64).reshape(-1, 3)
    transform = np.eye(4)
    if len(source) == 0 or len(target) == 0:
        return IcpResult(transform, 0.0, 0.0, 0)
    tree = cKDTree(target)
    pts = source.copy()
    si, ti, fitness, rmse = _match(tree, pts, max_distance)
    steps = 0
    while steps < max_iteration:
        steps += 1
        update = rigid_fit(pts[si], target[ti]) if len(si) >= 3 else np.eye(4)
        transform = update @ transform
        pts = pts @ update[:3, :3].T + update[:3, 3]
        before = (fitness, rmse)
        si, ti, fitness, rmse = _match(tree, pts, max_distance)
        if abs(before[0] - fitness) < RELATIVE_CHANGE and abs(before[1] - rmse) < RELATIVE_CHANGE:
            break
    return IcpResult(transform, fitness, rmse, steps)
