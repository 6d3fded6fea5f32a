"""Reference hash-grid encoding: a plain per-level gather, autograd does the backward.

The yardstick for ``udon_mesh.map.hashgrid.HashGrid`` (values, gradients and speed). It is written from the
convention in that module's docstring, independently of its code: same constructor, same table layout and
state_dict keys, so ``ref.load_state_dict(grid.state_dict())`` makes the two compute the same function.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from udon_mesh.config import GridConfig
from udon_mesh.data.frame import SceneBounds

PRIMES = (1, 2654435761, 805459861)  # Instant-NGP spatial hash


class ReferenceHashGrid(nn.Module):
    """Per-level reference of V_Theta: points [N, 3] world -> features [N, L*F]."""

    def __init__(self, cfg: GridConfig, bounds: SceneBounds, seed: int = 0) -> None:
        super().__init__()
        self.table_size = 2**cfg.log2_table_size
        finest = float(max(bounds.extent)) / cfg.voxel_size
        growth = 1.0
        if cfg.n_levels > 1:
            growth = max(1.0, (finest / cfg.base_resolution) ** (1.0 / (cfg.n_levels - 1)))
        self.resolutions = [
            int(math.floor(cfg.base_resolution * growth**level * (1.0 + 1e-9))) for level in range(cfg.n_levels)
        ]
        self.dense = [(res + 1) ** 3 <= self.table_size for res in self.resolutions]
        offsets = [0]
        for res, dense in zip(self.resolutions, self.dense):
            offsets.append(offsets[-1] + (math.ceil((res + 1) ** 3 / 8) * 8 if dense else self.table_size))
        gen = torch.Generator().manual_seed(seed)
        self.table = nn.Parameter(torch.rand(offsets[-1], cfg.n_features, generator=gen) * 2e-4 - 1e-4)  # [P, F]
        self.register_buffer("level_offsets", torch.tensor(offsets, dtype=torch.long))  # [L+1]
        self.lo = torch.tensor(bounds.lo, dtype=torch.float32)  # [3]
        self.extent = torch.tensor(bounds.extent, dtype=torch.float32)  # [3]
        self.output_dim = cfg.n_levels * cfg.n_features

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [N, 3] world metres -> [N, L*F] (level 0 first)."""
        xn = ((x.float() - self.lo.to(x.device)) / self.extent.to(x.device)).clamp(0.0, 1.0)  # [N, 3]
        corners = torch.tensor(
            [[(k >> 0) & 1, (k >> 1) & 1, (k >> 2) & 1] for k in range(8)], device=x.device
        )  # [8, 3] (x, y, z) offsets, corner k: bit 0 = x
        feats = []
        for level, res in enumerate(self.resolutions):
            pos = xn * res  # [N, 3]
            cell = torch.clamp(torch.floor(pos), max=res - 1)  # [N, 3]
            frac = pos - cell  # [N, 3]
            c = cell.long()[:, None, :] + corners  # [N, 8, 3]
            if self.dense[level]:
                idx = c[..., 0] + c[..., 1] * (res + 1) + c[..., 2] * (res + 1) ** 2  # [N, 8]
            else:
                idx = (c[..., 0] * PRIMES[0] ^ c[..., 1] * PRIMES[1] ^ c[..., 2] * PRIMES[2]) % self.table_size
            w = torch.where(corners.bool(), frac[:, None, :], 1 - frac[:, None, :])  # [N, 8, 3]
            w = (w[..., 2] * w[..., 1]) * w[..., 0]  # [N, 8]
            f = self.table[idx + self.level_offsets[level]]  # [N, 8, F]
            feats.append((w[..., None] * f).sum(dim=1))  # [N, F]
        return torch.cat(feats, dim=-1)
