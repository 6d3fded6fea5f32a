"""UDON (paper Sec. IV-C, Algorithm 1): one dual per edge keyed by peer id, uncertainty-weighted consensus.

Per round, after the maps are exchanged, for every edge (i, j) the round's rule (``silent_edges.py``) keeps:
  Eq. (5)  W_ij, W_ji from u_i^t and the u_j^t in j's message, scaled into [beta_l, beta_u] (``weights.py``);
  Eq. (6)  p_(i,j) += 2 W_ij (W_ij + W_ji)^-1 W_ji (Theta_i^t - Theta_j^t);
  Eq. (7)  B primal steps on L_obj + sum_j <Theta, p_(i,j)> + ||Theta - c_ij||^2_{W_ij}, with the target
           c_ij = (W_ij + W_ji)^-1 (W_ij Theta_i^t + W_ji Theta_j^t).
As in the authors' code (labicon/UDON ``main.py``, ``edge_based: True``): Theta_i^t is the map the agent just sent;
the weights, scaled into [rho/1000, rho], stand in for rho * W (so no further factor rho); they are computed once
per round and held for the B steps. A dual is created at zero on first contact and left untouched (bit-exactly)
while its edge is silent. Design notes: docs/design/silent-edges.md, docs/design/dual-pairing.md.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import NamedTuple

import torch

from transport.messages import MapMessage
from udon_mesh.consensus.base import ConsensusAgent, Held, QuadraticTerm, message_state, sum_diagonals
from udon_mesh.consensus.config import ConsensusConfig
from udon_mesh.consensus.silent_edges import make_silent_edge_rule
from udon_mesh.consensus.weights import uncertainty_weights
from udon_mesh.optim.problem import LocalProblem


class WeightedEdge(NamedTuple):
    """The per-edge quantities of Eqs. (6), (7) for edge (i, j) at the start of a round (all [P, F])."""

    weight: torch.Tensor  # W_ij, Eq. (5)
    coupling: torch.Tensor  # W_ij (W_ij + W_ji)^-1 W_ji
    diff: torch.Tensor  # Theta_i^t - Theta_j^t
    target: torch.Tensor  # (W_ij + W_ji)^-1 (W_ij Theta_i^t + W_ji Theta_j^t), the Eq. (7) target


def weighted_edge(
    theta_i: torch.Tensor, u_i: torch.Tensor, msg: MapMessage, beta_l: float, beta_u: float
) -> WeightedEdge:
    """Weights (Eq. 5) and the derived edge quantities from agent i's map/counters and j's message.

    The dual step of Eq. (6) is then ``2 * coupling * diff``.
    """
    w_ij, w_ji = uncertainty_weights(u_i, msg.counters, beta_l, beta_u)  # [P, F] each
    diff = theta_i - msg.theta  # [P, F]
    share_j = w_ji.div_(w_ij + w_ji)  # W_ji (W_ij + W_ji)^-1, in (0, 1); reuses w_ji's storage
    target = torch.addcmul(theta_i, share_j, diff, value=-1.0)  # Theta_i - share_j (Theta_i - Theta_j)
    coupling = share_j.mul_(w_ij)  # reuses the storage again
    return WeightedEdge(w_ij, coupling, diff, target)


class UdonAgent(ConsensusAgent):
    """UDON: dual p_(i,j) per edge keyed by peer id (Eq. 6), primal Eq. (7) over the edges its silent-edge rule keeps.

    The duals step and enter Eq. (7) only in a round that heard every edge the rule keeps (always so for "drop").
    """

    name = "udon"
    weighs_uncertainty = True

    def __init__(self, agent_id: int, problem: LocalProblem, cfg: ConsensusConfig) -> None:
        super().__init__(agent_id, problem, cfg)
        self._duals: dict[int, torch.Tensor] = {}  # p_(i,j) [P, F] per peer j
        self._rule = make_silent_edge_rule(cfg.silent_edges)

    @property
    def duals(self) -> Mapping[int, torch.Tensor]:
        """Read-only view of the per-edge duals p_(i,j), keyed by peer id."""
        return MappingProxyType(self._duals)

    def _begin_round(self, inbox: dict[int, MapMessage]) -> QuadraticTerm | None:
        edges = self._rule.edges(inbox)  # peer -> the message its edge's terms are built from, ascending peer id
        if not edges:
            return None
        beta_l, beta_u = self.cfg.weight_bounds
        theta = self.problem.theta.detach()  # Theta_i^t; read before the primal steps change it
        counters = self.problem.counters  # u_i^t
        every_edge_heard = all(peer in inbox for peer in edges)
        duals, targets = [], []
        for peer, msg in edges.items():
            edge = weighted_edge(theta, counters, msg, beta_l, beta_u)
            dual = self._duals.get(peer)
            if dual is None:
                dual = self._duals[peer] = torch.zeros_like(theta)
            if every_edge_heard:  # Eq. (6), and the dual enters Eq. (7); else every dual stays frozen and out
                dual.addcmul_(edge.coupling, edge.diff, value=2.0)
                duals.append(dual)
            targets.append((edge.weight, edge.target))
        return QuadraticTerm.from_targets(sum_diagonals(duals) if duals else None, targets)  # Eq. (7)

    def forget_peer(self, peer: int) -> None:
        super().forget_peer(peer)
        self._duals.pop(int(peer), None)
        self._rule.forget(int(peer))

    def _dual_norm(self) -> float:
        return float(sum(float(torch.linalg.vector_norm(p)) ** 2 for p in self._duals.values()) ** 0.5)

    def _algorithm_state(self, held: Held | None) -> dict:
        return {
            "duals": {peer: p.clone() for peer, p in self._duals.items()},
            "last": {peer: message_state(m, held) for peer, m in self._rule.state_dict().items()},
        }

    def _load_algorithm_state(self, state: dict, held: Held | None) -> None:
        self._duals = {int(peer): self._own(p) for peer, p in state["duals"].items()}
        self._rule.load_state_dict(
            {int(peer): self._own_message(int(peer), m, held) for peer, m in state["last"].items()}
        )


def edge_dual_balance(duals: Mapping[int, Mapping[int, torch.Tensor]]) -> list[dict]:
    """How far each edge's two duals are from cancelling: ``duals`` is agent -> peer -> p_(agent, peer) [P, F].

    Returns one row per edge (i < j) whose two ends both hold a dual: {"edge": [i, j], "norm_ij", "norm_ji",
    "norm_sum"} with the L2 norms of p_(i,j), p_(j,i) and p_(i,j) + p_(j,i) (0 when both ends always stepped on the
    same two maps: docs/design/dual-pairing.md).
    """
    rows = []
    for i in sorted(duals):
        for j in sorted(duals[i]):
            if i < j and i in duals.get(j, {}):
                p_ij, p_ji = duals[i][j], duals[j][i]
                rows.append(
                    {
                        "edge": [i, j],
                        "norm_ij": float(torch.linalg.vector_norm(p_ij)),
                        "norm_ji": float(torch.linalg.vector_norm(p_ji)),
                        "norm_sum": float(torch.linalg.vector_norm(p_ij + p_ji)),
                    }
                )
    return rows
