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


def trajectory_max_depth(dataset: RGBDDataset, indices: Sequence[int], stride: int) -> float:
    """Largest measured depth over every ``stride``-th of the frames (metres)."""
    return float(max(float(dataset[i].depth.max()) for i in list(indices)[::stride]))


def evaluate_field(
    field: NeuralField, dataset: RGBDDataset, indices: Sequence[int], cfg: EvalConfig
) -> tuple[trimesh.Trimesh, dict | None]:
    """Mesh ``field`` and, when the dataset has a GT mesh, score it against the GT culled to ``indices``.

    Returns (mesh, metrics or None).
    """
    indices = list(indices)
    used = indices[:: cfg.cull_stride]
    poses = dataset.poses()[used]
    mask_fn = None
    if cfg.mask_unobserved:
        max_depth = trajectory_max_depth(dataset, indices, cfg.cull_stride) + 0.1
        mask_fn = frustum_mask_fn(poses, dataset.intrinsics, max_depth)
    mesh = mesh_field(field, dataset.bounds, cfg.mesh_voxel, mask_fn)
    gt = dataset.gt_mesh()
    if gt is None:
        return mesh, None
    gt_culled = cull_gt_mesh(gt, dataset, indices, cfg)
    return mesh, reconstruction_metrics(mesh, gt_culled, n_samples=cfg.n_samples, threshold=cfg.threshold, seed=cfg.seed)


def cull_gt_mesh(gt: trimesh.Trimesh, dataset: RGBDDataset, indices: Sequence[int], cfg: EvalConfig) -> trimesh.Trimesh:
    """The GT mesh culled to what frames ``indices`` could observe (see module docstring)."""
    used = list(indices)[:: cfg.cull_stride]
    if cfg.cull_gt == "none":
        return gt
    poses = dataset.poses()[used]
    return cull_mesh(gt, poses, dataset.intrinsics, depth_fn=lambda j: dataset[used[j]].depth, mode=cfg.cull_gt)
