"""Terms of the local objective L_obj (Co-SLAM ``get_sdf_loss`` and friends), with Co-SLAM's weights."""

from __future__ import annotations

import torch

from udon_mesh.config import LossConfig
from udon_mesh.data.frame import SceneBounds
from udon_mesh.map.hashgrid import HashGrid
from udon_mesh.optim.rays import RayBatch
from udon_mesh.optim.render import Rendered


def reconstruction_losses(out: Rendered, rays: RayBatch, cfg: LossConfig, truncation: float) -> dict[str, torch.Tensor]:
    """Weighted rgb, depth, SDF and free-space terms (each a scalar tensor).

    - rgb: squared colour error per ray; rays without depth count with weight ``rgb_missing_depth``.
    - depth: squared depth error over rays with depth.
    - sdf: inside the truncation band |z - d| < tr, the metric SDF s*tr should equal d - z.
    - free space: in front of the band (z < d - tr) the SDF should be +1 truncation.
    Band/free-space masks are balanced as in Co-SLAM (weights 1 - share of samples in the mask).
    """
    valid = rays.depth > 0  # [R]
    ray_w = torch.where(valid, 1.0, cfg.rgb_missing_depth)  # [R]
    rgb = (ray_w[:, None] * (out.rgb - rays.rgb) ** 2).sum() / (3.0 * ray_w.sum())
    n_valid = valid.sum().clamp_min(1)
    depth = (((out.depth - rays.depth) ** 2) * valid).sum() / n_valid

    d = rays.depth[:, None]  # [R, 1]
    front = (out.z < d - truncation) & valid[:, None]  # [R, S]
    band = ((out.z - d).abs() <= truncation) & valid[:, None]  # [R, S]
    n_all = float(out.z.numel())
    fs_balance = 1.0 - front.sum() / n_all
    sdf_balance = 1.0 - band.sum() / n_all
    free_space = (((out.sdf - 1.0) ** 2) * front).sum() / n_all * fs_balance
    sdf = ((((out.z + out.sdf * truncation) - d) ** 2) * band).sum() / n_all * sdf_balance
    return {
        "rgb": cfg.rgb * rgb,
        "depth": cfg.depth * depth,
        "sdf": cfg.sdf * sdf,
        "free_space": cfg.free_space * free_space,
    }


def smoothness_loss(grid: HashGrid, bounds: SceneBounds, cfg: LossConfig, generator: torch.Generator) -> torch.Tensor:
    """Total variation of grid features on a random axis-aligned sub-cube of the scene (Co-SLAM ``smoothness``).

    The cube has ``smooth_points`` samples per side spaced ``smooth_spacing`` metres; its corner is uniform
    inside the bounds. Returns the weighted mean squared difference of neighbouring features.
    """
    device = grid.table.device
    n, h = cfg.smooth_points, cfg.smooth_spacing
    lo = torch.as_tensor(bounds.lo, dtype=torch.float32, device=device)
    extent = torch.as_tensor(bounds.extent, dtype=torch.float32, device=device)
    span = torch.clamp(extent - (n - 1) * h, min=0.0)
    corner = lo + span * torch.rand(3, device=device, generator=generator)  # [3]
    axis = torch.arange(n, device=device, dtype=torch.float32) * h  # [n]
    gx, gy, gz = torch.meshgrid(axis, axis, axis, indexing="ij")
    pts = corner + torch.stack([gx, gy, gz], -1).reshape(-1, 3)  # [n^3, 3]
    feats = grid(pts).reshape(n, n, n, -1)  # [n, n, n, L*F]
    tv = (
        ((feats[1:] - feats[:-1]) ** 2).mean()
        + ((feats[:, 1:] - feats[:, :-1]) ** 2).mean()
        + ((feats[:, :, 1:] - feats[:, :, :-1]) ** 2).mean()
    )
    return cfg.smooth * tv
