"""Mesh a field and score it the paper's way (Artifacts, Holes, Completion ratio) against a culled GT mesh.

What is compared:
- The reconstruction is meshed by marching cubes over the scene bounds at ``mesh_voxel``. With
  ``mask_unobserved`` (default), a grid point is valid only if some frame of the evaluated trajectory saw it:
  inside that frame's frustum and in front of (or at most ``mask_margin`` behind) the depth it measured there.
  Surfaces the field makes where no camera looked (behind walls, inside furniture) are dropped, as Co-SLAM
  culls its meshes; floaters in observed free space still count as artifacts.
- The ground truth is culled to what the evaluated trajectory could observe (frustum + occlusion from the
  frames' depth maps, every ``cull_stride``-th frame; ``cull_gt="none"`` switches it off).
For several agents, "the evaluated trajectory" is the whole team's trajectory: every agent's map is scored
against the scene the team observed, as in the paper's tables.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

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
    mask_unobserved: bool = True  # drop reconstruction in space no frame observed (frustum + occlusion)
    mask_margin: float = 0.15  # metres behind a measured surface that still count as observed
    seed: int = 0  # surface-sampling seed


def observed_mask_fn(
    poses: np.ndarray, intrinsics: Intrinsics, depths: list[np.ndarray], margin: float
) -> Callable[[torch.Tensor], torch.Tensor]:
    """Points [N, 3] -> bool [N]: seen by at least one frame, i.e. inside its frustum and in front of (or at most
    ``margin`` behind) the surface its depth map measured at that pixel. Pixels without depth see nothing.

    This is the reconstruction-side counterpart of the GT culling (frustum + occlusion).
    """
    w2c = torch.as_tensor(np.linalg.inv(poses), dtype=torch.float32)  # [n, 4, 4]
    depth_maps = torch.as_tensor(np.stack(depths), dtype=torch.float32)  # [n, H, W]
    k = intrinsics

    def mask(points: torch.Tensor) -> torch.Tensor:
        pts = points.to(torch.float32).cpu()
        seen = torch.zeros(pts.shape[0], dtype=torch.bool)
        for m, depth in zip(w2c, depth_maps):
            cam = pts @ m[:3, :3].T + m[:3, 3]  # [N, 3]
            z = cam[:, 2]
            zc = z.clamp_min(1e-6)
            u = torch.round(cam[:, 0] / zc * k.fx + k.cx)
            v = torch.round(cam[:, 1] / zc * k.fy + k.cy)
            inside = (z > 0) & (u >= 0) & (u <= k.width - 1) & (v >= 0) & (v <= k.height - 1)
            d = torch.zeros_like(z)
            d[inside] = depth[v[inside].long(), u[inside].long()]
            seen |= inside & (d > 0) & (z <= d + margin)
        return seen.to(points.device)

    return mask


def mesh_field(field: NeuralField, bounds: SceneBounds, voxel: float, mask_fn=None) -> trimesh.Trimesh:
    """Marching cubes of the field's zero level with vertex colours from the colour decoder."""
    device = field.grid.table.device
    return extract_mesh(field.sdf_metres, bounds, voxel, color_fn=field.color, mask_fn=mask_fn, device=device)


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
            depths = [dataset[i].depth for i in self.used]
            self.mask_fn = observed_mask_fn(poses, dataset.intrinsics, depths, cfg.mask_margin)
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
