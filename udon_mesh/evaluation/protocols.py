"""Evaluation protocols by name: how a reconstruction and the ground truth are meshed and culled before scoring.

- ``coslam``: the field's protocol (Co-SLAM / neural_slam_eval ``cull_mesh.py --remove_occlusion
  --virtual_cameras``): both meshes culled by the cameras' frusta, their own rendered depth (3 cm tolerance) and
  virtual cameras, a face kept when some vertex is observed; marching cubes at 0.02 m (Co-SLAM
  ``mesh.voxel_final``); every 2nd frame culls (``--skip 2``).
- ``nice-slam``: NICE-SLAM's (``src/tools/cull_mesh.py`` for the GT, ``Mesher.get_mesh`` cleaning for the
  reconstruction): frustum only, plus the scene hull and the removal of pieces under 0.2 m^2; marching cubes
  with 256 points along the longest side of the bounds (``meshing.resolution``); every frame culls.
- ``fast``: udon-mesh's quick masking, for tests and quick runs only: the reconstruction masked at marching
  cubes by sensor depth + 15 cm (a face kept only if its three vertices are valid), the GT culled by the frames'
  sensor depth; marching cubes at 0.04 m; every 5th frame. Its numbers compare only with other ``fast`` numbers.

Every protocol then scores the same way (``metrics.py``: 200k area-uniform samples per mesh, nearest-neighbour
distances, 5 cm completion threshold), optionally after ICP (``icp.py``). Details and differences from the
reference code: docs/evaluation.md. A protocol is built once per dataset and trajectory
(:func:`make_protocol`); it culls the GT and any number of reconstructions.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from functools import cached_property
from typing import TYPE_CHECKING, ClassVar

import numpy as np
import torch
import trimesh

from udon_mesh.data.frame import RGBDDataset
from udon_mesh.errors import ConfigError
from udon_mesh.evaluation.cleaning import SceneHull, faces_in_hull, large_components
from udon_mesh.evaluation.culling import coslam_cull, cull_mesh, frustum_cull, keep_faces, subdivide
from udon_mesh.evaluation.meshing import MaskFn, extract_mesh
from udon_mesh.evaluation.observed import depth_points, observed_mask_fn
from udon_mesh.evaluation.virtual_cameras import load_virtual_cameras, place_virtual_cameras

if TYPE_CHECKING:
    from udon_mesh.evaluation.evaluate import EvalConfig
    from udon_mesh.map.field import NeuralField

NICE_SLAM_RESOLUTION = 256  # grid points along the longest side (NICE-SLAM meshing.resolution)
NICE_SLAM_PADDING_M = 0.05  # NICE-SLAM pads the marching-cubes bounds by 5 cm on every side
HULL_POINTS_PER_FRAME = 1024  # depth points per frame for NICE-SLAM's scene hull (it is convex: few suffice)
FAST_VOXEL = 0.04  # metres: the fast protocol's marching-cubes spacing (also of frame-less meshes)


def mesh_field(field: NeuralField, bounds, voxel: float, mask_fn: MaskFn | None = None) -> trimesh.Trimesh:
    """Marching cubes of the field's zero level over ``bounds`` with vertex colours from the colour decoder."""
    device = field.grid.table.device
    return extract_mesh(field.sdf_metres, bounds, voxel, color_fn=field.color, mask_fn=mask_fn, device=device)


class Protocol(ABC):
    """Culls the GT and reconstructions of one dataset and trajectory (``frames``, every ``stride``-th used)."""

    name: ClassVar[str]
    caption: ClassVar[str]  # one sentence for tables
    default_stride: ClassVar[int]  # every k-th frame culls, unless EvalConfig.cull_stride says otherwise

    def __init__(self, cfg: EvalConfig, dataset: RGBDDataset, frames: Sequence[int]) -> None:
        self.cfg, self.dataset = cfg, dataset
        self.frames = list(frames)[:: cfg.cull_stride or self.default_stride]  # frames used for culling
        if not self.frames:
            raise ConfigError("the evaluated trajectory has no frames; pick a frame range that holds some")
        self.poses = dataset.poses()[self.frames]  # [n, 4, 4]
        self.intrinsics = dataset.intrinsics

    @cached_property
    def depths(self) -> list[np.ndarray]:
        """[H, W] depth maps of the culling frames (loaded on first use)."""
        return [self.dataset[i].depth for i in self.frames]

    @property
    def mesh_voxel(self) -> float:
        """Marching-cubes spacing in metres: EvalConfig.mesh_voxel, else the protocol's."""
        return self.cfg.mesh_voxel or self.default_voxel()

    @abstractmethod
    def default_voxel(self) -> float:
        """The protocol's marching-cubes spacing for this dataset, metres."""

    @abstractmethod
    def cull_gt(self, gt: trimesh.Trimesh) -> trimesh.Trimesh:
        """The part of the ground-truth mesh that is scored."""

    @abstractmethod
    def cull_reconstruction(self, mesh: trimesh.Trimesh) -> trimesh.Trimesh:
        """The part of a finished reconstruction mesh (of this project or any other system) that is scored."""

    def mesh(self, field: NeuralField) -> trimesh.Trimesh:
        """The field meshed at the protocol's spacing over the scene bounds, then culled."""
        return self.cull_reconstruction(mesh_field(field, self.dataset.bounds, self.mesh_voxel))


