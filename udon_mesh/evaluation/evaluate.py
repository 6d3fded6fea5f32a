"""Mesh a field (or take any mesh) and score it the paper's way (Artifacts, Holes, Completion ratio) against the
ground truth, under a named evaluation protocol (``protocols.py``, docs/evaluation.md).

The protocol decides what is compared: how the field is meshed and which parts of the reconstruction and of the
GT mesh are culled to what the evaluated trajectory could observe. For several agents, "the evaluated
trajectory" is the whole team's trajectory: every agent's map is scored against the scene the team observed, as
in the paper's tables. The culled GT, the virtual cameras and the masks are computed once per :class:`Scorer`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import trimesh

from udon_mesh.data.frame import RGBDDataset
from udon_mesh.errors import ConfigError
from udon_mesh.evaluation.icp import IcpResult, icp
from udon_mesh.evaluation.metrics import reconstruction_metrics
from udon_mesh.evaluation.protocols import check_protocol, make_protocol
from udon_mesh.map.field import NeuralField


@dataclass(frozen=True)
class EvalConfig:
    """How meshes are extracted, culled and scored (docs/evaluation.md)."""

    protocol: str = "coslam"  # evaluation protocol: "coslam", "nice-slam" or "fast" (docs/evaluation.md)
    # marching-cubes spacing, metres; None: the protocol's (coslam 0.02, Co-SLAM mesh.voxel_final; nice-slam
    # 256 points along the longest side, NICE-SLAM meshing.resolution; fast 0.04)
    mesh_voxel: float | None = None
    n_samples: int = 200_000  # surface samples per mesh (NICE-SLAM / neural_slam_eval eval_recon.py)
    threshold: float = 0.05  # completion-ratio distance, metres (paper and eval_recon.py: 5 cm)
    cull_gt: bool = True  # cull the GT by the protocol's rule; False: score against the whole GT mesh
    # every k-th frame of the trajectory culls; None: the protocol's (coslam 2, neural_slam_eval cull_mesh.py
    # --skip; nice-slam 1, every frame as NICE-SLAM; fast 5)
    cull_stride: int | None = None
    # ICP-align the culled reconstruction to the culled GT before scoring (eval_recon.py does by default; our
    # maps are made with GT poses, where alignment can only hide errors, hence off)
    align: bool = False
    virtual_cameras: int = 8  # coslam: automatically placed virtual camera positions, 5 views each; 0: none
    # coslam: folder of <k>.txt virtual camera poses (neural_slam_eval's eval_data); replaces the automatic ones
    virtual_camera_dir: str | None = None
    occlusion_eps: float = 0.03  # coslam: metres behind the rendered surface still observed (cull_mesh.py --eps)
    # every protocol: GT faces are bisected to edges of at most this many metres before culling, so a large face
    # is culled in parts (no effect on dense GT meshes such as Replica's, which the reference culls as they are)
    gt_max_edge: float = 0.05
    mask_unobserved: bool = True  # fast: mask the reconstruction by what the frames' sensor depth observed
    mask_margin: float = 0.15  # fast: metres behind a measured surface that still count as observed
    seed: int = 0  # surface-sampling seed

    def __post_init__(self) -> None:
        check_protocol(self.protocol)
        positive = {
            "mesh_voxel": self.mesh_voxel,
            "threshold": self.threshold,
            "gt_max_edge": self.gt_max_edge,
            "occlusion_eps": self.occlusion_eps,
        }
        bad = [k for k, v in positive.items() if v is not None and not v > 0]
        if bad:
            raise ConfigError(f"evaluation setting {bad[0]} must be > 0 metres, got {positive[bad[0]]}")
        if self.n_samples < 1:
            raise ConfigError(f"n_samples (--samples) must be >= 1, got {self.n_samples}")
        if self.cull_stride is not None and self.cull_stride < 1:
            raise ConfigError(f"cull_stride must be >= 1 (every k-th frame culls), got {self.cull_stride}")
        if self.virtual_cameras < 0:
            raise ConfigError(f"virtual_cameras must be >= 0 positions, got {self.virtual_cameras}")


class Scorer:
    """Scores meshes and fields against one dataset and trajectory under ``cfg.protocol``.

    ``indices``: the evaluated trajectory (frames of the dataset). ``gt``: the ground-truth mesh (default: the
    dataset's). Metrics are None without a GT mesh.
    """

    def __init__(
        self, dataset: RGBDDataset, indices: Sequence[int], cfg: EvalConfig, gt: trimesh.Trimesh | None = None
    ) -> None:
        self.dataset, self.cfg = dataset, cfg
        self.protocol = make_protocol(cfg, dataset, indices)
        gt = gt if gt is not None else dataset.gt_mesh()
        self.gt = None
        if gt is not None:
            self.gt = self.protocol.cull_gt(gt) if cfg.cull_gt else gt

    def mesh(self, field: NeuralField) -> trimesh.Trimesh:
        """The protocol's mesh of ``field``, culled."""
        return self.protocol.mesh(field)

    def cull(self, mesh: trimesh.Trimesh) -> trimesh.Trimesh:
        """The protocol's culling of a finished mesh (from a file, this project's or another system's)."""
        return self.protocol.cull_reconstruction(mesh)

    def evaluate(self, mesh: trimesh.Trimesh) -> tuple[dict | None, IcpResult | None]:
        """(metrics, ICP result) of an already culled ``mesh``; the ICP result is None unless ``cfg.align``."""
        if self.gt is None:
            return None, None
        c = self.cfg
        found = None
        if c.align and len(mesh.faces):
            found = icp(np.asarray(mesh.vertices), np.asarray(self.gt.vertices))
            mesh = mesh.copy()
            mesh.apply_transform(found.transform)
        return reconstruction_metrics(mesh, self.gt, n_samples=c.n_samples, threshold=c.threshold, seed=c.seed), found

    def metrics(self, mesh: trimesh.Trimesh) -> dict | None:
        """Metrics of an already culled ``mesh`` (see :meth:`evaluate`)."""
        return self.evaluate(mesh)[0]

    def score(self, field: NeuralField) -> tuple[trimesh.Trimesh, dict | None]:
        """(culled mesh, metrics or None) of ``field``."""
        mesh = self.mesh(field)
        return mesh, self.metrics(mesh)


def evaluate_field(
    field: NeuralField, dataset: RGBDDataset, indices: Sequence[int], cfg: EvalConfig
) -> tuple[trimesh.Trimesh, dict | None]:
    """Mesh ``field`` and score it against the GT culled to ``indices`` (see :class:`Scorer`)."""
    return Scorer(dataset, indices, cfg).score(field)
