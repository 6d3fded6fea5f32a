"""The contract between a consensus agent and its local map optimiser.

A consensus agent (``udon_mesh.consensus``) never renders or samples rays; it asks its
:class:`LocalProblem` for primal steps and supplies a :class:`ConsensusTerm` whose value and gradient are
closed-form in Theta. The problem adds that gradient to the autograd gradient of L_obj, so the whole
objective is differentiated exactly once per step, and counts uncertainty (Eq. 4) from the L_obj gradient only.
"""

from __future__ import annotations

from typing import Protocol

import torch


class ConsensusTerm(Protocol):
    """Consensus part of a primal objective, e.g. the two sums in Eq. (7)."""

    def value_and_grad(self, theta: torch.Tensor) -> tuple[dict[str, float], torch.Tensor]:
        """theta [P, F] -> ({"dual": <p-term value>, "l2": <quadratic-term value>}, gradient [P, F])."""
        ...


class LocalProblem(Protocol):
    """One agent's map parameters, counters and optimiser."""

    theta: torch.nn.Parameter  # [P, F] float32 hash-grid table
    counters: torch.Tensor  # [P, F] int32 uncertainty counters u_i (Eq. 4)

    def primal_step(self, consensus: ConsensusTerm | None) -> dict[str, float]:
        """One optimiser step on L_obj(theta) + consensus(theta).

        Returns at least {"reconstruction": L_obj, "dual": ..., "l2": ...} (consensus parts 0 when None).
        Counters increase by 1 where dL_obj/dtheta != 0 in this step.
        """
        ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...
