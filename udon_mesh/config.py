"""Typed configuration of one agent's map and its training (built once, passed down).

Every default names its source. Co-SLAM = Wang et al., CVPR 2023 (configs/Replica, configs/ScanNet);
UDON = the paper in ``shared/seed/udon_paper.tex`` and its authors' configs.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace


@dataclass(frozen=True)
class GridConfig:
    """Multi-resolution hash grid V_Theta (Instant-NGP encoding as used by Co-SLAM)."""

    n_levels: int = 16  # Co-SLAM: 16 levels
    n_features: int = 2  # Co-SLAM: 2 features per level
    log2_table_size: int = 16  # Co-SLAM `hash_size: 16`
    base_resolution: int = 16  # Co-SLAM / tcnn base resolution
    voxel_size: float = 0.02  # metres; finest resolution = extent / voxel (Co-SLAM Replica 0.02, ScanNet 0.04)
    backend: str = "auto"  # "auto" | "cpp" (compiled CPU kernel) | "torch" (pure PyTorch, any device)


@dataclass(frozen=True)
class DecoderConfig:
    """Frozen geometry and colour decoders F_tau, F_phi (Co-SLAM `ColorSDFNet_v2`)."""

    oneblob_bins: int = 16  # Co-SLAM one-blob, 16 bins per axis
    hidden: int = 32  # Co-SLAM hidden_dim 32
    geo_features: int = 15  # Co-SLAM geo_feat_dim 15
    path: str | None = None  # None: the packaged udon_mesh/assets/decoders.pt
    backend: str = "auto"  # "auto" | "cpp" (one-blob + both decoders fused in a compiled CPU kernel, frozen
    #                        decoders only) | "torch" (pure PyTorch, any device; the reference, and trains decoders)


@dataclass(frozen=True)
class RenderConfig:
    """Ray sampling and SDF-to-weight conversion (Co-SLAM `render_rays`, `sdf2weights`)."""

    n_stratified: int = 32  # Co-SLAM n_samples_d
    n_surface: int = 11  # Co-SLAM n_importance (samples near the measured depth)
    surface_range: float = 0.1  # metres either side of the depth for the surface samples (Co-SLAM range_d)
    truncation: float = 0.1  # metres (Co-SLAM training.trunc)
    near: float = 0.0  # metres; stratified samples start here
    far_margin: float = 0.3  # metres beyond the max depth of the batch for rays without depth


@dataclass(frozen=True)
class LossConfig:
    """Loss weights of L_obj (Co-SLAM Replica config)."""

    rgb: float = 5.0
    depth: float = 0.1
    sdf: float = 1000.0
    free_space: float = 10.0
    smooth: float = 1e-6
    smooth_points: int = 16  # samples per side of the random TV sub-cube (Co-SLAM smooth_pts 32; 16 on CPU)
    smooth_spacing: float = 0.1  # metres between sub-cube samples (Co-SLAM smooth_vox 0.1)
    smooth_every: int = 1  # apply the smoothness term every k-th step
    rgb_missing_depth: float = 0.1  # relative rgb weight for pixels without depth


@dataclass(frozen=True)
class MapperConfig:
    """One agent's mapping optimiser and data sampling."""

    lr: float = 0.01  # Co-SLAM Adam lr for the grid
    betas: tuple[float, float] = (0.9, 0.99)  # Co-SLAM
    eps: float = 1e-15  # Co-SLAM
    rays_per_step: int = 2048  # rays per primal step (Co-SLAM n_rays_h uses 2048)
    current_frame_fraction: float = 0.25  # share of each batch drawn from the newest frame
    keyframe_every: int = 5  # Co-SLAM: every 5th frame becomes a keyframe
    keyframe_pixel_fraction: float = 0.05  # Co-SLAM: 5% of a keyframe's pixels are kept
    steps_per_frame: int = 10  # primal steps spent on each newly arrived frame (B in Algorithm 1)
    seed: int = 0
    device: str = "cpu"


@dataclass(frozen=True)
class MapConfig:
    """Everything that defines one agent's map and how it is trained."""

    grid: GridConfig = field(default_factory=GridConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    mapper: MapperConfig = field(default_factory=MapperConfig)


def map_config_with(decoders: str | None = None, rays_per_step: int | None = None, **mapper: object) -> MapConfig:
    """The default MapConfig with the options every CLI exposes: a decoder file, rays per step, and any
    other ``MapperConfig`` field (device, seed, ...). ``None`` keeps the default."""
    base = MapConfig()
    changes = {k: v for k, v in mapper.items() if v is not None}
    if rays_per_step is not None:
        changes["rays_per_step"] = rays_per_step
    return replace(base, decoder=replace(base.decoder, path=decoders), mapper=replace(base.mapper, **changes))
