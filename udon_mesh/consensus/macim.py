"""MACIM-style consistency loss: rho ||Theta_i - Theta_j||^2 against the latest map of every peer ever heard.

No dual variable. Unlike the ``MACIM`` branch of the UDON/RAMEN code, which only uses the peers heard in the
current round, the penalty keeps the latest map received from each peer and applies it on every step.
"""

from __future__ import annotations

import torch

from udon_mesh.consensus.base import ConsensusAgent, QuadraticTerm
from udon_mesh.consensus.config import ConsensusConfig
from transport.messages import MapMessage
from udon_mesh.optim.problem import LocalProblem


class MacimAgent(ConsensusAgent):
    """Primal objective L_obj + rho sum_j ||Theta - Theta_j||^2 over the latest Theta_j of every peer."""

    name = "macim"

    def __init__(self, agent_id: int, problem: LocalProblem, cfg: ConsensusConfig) -> None:
        super().__init__(agent_id, problem, cfg)
        self._peer_maps: dict[int, torch.Tensor] = {}  # latest Theta_j [P, F] per peer
        self._term: QuadraticTerm | None = None  # rebuilt only when a new map arrives

    def _begin_round(self, inbox: dict[int, MapMessage]) -> QuadraticTerm | None:
        for peer, msg in inbox.items():
            self._peer_maps[peer] = msg.theta
        if inbox or (self._term is None and self._peer_maps):
            rho = self.cfg.rho
            self._term = QuadraticTerm.from_targets(None, [(rho, m) for _, m in sorted(self._peer_maps.items())])
        return self._term

    def _algorithm_state(self) -> dict:
        return {"peer_maps": {peer: m.clone() for peer, m in self._peer_maps.items()}}

    def _load_algorithm_state(self, state: dict) -> None:
        self._peer_maps = {int(peer): self._own(m) for peer, m in state["peer_maps"].items()}
        self._term = None
