"""Terms of the local objective L_obj (Co-SLAM ``get_sdf_loss`` and friends), with Co-SLAM's weights.

Rendering losses and total variation have a backend switch (``udon_mesh.optim.kernel``): the PyTorch code here is
the reference, the compiled kernel gives the same terms and gradients up to rounding, and exact zeros where a
sample is ignored. The caller picks the backend (the mapper: the kernel where its field runs compiled kernels).
"""

from __future__ import annotations

from types import ModuleType

import torch
from torch.autograd.function import once_differentiable

from udon_common.jit import kernel_threads
from udon_mesh.config import LossConfig
from udon_mesh.data.frame import SceneBounds
from udon_mesh.map.hashgrid import HashGrid
from udon_mesh.optim.kernel import kernel_for
from udon_mesh.optim.rays import RayBatch
from udon_mesh.optim.render import Rendered, integrate


class _CppRenderLosses(torch.autograd.Function):
    """The kernel's four unweighted rendering losses [4]; backward recomputes each ray's weights (no saved [R, S])."""

    @staticmethod
    def forward(ctx, sdf, rgb, z, ray_rgb, depth, truncation: float, rgb_missing: float, kernel: ModuleType):
        terms, counts = kernel.render_losses_forward(
            sdf, rgb, z, ray_rgb, depth, truncation, rgb_missing, kernel_threads()
        )
        ctx.save_for_backward(sdf, rgb, z, ray_rgb, depth, counts)
        ctx.kernel, ctx.consts = kernel, (truncation, rgb_missing)
        return terms

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_terms):
        sdf, rgb, z, ray_rgb, depth, counts = ctx.saved_tensors
        d_sdf, d_rgb = ctx.kernel.render_losses_backward(
            sdf, rgb, z, ray_rgb, depth, *ctx.consts, counts, grad_terms.tolist(), kernel_threads()
        )
        return d_sdf, d_rgb, None, None, None, None, None, None


class _CppTotalVariation(torch.autograd.Function):
    """The kernel's total variation of a feature cube; its backward is closed-form from the saved features."""

    @staticmethod
    def forward(ctx, feats, kernel: ModuleType):
        ctx.save_for_backward(feats)
        ctx.kernel = kernel
        return kernel.tv_forward(feats, kernel_threads())

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        (feats,) = ctx.saved_tensors
        return ctx.kernel.tv_backward(feats, float(grad_out), kernel_threads()), None


def total_variation(feats: torch.Tensor, backend: str = "auto") -> torch.Tensor:
    """feats [n, n, n, C] -> sum over the three axes of squared differences of neighbours (a scalar tensor)."""
    kernel = kernel_for(backend, "total variation")
    if kernel is not None and feats.device.type == "cpu" and feats.dtype == torch.float32:
        return _CppTotalVariation.apply(feats.contiguous(), kernel)
    return (
        ((feats[1:] - feats[:-1]) ** 2).sum()
        + ((feats[:, 1:] - feats[:, :-1]) ** 2).sum()
        + ((feats[:, :, 1:] - feats[:, :, :-1]) ** 2).sum()
    )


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


def rendering_losses(
    sdf: torch.Tensor,
    rgb: torch.Tensor,
    z: torch.Tensor,
    rays: RayBatch,
    cfg: LossConfig,
    truncation: float,
    backend: str = "auto",
) -> dict[str, torch.Tensor]:
    """The rays' samples sdf [R, S], rgb [R, S, 3] at depths z [R, S], rendered (``render.integrate``) and compared
    (:func:`reconstruction_losses`): the same four weighted terms, from the kernel when ``backend`` picks it."""
    kernel = kernel_for(backend, "rendering losses")
    if kernel is None or sdf.device.type != "cpu":
        return reconstruction_losses(integrate(sdf, rgb, z, truncation), rays, cfg, truncation)
    parts = (sdf, rgb, z, rays.rgb, rays.depth)
    terms = _CppRenderLosses.apply(
        *(t.to(torch.float32).contiguous() for t in parts), truncation, cfg.rgb_missing_depth, kernel
    )  # [4]: rgb, depth, sdf band, free space
    weights = (cfg.rgb, cfg.depth, cfg.sdf, cfg.free_space)
    return {name: w * t for name, w, t in zip(("rgb", "depth", "sdf", "free_space"), weights, terms.unbind())}


def smoothness_loss(
    grid: HashGrid, bounds: SceneBounds, cfg: LossConfig, generator: torch.Generator, backend: str = "auto"
) -> torch.Tensor:
    """Total variation of grid features on a random axis-aligned sub-cube of the scene (Co-SLAM ``smoothness``).

    The cube has n = ``smooth_points`` samples per side spaced h = ``smooth_spacing`` metres, lies at least
    ``smooth_margin`` inside the bounds at a uniform offset, shifted by a uniform fraction of h. Returns the weight
    times the sum over the three axes of squared differences of neighbouring features, divided by n^3 (its
    :func:`total_variation` on ``backend``).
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
    return cfg.smooth * total_variation(feats, backend) / n**3
