"""One-blob encoding gamma(x) (Mueller et al., "Neural Importance Sampling"; Co-SLAM uses 16 bins)."""

from __future__ import annotations

import torch
from torch import nn


class OneBlob(nn.Module):
    """Encode each normalised coordinate in [0, 1] as a Gaussian blob over ``n_bins`` bins.

    Input x_norm [N, 3] in [0, 1] -> [N, 3 * n_bins]; axis-major (all bins of x, then y, then z).
    Bin k has centre (k + 0.5) / n_bins; the blob's standard deviation is one bin width.
    """

    def __init__(self, n_bins: int = 16) -> None:
        super().__init__()
        self.n_bins = n_bins
        self.output_dim = 3 * n_bins
        centres = (torch.arange(n_bins, dtype=torch.float32) + 0.5) / n_bins  # [K]
        self.register_buffer("centres", centres, persistent=False)
        self.sigma = 1.0 / n_bins

    def forward(self, x_norm: torch.Tensor) -> torch.Tensor:
        d = x_norm[:, :, None] - self.centres  # [N, 3, K]
        return torch.exp(-0.5 * (d / self.sigma) ** 2).reshape(x_norm.shape[0], self.output_dim)  # [N, 3K]