class CoSlamProtocol(Protocol):
    name = "coslam"
    caption = (
        "Co-SLAM / neural_slam_eval culling of reconstruction and GT (camera frusta, each mesh's own "
        "rendered depth within 3 cm, virtual cameras; a face kept if any vertex is observed)"
    )
    default_stride = 2  # neural_slam_eval cull_mesh.py --skip 2

    @cached_property
    def virtual_poses(self) -> np.ndarray:
        """[m, 4, 4] virtual cameras: EvalConfig.virtual_camera_dir's, else placed automatically."""
        if self.cfg.virtual_camera_dir is not None:
            return load_virtual_cameras(self.cfg.virtual_camera_dir)
        return place_virtual_cameras(
            self.poses, self.intrinsics, self.depths, self.dataset.bounds, self.cfg.virtual_cameras
        )

    def default_voxel(self) -> float:
        return 0.02  # Co-SLAM configs: mesh.voxel_final

    def cull_gt(self, gt: trimesh.Trimesh) -> trimesh.Trimesh:
        return coslam_cull(
            gt, self.poses, self.intrinsics, self.virtual_poses, self.cfg.occlusion_eps, max_edge=self.cfg.gt_max_edge
        )

    def cull_reconstruction(self, mesh: trimesh.Trimesh) -> trimesh.Trimesh:
        return coslam_cull(mesh, self.poses, self.intrinsics, self.virtual_poses, self.cfg.occlusion_eps)


class NiceSlamProtocol(Protocol):
    name = "nice-slam"
    caption = (
        "NICE-SLAM culling (GT: camera frusta; reconstruction: scene hull, camera frusta and pieces under "
        "0.2 m² removed; no occlusion test)"
    )
    default_stride = 1  # NICE-SLAM culls with every frame of the trajectory

    @cached_property
    def hull(self) -> SceneHull:
        points = depth_points(self.poses, self.intrinsics, self.depths, HULL_POINTS_PER_FRAME)  # [M, 3]
        return SceneHull(np.concatenate([self.poses[:, :3, 3], points]))

    def default_voxel(self) -> float:
        longest = float(self.dataset.bounds.extent.max()) + 2 * NICE_SLAM_PADDING_M
        return longest / (NICE_SLAM_RESOLUTION - 1)

    def cull_gt(self, gt: trimesh.Trimesh) -> trimesh.Trimesh:
        return frustum_cull(subdivide(gt, self.cfg.gt_max_edge), self.poses, self.intrinsics)

    def cull_reconstruction(self, mesh: trimesh.Trimesh) -> trimesh.Trimesh:
        if len(mesh.faces) == 0:
            return mesh
        mesh = frustum_cull(keep_faces(mesh, faces_in_hull(mesh, self.hull)), self.poses, self.intrinsics)
        return keep_faces(mesh, large_components(mesh)) if len(mesh.faces) else mesh


class FastProtocol(Protocol):
    name = "fast"
    caption = (
        "udon-mesh's quick masking (reconstruction masked at marching cubes by sensor depth + 15 cm, GT "
        "culled by sensor depth); comparable only with other `fast` scores, not with published numbers"
    )
    default_stride = 5

    @cached_property
    def mask_fn(self) -> MaskFn | None:
        """Points [N, 3] -> [N] bool, observed by the frames' sensor depth (None: EvalConfig.mask_unobserved off)."""
        if not self.cfg.mask_unobserved:
            return None
        return observed_mask_fn(self.poses, self.intrinsics, self.depths, self.cfg.mask_margin)

    def default_voxel(self) -> float:
        return FAST_VOXEL

    def cull_gt(self, gt: trimesh.Trimesh) -> trimesh.Trimesh:
        return cull_mesh(
            gt,
            self.poses,
            self.intrinsics,
            depth_fn=lambda j: self.depths[j],
            mode="frustum+occlusion",
            max_edge=self.cfg.gt_max_edge,
        )

    def mesh(self, field: NeuralField) -> trimesh.Trimesh:
        """Marching cubes masked on the grid: a face is kept only if both grid ends of its vertices' edges are."""
        return mesh_field(field, self.dataset.bounds, self.mesh_voxel, self.mask_fn)

    def cull_reconstruction(self, mesh: trimesh.Trimesh) -> trimesh.Trimesh:
        """A finished mesh has no grid: the mask is applied to its vertices (a face kept if all three are valid)."""
        if self.mask_fn is None or len(mesh.faces) == 0:
            return mesh
        valid = self.mask_fn(torch.as_tensor(np.asarray(mesh.vertices), dtype=torch.float32)).numpy()  # [V]
        return keep_faces(mesh, valid[mesh.faces].all(axis=1))


PROTOCOL_CLASSES: dict[str, type[Protocol]] = {c.name: c for c in (CoSlamProtocol, NiceSlamProtocol, FastProtocol)}
PROTOCOLS = tuple(PROTOCOL_CLASSES)  # ("coslam", "nice-slam", "fast")


def check_protocol(name: str) -> str:
    """``name`` if it names a protocol, else a ConfigError listing them."""
    if name not in PROTOCOL_CLASSES:
        raise ConfigError(
            f"unknown evaluation protocol {name!r}; use one of: {', '.join(PROTOCOLS)} (docs/evaluation.md)"
        )
    return name


def protocol_caption(name: str) -> str:
    """The line a table prints under its metrics: which protocol scored them."""
    return f"Scored under the `{check_protocol(name)}` protocol: {PROTOCOL_CLASSES[name].caption}."


def make_protocol(cfg: EvalConfig, dataset: RGBDDataset, frames: Sequence[int]) -> Protocol:
    """The protocol ``cfg.protocol`` for ``dataset`` and the evaluated trajectory ``frames``."""
    return PROTOCOL_CLASSES[check_protocol(cfg.protocol)](cfg, dataset, frames)
