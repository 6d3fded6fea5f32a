"""UDON's rule for an edge not heard this round: which edges' Eq. (7) terms a round holds, and whether its duals step.

``drop`` is the paper: Eq. (7) sums over the peers heard this round, and every heard edge takes its Eq. (6) step.
``anchor`` (ours, the daemons' default): every edge ever heard keeps its Eq. (7) quadratic term, built from the
peer's *last received* map and counters; in a round where some edge is silent, every dual stays frozen and out of
Eq. (7), so that round is the weighted penalty towards the peers' (fresh or last) maps alone. When every edge is
heard every round, ``anchor`` is ``drop`` exactly. Reasoning and measurements: docs/design/silent-edges.md.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar

from transport.messages import MapMessage
from udon_mesh.errors import UdonError


class SilentEdgeRule(ABC):
    """Chooses the edges a round's Eq. (7) is built from; keeps whatever state that needs (no I/O)."""

    name: ClassVar[str]

    @abstractmethod
    def edges(self, inbox: dict[int, MapMessage]) -> dict[int, MapMessage]:
        """This round's edges (peer -> the message its terms are built from), ascending peer id. The duals step
        and enter Eq. (7) only if every one of them was heard this round (is in ``inbox``)."""

    def state_dict(self) -> dict[int, MapMessage]:
        """The messages the rule keeps across rounds (peer -> message); {} for a rule that keeps none."""
        return {}

    def load_state_dict(self, last: dict[int, MapMessage]) -> None:
        return None

    def forget(self, peer: int) -> None:
        """Drop what is kept of ``peer`` (ConsensusAgent.forget_peer)."""
        return None


class DropSilentEdges(SilentEdgeRule):
    """The paper's Eq. (7): only the edges heard this round."""

    name = "drop"

    def edges(self, inbox: dict[int, MapMessage]) -> dict[int, MapMessage]:
        return inbox


class AnchorSilentEdges(SilentEdgeRule):
    """Every edge ever heard, a silent one with the peer's last received message (see the module docstring)."""

    name = "anchor"

    def __init__(self) -> None:
        self._last: dict[int, MapMessage] = {}  # the last message received from each peer

    def edges(self, inbox: dict[int, MapMessage]) -> dict[int, MapMessage]:
        self._last.update(inbox)
        return dict(sorted(self._last.items()))

    def state_dict(self) -> dict[int, MapMessage]:
        return dict(self._last)

    def load_state_dict(self, last: dict[int, MapMessage]) -> None:
        self._last = dict(last)

    def forget(self, peer: int) -> None:
        self._last.pop(peer, None)


_RULES: dict[str, type[SilentEdgeRule]] = {cls.name: cls for cls in (AnchorSilentEdges, DropSilentEdges)}


def make_silent_edge_rule(name: str) -> SilentEdgeRule:
    """The rule called ``name`` (``ConsensusConfig.silent_edges``)."""
    cls = _RULES.get(name)
    if cls is None:
        raise UdonError(f"unknown silent-edge rule {name!r}; choose one of: {', '.join(_RULES)}")
    return cls()
