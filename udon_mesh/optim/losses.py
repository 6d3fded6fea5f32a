"""Terms of the local objective L_obj (Co-SLAM ``get_sdf_loss`` and friends), with Co-SLAM's weights."""

from __future__ import annotations

import torch

from udon_mesh.config import LossConfig
from udon_mesh.data.frame import SceneBounds
from udon_mesh.map.hashgrid import HashGrid
from udon_mesh.optim.rays import RayBatch
from udon_mesh.optim.render import Rendered


def reconstruction_losses(out: Rendered, rays: RayBatch, cfg: LossConfig, truncation: float) -> dict[str, torch.Tensor]:
    """Weighted rgb, depth, SDF and free-space terms (each a scalar tensor), in Co-SLAM's form.

    - rgb: mean squared colour error over the R x 3 values, the error of a ray without depth scaled by
      ``rgb_missing_depth`` inside the square.
    - depth: mean squared depth error over rays with depth.
    - sdf: inside the truncation band |z - d| <= tr, the metric SDF s*tr should equal d - z.
    - free space: in front of the band (z < d - tr) the SDF should be +1 truncation.
    Both are means over all R x S samples, balanced by 1 - (samples in the mask) / (band + free-space samples).
    """
    valid = rays.depth > 0  # [R]
    ray_w = torch.where(valid, 1.0, cfg.rgb_missing_depth)  # [R]
    rgb = ((ray_w[:, None] * (out.rgb - rays.rgb)) ** 2).mean()
    n_valid = valid.sum().clamp_min(1)
    depth = (((out.depth - rays.depth) ** 2) * valid).sum() / n_valid

    d = rays.depth[:, None]  # [R, 1]
    front = (out.z < d - truncation) & valid[:, None]  # [R, S]
    band = ((out.z - d).abs() <= truncation) & valid[:, None]  # [R, S]
    n_all = float(out.z.numel())
    n_front, n_band = front.sum(), band.sum()
    n_masked = (n_front + n_band).clamp_min(1)
    free_space = (((out.sdf - 1.0) ** 2) * front).sum() / n_all * (1.0 - n_front / n_masked)
    sdf = ((((out.z + out.sdf * truncation) - d) ** 2) * band).sum() / n_all * (1.0 - n_band / n_masked)
    return {
        "rgb": cfg.rgb * rgb,
        "depth": cfg.depth * depth,
        "sdf": cfg.sdf * sdf,
        "free_space": cfg.free_space * free_space,
    }


def smoothness_loss(grid: HashGrid, bounds: SceneBounds, cfg: LossConfig, generator: torch.Generator) -> torch.Tensor:
    """Total variation of grid features on a random axis-aligned sub-cube of the scene (Co-SLAM ``smoothness``).

    The cube has n = ``smooth_points`` samples per side spaced h = ``smooth_spacing`` metres, lies at least
    ``smooth_margin`` inside the bounds at a uniform offset, shifted by a uniform fraction of h. Returns the weight
    times the sum over the three axes of squared differences of neighbouring features, divided by n^3.
    """
    device = grid.table.device
    n, h, margin = cfg.smooth_points, cfg.smooth_spacing, cfg.smooth_margin
    lo = torch.as_tensor(bounds.lo, dtype=torch.float32, device=device)
    extent = torch.as_tensor(bounds.extent, dtype=torch.float32, device=device)
    room = torch.clamp(extent - (n - 1) * h - 2 * margin, min=0.0)
    corner = lo + margin + room * torch.rand(3, generator=generator).to(device)  # [3]
    jitter = torch.rand(3, generator=generator).to(device) * h  # [3]
    axis = torch.arange(n, device=device, dtype=torch.float32) * h  # [n]
    gx, gy, gz = torch.meshgrid(axis, axis, axis, indexing="ij")
    pts = corner + jitter + torch.stack([gx, gy, gz], -1).reshape(-1, 3)  # [n^3, 3]
    pts = torch.minimum(pts, lo + extent)  # a scene smaller than the cube: stay inside
    feats = grid(pts).reshape(n, n, n, -1)  # [n, n, n, L*F]
    tv = (
        ((feats[1:] - feats[:-1]) ** 2).sum()
        + ((feats[:, 1:] - feats[:, :-1]) ** 2).sum()
        + ((feats[:, :, 1:] - feats[:, :, :-1]) ** 2).sum()
    )
    return cfg.smooth * tv / n**3
