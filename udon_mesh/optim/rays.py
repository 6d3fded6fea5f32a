"""Camera rays of RGB-D pixels and the sample depths along them (Co-SLAM's sampling recipe)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from udon_common.jit import kernel_threads
from udon_mesh.config import RenderConfig
from udon_mesh.data.frame import Frame
from udon_mesh.optim.kernel import kernel_for


@dataclass
class RayBatch:
    """R rays with their measurements. Directions have unit camera-z, so a sample at t lies at depth t."""

    origins: torch.Tensor  # [R, 3] world
    dirs: torch.Tensor  # [R, 3] world, camera-z component 1
    rgb: torch.Tensor  # [R, 3] in [0, 1]
    depth: torch.Tensor  # [R] metres, 0 = missing

    def __len__(self) -> int:
        return self.origins.shape[0]

    def index(self, idx: torch.Tensor) -> RayBatch:
        return RayBatch(self.origins[idx], self.dirs[idx], self.rgb[idx], self.depth[idx])

    @staticmethod
    def cat(batches: list[RayBatch]) -> RayBatch:
        return RayBatch(*(torch.cat([getattr(b, f) for b in batches]) for f in ("origins", "dirs", "rgb", "depth")))


def frame_rays(frame: Frame, device: torch.device | str = "cpu") -> RayBatch:
    """Every pixel of ``frame`` as a ray, row-major (pixel v*W + u)."""
    k = frame.intrinsics
    v, u = np.meshgrid(np.arange(k.height), np.arange(k.width), indexing="ij")  # [H, W]
    cam = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u, dtype=np.float64)], -1)  # [H, W, 3]
    rot, trans = frame.c2w[:3, :3], frame.c2w[:3, 3]
    dirs = cam.reshape(-1, 3) @ rot.T  # [H*W, 3]
    origins = np.broadcast_to(trans, dirs.shape)
    return RayBatch(
        origins=torch.as_tensor(np.ascontiguousarray(origins), dtype=torch.float32, device=device),
        dirs=torch.as_tensor(dirs, dtype=torch.float32, device=device),
        rgb=torch.as_tensor(frame.rgb.reshape(-1, 3), dtype=torch.float32, device=device),
        depth=torch.as_tensor(frame.depth.reshape(-1), dtype=torch.float32, device=device),
    )


def sample_depths(
    depth: torch.Tensor, cfg: RenderConfig, generator: torch.Generator | None = None, backend: str = "auto"
) -> torch.Tensor:
    """Sorted sample depths [R, S] with S = n_stratified + n_surface (Co-SLAM ``render_rays``, perturb on).

    ``n_stratified`` evenly spaced depths over [near, far] and ``n_surface`` evenly spaced within
    +-``surface_range`` of the measured depth (rays without depth: over [near, far] too), sorted; then every sample
    moves to a uniform point of its interval between the midpoints to its neighbours. ``backend``
    (``udon_mesh.optim.kernel``): the kernel gives the same bits from the same random numbers.
    """
    n_rays, device = depth.shape[0], depth.device
    span = torch.linspace(cfg.near, cfg.far, cfg.n_surface, device=device)  # [S2]
    offsets = torch.linspace(-cfg.surface_range, cfg.surface_range, cfg.n_surface, device=device)  # [S2]
    strat = torch.linspace(cfg.near, cfg.far, cfg.n_stratified, device=device)  # [S1]
    u = torch.rand(n_rays, cfg.n_stratified + cfg.n_surface, generator=generator)  # [R, S] on the CPU: the
    # generator is a CPU one whatever the device, so every device and backend gets the same numbers
    kernel = kernel_for(backend, "sample depths")
    if kernel is not None and device.type == "cpu" and depth.dtype == torch.float32:
        return kernel.sample_depths(depth.contiguous(), strat, offsets, span, u, kernel_threads())
    z_surf = torch.where((depth > 0)[:, None], depth[:, None] + offsets, span)  # [R, S2]
    z, _ = torch.sort(torch.cat([strat.expand(n_rays, -1), z_surf], dim=1), dim=1)  # [R, S]
    mids = 0.5 * (z[:, 1:] + z[:, :-1])  # [R, S-1]
    lower = torch.cat([z[:, :1], mids], dim=1)
    upper = torch.cat([mids, z[:, -1:]], dim=1)
    return lower + (upper - lower) * u.to(device)
