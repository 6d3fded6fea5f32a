"""RAMEN (labicon/RAMEN ``main.py``, ``AUQ_CADMM``): C-ADMM with uncertainty weights and one aggregate dual.

Per heard peer j the aggregate dual takes the weighted step of Eq. (6),
p_i += 2 W_ij (W_ij + W_ji)^-1 W_ji (Theta_i^t - Theta_j^t), summed over all peers heard this round; the
primal objective is L_obj + <Theta, p_i> + sum_j ||Theta - c_ij||^2_{W_ij} with the Eq. (7) target
c_ij = (W_ij + W_ji)^-1 (W_ij Theta_i^t + W_ji Theta_j^t) over the peers heard this round, and <Theta, p_i>
acts on every step even when nobody was heard. Weights and
rho as in ``udon.py`` (the same scaling function in both code bases).
"""

from __future__ import annotations

import torch

from transport.messages import MapMessage
from udon_mesh.consensus.cadmm import CadmmAgent
from udon_mesh.consensus.udon import weighted_edge


class RamenAgent(CadmmAgent):
    """RAMEN: the aggregate dual of C-ADMM with UDON's uncertainty-weighted edge terms."""

    name = "ramen"
    weighs_uncertainty = True

    def _edge_update(
        self, dual: torch.Tensor, theta: torch.Tensor, msg: MapMessage
    ) -> tuple[torch.Tensor | float, torch.Tensor]:
        beta_l, beta_u = self.cfg.weight_bounds
        edge = weighted_edge(theta, self.problem.counters, msg, beta_l, beta_u)
        dual.addcmul_(edge.coupling, edge.diff, value=2.0)  # weighted dual step, summed into p_i
        return edge.weight, edge.target
