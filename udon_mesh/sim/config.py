"""Typed configuration of a simulated team run (``udon sim``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from udon_mesh.config import MapConfig
from udon_mesh.consensus.config import ConsensusConfig
from udon_mesh.consensus.factory import METHODS
from udon_mesh.data.splits import SplitConfig
from udon_mesh.errors import ConfigError
from udon_mesh.evaluation.evaluate import EvalConfig
from udon_mesh.exchange.bounds import BoundsConfig

GRAPHS = ("complete", "ring", "line", "edges")
SCHEDULES = ("asynchronous", "synchronous")  # what rounds at the same simulated time do (simulator.py)


@dataclass(frozen=True)
class Partition:
    """Agent ``agent`` is cut off from everyone between simulated times ``start_s`` and ``end_s``."""

    agent: int
    start_s: float
    end_s: float


@dataclass(frozen=True)
class SimConfig:
    """N agents in one process, each with its own map and frames, over a per-edge link model.

    The defaults are the UDON authors' driver: synchronous rounds (every map of a round exchanged before anyone
    steps) with one success draw per undirected edge, and the paper's UDON (silent edges dropped)."""

    method: str = "udon"  # consensus method (udon_mesh.consensus.factory.METHODS)
    n_agents: int = 3  # robots in the team (UDON Table I: 3)
    success_rate: float = 0.01  # delivery probability of every message on every edge (UDON Table I: 1 %)
    rate_bytes_per_s: float | None = None  # bandwidth cap per directed edge (bytes per simulated second)
    # bytes per map message on every edge, the most useful entries first; unset: 80 % of what the rate carries in a
    # round, or unlimited without a rate (udon_mesh/exchange/budget.py)
    map_budget: int | None = None
    latency_s: float = 0.0  # added latency per message, simulated seconds
    # an edge's two directions share their success draws (one draw per undirected edge and round, as the authors'
    # driver): with equal speeds and no rate cap, the two maps of an edge arrive together or are lost together
    symmetric_links: bool = True
    # rounds at the same simulated time: "synchronous" (all of them send, then each receives and steps, as the
    # authors' driver) or "asynchronous" (one after the other by agent id; each takes what arrived by its start, as
    # the daemons' rounds do)
    schedule: str = "synchronous"
    graph: str = "complete"  # communication graph: complete, ring, line or edges (an explicit list)
    edges: tuple[tuple[int, int], ...] = ()  # undirected edges when graph = "edges"
    partitions: tuple[Partition, ...] = ()  # scheduled cut-offs
    speeds: tuple[float, ...] = ()  # rounds per simulated second per agent (default 1.0 each)
    extra_rounds: int = 0  # rounds after an agent's last frame (mapping continues over its keyframes)
    # frames each agent streams in per round: a round maps and communicates every k-th frame (the authors' driver:
    # 5 on Replica, 1 on ScanNet)
    frames_per_round: int = 1
    first_round_steps: int = 0  # primal steps of each agent's first round; 0: B (Co-SLAM first_iters: Replica 200)
    split: SplitConfig = field(default_factory=SplitConfig)  # how the trajectory is divided among agents
    seed: int = 0  # one seed for the links, ray sampling and the common initial map
    quantize: str = "lattice"  # map values on the wire: lattice, fp16 or none (exact float32; CodecConfig.quantize)
    team_key: str = "udon-sim-team-key-0123456789abcdef"  # the simulated team's key (shared mode, >= 16 bytes)
    bounds: BoundsConfig = field(default_factory=BoundsConfig)  # what a received map may claim (as the daemons)
    consensus_distance_every: int = 10  # rounds between consensus-distance samples (0: never)
    consensus: ConsensusConfig = field(default_factory=lambda: ConsensusConfig(silent_edges="drop"))  # the updates
    map: MapConfig = field(default_factory=MapConfig)  # every agent's map and its training
    eval: EvalConfig = field(default_factory=EvalConfig)  # how the maps are meshed and scored

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ConfigError(f"unknown method {self.method!r}; choose one of: {', '.join(METHODS)}")
        if not 1 <= self.n_agents <= 64:
            raise ConfigError(f"--agents must be between 1 and 64, got {self.n_agents}")
        if self.method not in ("centralized", "none") and self.n_agents < 2:
            raise ConfigError(f"method {self.method!r} needs at least 2 agents (got {self.n_agents})")
        if not 0.0 <= self.success_rate <= 1.0:
            raise ConfigError(
                f"--success-rate must be a probability in [0, 1] (e.g. 0.01 for 1%), got {self.success_rate}"
            )
        if self.schedule not in SCHEDULES:
            raise ConfigError(f"unknown schedule {self.schedule!r}; choose one of: {', '.join(SCHEDULES)}")
        anchor = self.method == "udon" and self.consensus.silent_edges == "anchor"
        if anchor and self.schedule == "synchronous" and 0.0 < self.success_rate < 1.0:
            raise ConfigError(
                "UDON's anchor rule on the synchronous schedule is measured to collapse on lossy links "
                "(artifacts ~20 cm at 90 % success: one end of an edge freezes its dual while the other "
                "steps; docs/design/dual-pairing.md): use --silent-edges drop (the paper's) or "
                "--schedule asynchronous (the daemons' rounds)"
            )
        if self.graph not in GRAPHS:
            raise ConfigError(f"unknown graph {self.graph!r}; choose one of: {', '.join(GRAPHS)}")
        if self.graph == "edges" and not self.edges:
            raise ConfigError("graph 'edges' needs an edge list, e.g. --edges 0-1,1-2")
        for a, b in self.edges:
            if not (0 <= a < self.n_agents and 0 <= b < self.n_agents) or a == b:
                raise ConfigError(f"edge {a}-{b} is not between two different agents 0..{self.n_agents - 1}")
        if self.speeds and (len(self.speeds) != self.n_agents or min(self.speeds) <= 0):
            raise ConfigError(f"--speeds needs {self.n_agents} positive values (rounds per simulated second)")
        if self.map_budget is not None and self.map_budget < 1:
            raise ConfigError(f"--budget must be a positive number of bytes (e.g. 64kB), got {self.map_budget}")
        if self.frames_per_round < 1 or self.first_round_steps < 0:
            raise ConfigError(
                f"--frames-per-round must be >= 1 and --first-round-steps >= 0, got "
                f"{self.frames_per_round} and {self.first_round_steps}"
            )
        if self.extra_rounds < 0:
            raise ConfigError(f"--extra-rounds must be >= 0, got {self.extra_rounds}")
        for p in self.partitions:
            if not 0 <= p.agent < self.n_agents or p.end_s <= p.start_s:
                raise ConfigError(f"partition {p} needs an agent 0..{self.n_agents - 1} and end_s > start_s")


def neighbours(cfg: SimConfig) -> dict[int, list[int]]:
    """Agent -> sorted neighbour list of the communication graph."""
    n = cfg.n_agents
    if cfg.graph == "complete":
        pairs = [(a, b) for a in range(n) for b in range(a + 1, n)]
    elif cfg.graph == "ring":
        pairs = [(a, (a + 1) % n) for a in range(n)] if n > 2 else [(0, 1)] if n == 2 else []
    elif cfg.graph == "line":
        pairs = [(a, a + 1) for a in range(n - 1)]
    else:
        pairs = list(cfg.edges)
    out: dict[int, set[int]] = {i: set() for i in range(n)}
    for a, b in pairs:
        out[a].add(b)
        out[b].add(a)
    return {i: sorted(v) for i, v in out.items()}
