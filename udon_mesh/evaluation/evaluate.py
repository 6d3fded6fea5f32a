"""Mesh a field and score it the paper's way (Artifacts, Holes, Completion ratio) against a culled GT mesh.

What is compared:
- The reconstruction is meshed by marching cubes over the scene bounds at ``mesh_voxel``. With
  ``mask_unobserved`` (default), grid points outside every camera frustum of the evaluated trajectory (within
  the frames' depth range) are invalid, so surfaces the field hallucinates where no camera ever looked are
  dropped; floaters inside the observed frusta still count as artifacts.
- The ground truth is culled to what the evaluated trajectory could observe (frustum + occlusion from the
  frames' depth maps, every ``cull_stride``-th frame; ``cull_gt="none"`` switches it off).
For several agents, "the evaluated trajectory" is the whole team's trajectory: every agent's map is scored
against the scene the team observed, as in the paper's tables.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import torch
import trimesh

from udon_mesh.data.frame import Intrinsics, RGBDDataset, SceneBounds
from udon_mesh.evaluation.culling import cull_mesh
from udon_mesh.evaluation.meshing import extract_mesh
from udon_mesh.evaluation.metrics import reconstruction_metrics
from udon_mesh.map.field import NeuralField


@dataclass(frozen=True)
class EvalConfig:
    """How meshes are extracted and scored."""

    mesh_voxel: float = 0.04  # marching-cubes spacing, metres (Co-SLAM meshes at 0.02-0.04 on GPU)
    n_samples: int = 200_000  # surface samples per mesh (NICE-SLAM eval_recon.py)
    threshold: float = 0.05  # completion-ratio distance, metres (paper: 5 cm)
    cull_gt: str = "frustum+occlusion"  # "frustum+occlusion" | "frustum" | "none"
    cull_stride: int = 5  # every k-th frame of the trajectory is used for culling and masking
    mask_unobserved: bool = True  # drop reconstruction outside every camera frustum
    seed: int = 0  # surface-sampling seed


def frustum_mask_fn(poses: np.ndarray, intrinsics: Intrinsics, max_depth: float) -> Callable[[torch.Tensor], torch.Tensor]:
    """Points [N, 3] -> bool [N]: inside the frustum of at least one pose (0 < z <= max_depth, on the image)."""
    w2c = torch.as_tensor(np.linalg.inv(poses), dtype=torch.float32)  # [n, 4, 4]
    k = intrinsics

    def mask(points: torch.Tensor) -> torch.Tensor:
        pts = points.to(torch.float32).cpu()
        seen = torch.zeros(pts.shape[0], dtype=torch.bool)
        for m in w2c:
            cam = pts @ m[:3, :3].T + m[:3, 3]  # [N, 3]
            z = cam[:, 2]
            zc = z.clamp_min(1e-6)
            u = cam[:, 0] / zc * k.fx + k.cx
            v = cam[:, 1] / zc * k.fy + k.cy
            seen |= (z > 0) & (z <= max_depth) & (u >= -0.5) & (u < k.width - 0.5) & (v >= -0.5) & (v < k.height - 0.5)
        return seen.to(points.device)

    return mask


def mesh_field(field: NeuralField, bounds: SceneBounds, voxel: float, mask_fn=None) -> trimesh.Trimesh:
    """Marching cubes of the field's zero level with vertex colours from the colour decoder."""
    device = field.grid.table.device
    return extract_mesh(field.sdf_metres, bounds, voxel, color_fn=field.color, mask_fn=mask_fn, device=device)


def trajectory_max_depth(dataset: RGBDDataset, indices: Sequence[int]) -> float:
    """Largest measured depth over the frames ``indices`` (metres)."""
    return float(max(float(dataset[i].depth.max()) for i in indices))


class Scorer:
    """Scores fields against one dataset and trajectory; the culled GT and the mask are computed once.

    ``indices``: the evaluated trajectory (frames of the dataset). Metrics are None without a GT mesh.
    """

    def __init__(self, dataset: RGBDDataset, indices: Sequence[int], cfg: EvalConfig) -> None:
        self.dataset, self.cfg = dataset, cfg
        self.used = list(indices)[:: cfg.cull_stride]  # frames used for masking and culling
        poses = dataset.poses()[self.used]
        self.mask_fn = None
        if cfg.mask_unobserved:
            max_depth = trajectory_max_depth(dataset, self.used) + 0.1
            self.mask_fn = frustum_mask_fn(poses, dataset.intrinsics, max_depth)
        gt = dataset.gt_mesh()
        self.gt = None
        if gt is not None:
            self.gt = gt if cfg.cull_gt == "none" else cull_mesh(
                gt, poses, dataset.intrinsics, depth_fn=lambda j: dataset[self.used[j]].depth, mode=cfg.cull_gt
            )

    def mesh(self, field: NeuralField) -> trimesh.Trimesh:
        return mesh_field(field, self.dataset.bounds, self.cfg.mesh_voxel, self.mask_fn)

    def metrics(self, mesh: trimesh.Trimesh) -> dict | None:
        if self.gt is None:
            return None
        c = self.cfg
        return reconstruction_metrics(mesh, self.gt, n_samples=c.n_samples, threshold=c.threshold, seed=c.seed)

    def score(self, field: NeuralField) -> tuple[trimesh.Trimesh, dict | None]:
        """(mesh, metrics or None) of ``field``."""
        mesh = self.mesh(field)
        return mesh, self.metrics(mesh)


def evaluate_field(
    field: NeuralField, dataset: RGBDDataset, indices: Sequence[int], cfg: EvalConfig
) -> tuple[trimesh.Trimesh, dict | None]:
    """Mesh ``field`` and score it against the GT culled to ``indices`` (see :class:`Scorer`)."""
    return Scorer(dataset, indices, cfg).score(field)
