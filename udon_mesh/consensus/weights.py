"""Uncertainty weights, Eq. (5): counters u (Eq. 4) -> diagonal weights in [beta_l, beta_u].

Float math: float32 tensors (like Theta). Counters are converted to float32, exact up to 2^24 updates per
parameter; the scalars epsilon and zeta are Python floats (float64) from the extremes of the summed counters.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch


def weight_scale(u_sum: torch.Tensor, beta_l: float, beta_u: float) -> tuple[float, float]:
    """Common scale epsilon and shift zeta of Eq. (5) for the summed counters ``u_sum`` (any shape).

    Regular case: epsilon = (beta_u - beta_l) / (max - min), zeta = beta_l - epsilon * min.
    Degenerate case max(u_sum) = min(u_sum) = s (Eq. 5 divides by zero there): s > 0 maps [0, s] onto
    [beta_l, beta_u] (epsilon = (beta_u - beta_l) / s, zeta = beta_l), which keeps the proportions between
    the agents; s = 0 (nobody observed anything) gives every weight beta_l, like the unobserved entries of
    the regular case.
    """
    if u_sum.numel() == 0:
        return 0.0, float(beta_l)
    lo_t, hi_t = torch.aminmax(u_sum)
    return scale_of_range(float(lo_t), float(hi_t), beta_l, beta_u)


def scale_of_range(lo: float, hi: float, beta_l: float, beta_u: float) -> tuple[float, float]:
    """:func:`weight_scale` given the smallest and largest summed counter."""
    if hi > lo:
        eps = (beta_u - beta_l) / (hi - lo)
        return eps, beta_l - eps * lo
    if hi > 0:
        return (beta_u - beta_l) / hi, float(beta_l)
    return 0.0, float(beta_l)


def _scale_in_place(w: torch.Tensor, eps: float, zeta: float, beta_l: float, beta_u: float) -> torch.Tensor:
    """w <- clamp(epsilon * w + zeta, beta_l, beta_u).

    The clamp matters where min(u_sum) > 0: an agent whose own counter is below min(u_sum) would otherwise
    get a weight below beta_l (or negative); it also absorbs float rounding at the ends of the range.
    """
    return w.mul_(eps).add_(zeta).clamp_(beta_l, beta_u)


def uncertainty_weights(
    u_i: torch.Tensor, u_j: torch.Tensor, beta_l: float, beta_u: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. (5): the pair (W_ij, W_ji) for agents i, j from their counters u_i, u_j ([P, F], non-negative).

    Returns the diagonals of W_ij, W_ji as float32 tensors shaped like ``u_i``, each in [beta_l, beta_u];
    more observations -> larger weight (more trust).
    """
    w_ij, w_ji = group_weights((u_i, u_j), beta_l, beta_u)
    return w_ij, w_ji


def group_weights(counters: Sequence[torch.Tensor], beta_l: float, beta_u: float) -> list[torch.Tensor]:
    """Eq. (5) over N agents: one epsilon, zeta from u_sum = sum_k u_k, then W_k = epsilon * u_k + zeta.

    With N = 2 this is :func:`uncertainty_weights`.
    """
    if not counters:
        raise ValueError("need the counters of at least one agent")
    if not 0 < beta_l <= beta_u:
        raise ValueError(f"need 0 < beta_l <= beta_u, got beta_l={beta_l!r}, beta_u={beta_u!r}")
    shape = counters[0].shape
    for u in counters[1:]:
        if u.shape != shape:
            raise ValueError(f"counter shapes differ: {tuple(shape)} vs {tuple(u.shape)}")
    weights = [u.to(torch.float32, copy=True) for u in counters]  # N x [P, F], scaled in place below
    u_sum = weights[0].clone() if len(weights) == 1 else weights[0] + weights[1]  # exact below 2^24
    for w in weights[2:]:
        u_sum += w
    eps, zeta = weight_scale(u_sum, beta_l, beta_u)
    del u_sum
    return [_scale_in_place(w, eps, zeta, beta_l, beta_u) for w in weights]
