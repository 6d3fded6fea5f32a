"""MACIM's consistency loss as the UDON/RAMEN authors run it: rho ||Theta_i - Theta_j||^2 for the peers heard this round.

No dual variable and no memory: in a round that heard nobody the primal steps use L_obj alone (the ``MACIM``
branch and ``MACIM_cc_loss`` of labicon/UDON ``main.py``).
"""

from __future__ import annotations

from transport.messages import MapMessage
from udon_mesh.consensus.base import ConsensusAgent, QuadraticTerm


class MacimAgent(ConsensusAgent):
    """Primal objective L_obj + rho sum_j ||Theta - Theta_j||^2 over the peers heard this round."""

    name = "macim"

    def _begin_round(self, inbox: dict[int, MapMessage]) -> QuadraticTerm | None:
        if not inbox:
            return None
        rho = self.cfg.rho
        return QuadraticTerm.from_targets(None, [(rho, msg.theta) for _, msg in sorted(inbox.items())])
