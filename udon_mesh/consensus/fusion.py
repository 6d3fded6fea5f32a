"""Uncertainty-weighted fusion of N agents' maps: the N-agent form of the consensus target in Eq. (7)."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from udon_mesh.consensus.weights import group_weights


def fuse_maps(
    thetas: Sequence[torch.Tensor], counters: Sequence[torch.Tensor], beta_l: float, beta_u: float
) -> torch.Tensor:
    """Fused map sum_k W_k Theta_k / sum_k W_k, float32 [P, F].

    ``thetas[k]`` [P, F] is agent k's map and ``counters[k]`` [P, F] its counters u_k (Eq. 4). The weights W_k
    are Eq. (5) with one scale and shift over all N agents' counters (``weights.group_weights``), so for
    N = 2 the result is the Eq. (7) target (W_ij + W_ji)^-1 (W_ij Theta_i + W_ji Theta_j). Every W_k >= beta_l
    > 0, so the division is safe; entries nobody observed get the plain mean.
    """
    if len(thetas) != len(counters):
        raise ValueError(f"got {len(thetas)} maps but {len(counters)} counter tensors")
    if not thetas:
        raise ValueError("fuse_maps needs at least one map")
    shape = thetas[0].shape
    for k, (theta, u) in enumerate(zip(thetas, counters)):
        if theta.shape != shape or u.shape != shape:
            raise ValueError(
                f"agent {k}: map {tuple(theta.shape)} / counters {tuple(u.shape)} do not match {tuple(shape)}"
            )
    weights = group_weights(counters, beta_l, beta_u)  # N x [P, F] float32
    num = torch.zeros(shape, dtype=torch.float32, device=thetas[0].device)  # sum_k W_k Theta_k
    den = torch.zeros_like(num)  # sum_k W_k
    for theta, w in zip(thetas, weights):
        num.addcmul_(w, theta.detach().to(num))
        den.add_(w)
    return num.div_(den)
