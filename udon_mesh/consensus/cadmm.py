"""C-ADMM (paper Sec. III, Eqs. 1-2; DiNNO, Di-NeRF): one aggregate dual p_i per agent.

Matches DiNNO's ``train`` loop and the ``CADMM`` branch of the UDON/RAMEN code: the dual is updated first
with the maps exchanged at the start of the round, and the primal steps use the updated dual (the p_i^t of
Eq. (2) is the dual after this round's Eq. (1) update, as in the code).
"""

from __future__ import annotations

import torch

from transport.messages import MapMessage
from udon_mesh.consensus.base import ConsensusAgent, Held, QuadraticTerm
from udon_mesh.consensus.config import ConsensusConfig
from udon_mesh.optim.problem import LocalProblem


class CadmmAgent(ConsensusAgent):
    """Dual p_i += rho sum_j (Theta_i^t - Theta_j^t) over the peers heard (Eq. 1); primal Eq. (2).

    The <Theta, p_i> term acts on every primal step once any peer was heard, whether or not anyone was heard
    this round (this is the aggregate dual UDON replaces); the quadratic terms use this round's peers only.
    """

    name = "cadmm"

    def __init__(self, agent_id: int, problem: LocalProblem, cfg: ConsensusConfig) -> None:
        super().__init__(agent_id, problem, cfg)
        self._dual: torch.Tensor | None = None  # p_i [P, F]; None = zero, before the first contact

    @property
    def dual(self) -> torch.Tensor | None:
        """The aggregate dual p_i [P, F] (None until a peer was first heard)."""
        return self._dual

    def _begin_round(self, inbox: dict[int, MapMessage]) -> QuadraticTerm | None:
        theta = self.problem.theta.detach()  # Theta_i^t
        if self._dual is None:
            if not inbox:
                return None
            self._dual = torch.zeros_like(theta)
        targets = [self._edge_update(self._dual, theta, msg) for msg in inbox.values()]
        return QuadraticTerm.from_targets(self._dual, targets)

    def _edge_update(
        self, dual: torch.Tensor, theta: torch.Tensor, msg: MapMessage
    ) -> tuple[torch.Tensor | float, torch.Tensor]:
        """Add edge (i, j)'s share of Eq. (1) to ``dual``; return its (weight, target) of Eq. (2)."""
        rho = self.cfg.rho
        dual.add_(theta - msg.theta, alpha=rho)  # Eq. (1)
        return rho, (theta + msg.theta).mul_(0.5)  # rho ||Theta - (Theta_i^t + Theta_j^t) / 2||^2

    def _dual_norm(self) -> float:
        return 0.0 if self._dual is None else float(torch.linalg.vector_norm(self._dual))

    def _algorithm_state(self, held: Held | None) -> dict:
        return {"dual": None if self._dual is None else self._dual.clone()}

    def _load_algorithm_state(self, state: dict, held: Held | None) -> None:
        self._dual = None if state["dual"] is None else self._own(state["dual"])
