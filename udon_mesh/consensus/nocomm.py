"""No communication: each agent maps alone (the lower baseline)."""

from __future__ import annotations

from transport.messages import MapMessage
from udon_mesh.consensus.base import ConsensusAgent


class NoCommAgent(ConsensusAgent):
    """B primal steps on L_obj alone each round; messages (if a driver delivers any) are checked and dropped."""

    name = "none"

    def receive(self, peer: int, msg: MapMessage) -> None:
        self._check_message(int(peer), msg)

    def _begin_round(self, inbox: dict[int, MapMessage]) -> None:
        return None
