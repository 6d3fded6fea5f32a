"""The neural field: hash grid V_Theta + one-blob gamma + frozen decoders -> SDF and colour at world points."""

from __future__ import annotations

import torch
from torch import nn

from udon_mesh.config import MapConfig
from udon_mesh.data.frame import SceneBounds
from udon_mesh.map.decoders import Decoders
from udon_mesh.map.hashgrid import HashGrid


class NeuralField(nn.Module):
    """F_tau(gamma(x), V_Theta(x)) -> (s, h); F_phi(gamma(x), h) -> rgb. Only ``grid.table`` is learned."""

    def __init__(self, cfg: MapConfig, bounds: SceneBounds, decoders: Decoders, seed: int = 0) -> None:
        super().__init__()
        self.cfg = cfg
        self.bounds = bounds
        self.grid = HashGrid(cfg.grid, bounds, seed=seed)
        self.decoders = decoders
        self.truncation = cfg.render.truncation

    def forward(self, x: torch.Tensor, with_color: bool = True):
        """x [N, 3] world metres -> (s [N] SDF in truncation units, rgb [N, 3] or None)."""
        x = x.detach()
        feats = self.grid(x)  # [N, L*F]
        return self.decoders(self.grid.normalize(x), feats, with_color=with_color)  # xn [N, 3] in [0, 1]

    def compiled(self, device: torch.device | str) -> bool:
        """Whether both the grid and the decoders run compiled CPU kernels for tensors on ``device``."""
        return self.grid.backend_for(device) == "cpp" and self.decoders.backend_for(device) == "cpp"

    @torch.no_grad()
    def sdf_metres(self, x: torch.Tensor) -> torch.Tensor:
        """x [N, 3] -> SDF [N] in metres (positive in free space), for meshing."""
        return self(x, with_color=False)[0] * self.truncation

    @torch.no_grad()
    def color(self, x: torch.Tensor) -> torch.Tensor:
        """x [N, 3] -> rgb [N, 3] in [0, 1]."""
        return self(x)[1]
