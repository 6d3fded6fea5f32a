"""The paper's reconstruction metrics: Artifacts, Holes and Completion ratio (Sec. "Experimental Results").

Same protocol as NICE-SLAM's ``eval_recon.py``: both meshes are sampled uniformly over their area, and
nearest-neighbour distances between the two point sets come from a k-d tree.

- ``artifacts_cm``: mean distance from reconstruction samples to the nearest ground-truth sample, in cm
  (NICE-SLAM "accuracy"; floaters far from the surface raise it).
- ``holes_cm``: mean distance from ground-truth samples to the nearest reconstruction sample, in cm
  (NICE-SLAM "completion"; missing surface raises it).
- ``completion_ratio``: percent of ground-truth samples strictly closer than ``threshold`` (5 cm in the paper)
  to the reconstruction.

An empty reconstruction (no faces, or zero area) has no defined distances: ``artifacts_cm`` and ``holes_cm`` are
``None`` (JSON ``null``) and ``completion_ratio`` is ``0.0``. Every value is a plain Python float or None, so the
dict goes to ``json.dumps`` as is. An empty ground truth is a data error.
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from udon_mesh.errors import DataError

COMPLETION_THRESHOLD_M = 0.05  # 5 cm tolerance of the Completion ratio, UDON paper / NICE-SLAM
N_SAMPLES = 200_000  # surface samples per mesh, NICE-SLAM eval_recon.py


def sample_surface(mesh: trimesh.Trimesh, n: int, rng: np.random.Generator) -> np.ndarray:
    """[n, 3] points uniformly distributed over the area of ``mesh`` ([0, 3] when it has no area)."""
    if len(mesh.faces) == 0:
        return np.zeros((0, 3))
    tri = np.asarray(mesh.vertices, dtype=np.float64)[mesh.faces]  # [F, 3, 3]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)  # [F]
    total = area.sum()
    if not total > 0:
        return np.zeros((0, 3))
    face = rng.choice(len(area), size=n, p=area / total)  # [n] area-weighted face choice
    r = rng.random((n, 2))  # [n, 2]
    flip = r.sum(axis=1) > 1.0  # reflect points of the unit square's upper half into the triangle
    r[flip] = 1.0 - r[flip]
    t = tri[face]  # [n, 3, 3]
    return t[:, 0] + r[:, :1] * (t[:, 1] - t[:, 0]) + r[:, 1:] * (t[:, 2] - t[:, 0])  # [n, 3]


def nearest_distances(query: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """[Q] Euclidean distance from each ``query`` point [Q, 3] to its nearest ``reference`` point [R, 3]."""
    # Sliding-midpoint tree: exact like the default build, but about twice as fast for queries far from a
    # sampled surface (floaters), which dominate the run time.
    tree = cKDTree(reference, balanced_tree=False, compact_nodes=False)
    dist, _ = tree.query(query, k=1, workers=-1)
    return np.asarray(dist, dtype=np.float64)


def point_metrics(rec_pts: np.ndarray, gt_pts: np.ndarray, threshold: float = COMPLETION_THRESHOLD_M) -> dict:
    """Artifacts / Holes (cm) and Completion ratio (%) between point sets ``rec_pts`` [M, 3] and ``gt_pts`` [K, 3].

    ``threshold`` is in metres. See the module docstring for the definitions and for M = 0.
    """
    rec_pts = np.asarray(rec_pts, dtype=np.float64).reshape(-1, 3)  # [M, 3]
    gt_pts = np.asarray(gt_pts, dtype=np.float64).reshape(-1, 3)  # [K, 3]
    if len(gt_pts) == 0:
        raise DataError("the ground-truth surface is empty; check the GT mesh file and that culling kept faces")
    if len(rec_pts) == 0:
        return {"artifacts_cm": None, "holes_cm": None, "completion_ratio": 0.0}
    artifacts = nearest_distances(rec_pts, gt_pts)  # [M] reconstruction -> GT
    holes = nearest_distances(gt_pts, rec_pts)  # [K] GT -> reconstruction
    return {
        "artifacts_cm": float(artifacts.mean() * 100.0),
        "holes_cm": float(holes.mean() * 100.0),
        "completion_ratio": float((holes < threshold).mean() * 100.0),
    }


def reconstruction_metrics(
    rec: trimesh.Trimesh,
    gt: trimesh.Trimesh,
    n_samples: int = N_SAMPLES,
    threshold: float = COMPLETION_THRESHOLD_M,
    seed: int = 0,
) -> dict:
    """Artifacts / Holes (cm) and Completion ratio (%) of mesh ``rec`` against mesh ``gt``.

    Each mesh gets ``n_samples`` area-uniform samples from its own stream of ``seed`` (same seed -> same
    numbers). Returns ``{"artifacts_cm", "holes_cm", "completion_ratio"}``; see the module docstring.
    """
    rec_rng, gt_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    gt_pts = sample_surface(gt, n_samples, gt_rng)  # [n, 3]
    if len(gt_pts) == 0:
        raise DataError("the ground-truth mesh has no faces (or zero area); check the GT mesh and the culling")
    rec_pts = sample_surface(rec, n_samples, rec_rng)  # [n, 3] or [0, 3]
    return point_metrics(rec_pts, gt_pts, threshold)
