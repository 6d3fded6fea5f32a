"""Typed configuration of one agent's map and its training (built once, passed down).

Every default names its source. Co-SLAM = Wang et al., CVPR 2023 (configs/Replica, configs/ScanNet);
UDON = the paper in ``shared/seed/udon_paper.tex`` and its authors' configs.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class GridConfig:
    """Multi-resolution hash grid V_Theta (Instant-NGP encoding as used by Co-SLAM)."""

    n_levels: int = 16  # resolution levels (Co-SLAM: 16)
    n_features: int = 2  # features per level (Co-SLAM: 2)
    log2_table_size: int = 16  # entries per level table, as a power of two (Co-SLAM hash_size: 16)
    base_resolution: int = 16  # coarsest resolution (Co-SLAM / tcnn: 16)
    voxel_size: float = 0.02  # metres; finest resolution = extent / voxel (Co-SLAM Replica 0.02, ScanNet 0.04)
    backend: str = "auto"  # auto (compiled CPU kernel when it builds), cpp (that kernel) or torch (any device)


@dataclass(frozen=True)
class DecoderConfig:
    """Frozen geometry and colour decoders F_tau, F_phi (Co-SLAM `ColorSDFNet_v2`)."""

    oneblob_bins: int = 16  # one-blob bins per axis (Co-SLAM: 16)
    hidden: int = 32  # hidden units of both decoders (Co-SLAM hidden_dim: 32)
    geo_features: int = 15  # geometry features passed to the colour decoder (Co-SLAM geo_feat_dim: 15)
    path: str | None = None  # decoder file (tools/pretrain_decoders.py); unset: the packaged assets/decoders.pt
    backend: str = "auto"  # auto (the fused CPU kernel for frozen decoders), cpp (that kernel) or torch (any; trains)


@dataclass(frozen=True)
class RenderConfig:
    """Ray sampling and SDF-to-weight conversion (Co-SLAM `render_rays`, `sdf2weights`)."""

    n_stratified: int = 32  # stratified samples per ray (Co-SLAM n_samples_d)
    n_surface: int = 11  # samples near the measured depth (Co-SLAM n_importance)
    surface_range: float = 0.1  # metres either side of the depth for the surface samples (Co-SLAM range_d)
    truncation: float = 0.1  # metres (Co-SLAM training.trunc)
    near: float = 0.0  # metres; the stratified samples span [near, far] (Co-SLAM cam.near 0)
    far: float = 5.0  # metres (Co-SLAM Replica cam.far 5; ScanNet 8)


@dataclass(frozen=True)
class LossConfig:
    """Loss weights of L_obj (Co-SLAM Replica config)."""

    rgb: float = 5.0  # colour loss weight (Co-SLAM Replica rgb_weight)
    depth: float = 0.1  # depth loss weight (Co-SLAM depth_weight)
    sdf: float = 1000.0  # SDF loss weight near the surface (Co-SLAM sdf_weight)
    free_space: float = 10.0  # free-space loss weight (Co-SLAM fs_weight)
    smooth: float = 1e-6  # smoothness (TV) loss weight (Co-SLAM smooth_weight)
    smooth_points: int = 32  # samples per side of the random TV sub-cube (Co-SLAM smooth_pts 32)
    smooth_spacing: float = 0.1  # metres between sub-cube samples (Co-SLAM smooth_vox 0.1)
    smooth_margin: float = 0.05  # metres the sub-cube keeps from the scene bounds (Co-SLAM smooth_margin 0.05)
    smooth_every: int = 1  # apply the smoothness term every k-th step
    # rgb weight of pixels without depth, inside the squared error. Co-SLAM's configs say 0.05 (Replica) or 0.0
    # (ScanNet), but its code writes that into a boolean mask, where it becomes 1: every pixel counts fully
    rgb_missing_depth: float = 1.0


@dataclass(frozen=True)
class MapperConfig:
    """One agent's mapping optimiser and data sampling."""

    lr: float = 0.01  # Adam learning rate of the grid (Co-SLAM)
    betas: tuple[float, float] = (0.9, 0.99)  # Adam betas (Co-SLAM)
    eps: float = 1e-15  # Adam epsilon (Co-SLAM)
    rays_per_step: int = 2048  # rays per primal step (Co-SLAM n_rays_h)
    min_current_rays: int = 100  # a step adds max(rays_per_step // keyframes, this) newest-frame rays to its
    # rays_per_step keyframe rays (Co-SLAM mapping.min_pixels_cur); before the first keyframe: rays_per_step of it
    keyframe_every: int = 5  # every k-th frame becomes a keyframe (Co-SLAM: 5)
    keyframe_pixel_fraction: float = 0.05  # share of a keyframe's pixels kept (Co-SLAM: 5 %)
    seed: int = 0  # ray-sampling seed (set by the drivers: team seed * 1000 + agent id)
    device: str = "cpu"  # torch device of the map (set by the drivers: --device)

    def __post_init__(self) -> None:
        for name in ("rays_per_step", "keyframe_every", "min_current_rays"):
            if isinstance(getattr(self, name), bool) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {getattr(self, name)}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0 (Co-SLAM 0.01), got {self.lr}")
        if not 0.0 < self.keyframe_pixel_fraction <= 1.0:
            raise ValueError(f"keyframe_pixel_fraction must be in (0, 1], got {self.keyframe_pixel_fraction}")


@dataclass(frozen=True)
class MapConfig:
    """Everything that defines one agent's map and how it is trained."""

    grid: GridConfig = field(default_factory=GridConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    mapper: MapperConfig = field(default_factory=MapperConfig)
