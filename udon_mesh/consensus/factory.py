"""Choose a consensus algorithm by name: the one place that maps names to classes."""

from __future__ import annotations

from udon_mesh.consensus.base import ConsensusAgent
from udon_mesh.consensus.cadmm import CadmmAgent
from udon_mesh.consensus.centralized import CentralizedAgent
from udon_mesh.consensus.config import ConsensusConfig
from udon_mesh.consensus.macim import MacimAgent
from udon_mesh.consensus.nocomm import NoCommAgent
from udon_mesh.consensus.ramen import RamenAgent
from udon_mesh.consensus.udon import UdonAgent
from udon_mesh.errors import UdonError
from udon_mesh.optim.problem import LocalProblem

_AGENTS: dict[str, type[ConsensusAgent]] = {
    cls.name: cls for cls in (UdonAgent, RamenAgent, CadmmAgent, MacimAgent, NoCommAgent, CentralizedAgent)
}
METHODS: tuple[str, ...] = tuple(_AGENTS)  # ("udon", "ramen", "cadmm", "macim", "none", "centralized")


def make_agent(method: str, agent_id: int, problem: LocalProblem, cfg: ConsensusConfig) -> ConsensusAgent:
    """The consensus agent for ``method`` (one of :data:`METHODS`) around ``problem``."""
    cls = _AGENTS.get(method)
    if cls is None:
        raise UdonError(f"unknown consensus method {method!r}; choose one of: {', '.join(METHODS)}")
    return cls(agent_id, problem, cfg)
