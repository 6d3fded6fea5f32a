"""Deterministic in-process multi-agent simulator: N team members, real codec bytes, a link model per edge.

A driver of the peer protocol (``udon_mesh.exchange``), like the Zenoh daemon: it supplies a simulated clock and the
link model (``transport.link.Link``: success draw, token-bucket bandwidth, latency, up/down), one map link and one
small control link per directed edge with the same policy. Agent i's k-th round happens at k / speed_i; rounds are
processed in time order, ties by agent id, so a run is a pure function of its config and seed.
``SimConfig.schedule`` says what tied rounds do: ``"asynchronous"`` runs them one after the other (each round takes
what arrived by its start, as the daemons' free-running rounds do), ``"synchronous"`` lets every tied member send
before any receives, so with equal speeds both ends of an edge pair the same two maps of a round.
"""

from __future__ import annotations

import functools
import heapq
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import torch

from transport.codec import Codec, CodecConfig
from transport.link import Link, LinkPolicy
from transport.messages import MapMessage
from udon_mesh.consensus.base import RoundStats
from udon_mesh.consensus.factory import make_agent
from udon_mesh.data.frame import RGBDDataset
from udon_mesh.data.splits import agent_frames
from udon_mesh.errors import ConfigError
from udon_mesh.exchange import CONTROL, MAP, Arrival, Outgoing, PeerProtocol, TeamMember
from udon_mesh.exchange.bounds import Bounds
from udon_mesh.exchange.budget import edge_budget
from udon_mesh.exchange.carried import Carried
from udon_mesh.map.decoders import Decoders, load_decoders
from udon_mesh.optim.mapper import Mapper
from udon_mesh.sim.config import SimConfig, neighbours

ProgressFn = Callable[[int, int], None]  # (rounds done, rounds total)


@dataclass
class EdgeStats:
    """What crossed one directed edge (bytes are encoded message sizes)."""

    src: int
    dst: int
    offered: int = 0
    delivered: int = 0
    rejected: int = 0
    bytes_offered: int = 0
    bytes_delivered: int = 0
    last_delivery_s: float | None = None
    carried: Carried | None = None  # what the link model did with the maps (replaced while waiting for its rate)
    dropped: int = 0  # lost to the link model's loss draw or a partition


@dataclass
class SimAgent(TeamMember):
    """One simulated robot: a team member with a round rate and a number of rounds to run."""

    speed: float = 1.0  # rounds per simulated second
    rounds_total: int = 0


@dataclass
class SimResult:
    agents: list[SimAgent]
    edges: dict[tuple[int, int], EdgeStats]
    losses: list[dict]  # one row per agent round
    consensus_distance: list[tuple[float, float]]  # (simulated time, mean pairwise RMS distance)
    messages_sent: int
    messages_delivered: int
    bytes_sent: int
    entries_sent: int  # map entries in the messages sent
    bytes_control: int
    bytes_raw_fp32: int
    codec_s: float  # wall time spent encoding and decoding
    mapping_s: float  # wall time spent in consensus rounds


class Simulator:
    """Builds the team from ``cfg`` and ``dataset`` and runs it (no file I/O)."""

    def __init__(self, cfg: SimConfig, dataset: RGBDDataset, decoders: Decoders | None = None) -> None:
        self.cfg, self.dataset = cfg, dataset
        grid_dim = cfg.map.grid.n_levels * cfg.map.grid.n_features
        self.decoders = decoders if decoders is not None else load_decoders(cfg.map.decoder, grid_dim)
        self.graph = (
            neighbours(cfg) if cfg.method not in ("centralized", "none") else {i: [] for i in range(cfg.n_agents)}
        )
        codec_cfg = CodecConfig(team="sim", quantize=cfg.quantize)
        key = cfg.team_key.encode()
        n = len(dataset)
        team = [agent_frames(n, cfg.n_agents, i, cfg.split) for i in range(cfg.n_agents)]
        if cfg.method == "centralized":  # the oracle: one agent streams every agent's frames in trajectory order
            team = [sorted(f for frames in team for f in frames)]
        self.agents: list[SimAgent] = []
        initial: MapMessage | None = None
        for i, frames in enumerate(team):
            map_cfg = replace(cfg.map, mapper=replace(cfg.map.mapper, seed=cfg.seed * 1000 + i))
            # every agent starts from the same Theta_initial (Algorithm 1), drawn from the team seed
            mapper = Mapper(map_cfg, dataset.bounds, self.decoders, grid_seed=cfg.seed)
            agent = make_agent(cfg.method, i, mapper, cfg.consensus)
            if initial is None:
                initial = MapMessage(0, 0, mapper.theta.detach().clone(), mapper.counters.clone())
            codec = Codec(codec_cfg, key, i, clock=lambda: 0.0)  # deterministic bytes
            speed = cfg.speeds[i] if cfg.speeds else 1.0
            budget = functools.partial(edge_budget, cfg.map_budget, cfg.rate_bytes_per_s, 1.0 / speed)
            bounds = Bounds.for_optimiser(cfg.bounds, map_cfg.mapper, cfg.consensus.primal_steps)
            protocol = PeerProtocol.for_agent(
                codec, initial, agent, lambda peer, b=budget: b(), bounds, mapper.field.grid.level_rows()
            )
            if budget() is not None and budget() < protocol.smallest_message():
                raise ConfigError(
                    f"a map budget of {budget()} bytes (--budget, or 80 % of --rate per round) holds no "
                    f"map message: the smallest works with {protocol.smallest_message()} bytes"
                )
            sa = SimAgent(
                i,
                frames,
                mapper,
                agent,
                protocol,
                communicates=bool(self.graph[i]),
                speed=speed,
                rounds_total=-(-len(frames) // cfg.frames_per_round) + cfg.extra_rounds,
            )
            self.agents.append(sa)
        base = LinkPolicy(success=cfg.success_rate, rate_bytes_per_s=cfg.rate_bytes_per_s, latency_s=cfg.latency_s)
        self.base_policy = base
        self.links: dict[tuple[int, int, str], Link] = {}  # (src, dst, channel) -> the link of that directed edge
        for i, peers in self.graph.items():
            for j in peers:
                s = cfg.seed * 100_003 + 1000 * i + j
                s_map = cfg.seed * 100_003 + 1000 * min(i, j) + max(i, j) if cfg.symmetric_links else s
                self.links[(i, j, MAP)] = Link(base, seed=s_map)
                self.links[(i, j, CONTROL)] = Link(replace(base, rate_bytes_per_s=None), seed=s + 7_919_000)
        self.raw_message_bytes = 2 * 4 * initial.theta.numel()  # float32 theta + 32-bit counters
        self.losses: list[dict] = []
        self.distance: list[tuple[float, float]] = []
        self.codec_s = self.mapping_s = 0.0

    # -- links ---------------------------------------------------------------------------------------
    def _edge_up(self, i: int, j: int, now: float) -> bool:
        return not any(p.agent in (i, j) and p.start_s <= now < p.end_s for p in self.cfg.partitions)

    def _sync_policies(self, now: float) -> None:
        for (i, j, _), link in self.links.items():
            up = self._edge_up(i, j, now)
            if link.policy.up != up:
                link.set_policy(replace(link.policy, up=up), now)

    def _offer(self, src: int, items: list[Outgoing], now: float) -> None:
        for out in items:
            self.links[(src, out.peer, out.channel)].offer(out.data, now)

    # -- one round of Algorithm 1 for member a: _send, then _receive_and_step (the peer protocol does the rest) ------
    def _send(self, a: SimAgent, now: float) -> None:
        """1. Theta_i^t, u_i^t to every neighbour (one attempt per edge per round)."""
        t0 = time.perf_counter()
        self._offer(a.agent_id, a.send(self.graph[a.agent_id]), now)
        self.codec_s += time.perf_counter() - t0

    def _receive_and_step(self, a: SimAgent, now: float) -> RoundStats:
        """2.-5. of the round: take what the links delivered by now (acks, then maps, per neighbour), re-announce what
        we hold, a new frame, the consensus round."""
        peers = self.graph[a.agent_id]
        t0 = time.perf_counter()
        arrivals = [
            Arrival(j, channel, data)
            for j in peers
            for channel in (CONTROL, MAP)
            for data in self.links[(j, a.agent_id, channel)].poll(now)
        ]
        self._offer(a.agent_id, a.receive(arrivals, peers, now), now)
        self.codec_s += time.perf_counter() - t0
        t1 = time.perf_counter()
        first = self.cfg.first_round_steps if a.agent.round == 0 and self.cfg.first_round_steps else None
        stats = a.step(self.dataset, frames=self.cfg.frames_per_round, steps=first)
        self.mapping_s += time.perf_counter() - t1
        self.losses.append(
            {
                "agent": a.agent_id,
                "round": stats.round,
                "time_s": round(now, 6),
                "reconstruction": stats.reconstruction,
                "dual": stats.dual,
                "l2": stats.l2,
                "dual_norm": stats.dual_norm,
                "heard": len(stats.heard),
            }
        )
        return stats

    def edge_stats(self) -> dict[tuple[int, int], EdgeStats]:
        """What crossed every directed edge, from both ends' protocol counters."""
        out = {}
        for (i, j, channel), link in self.links.items():
            if channel == MAP:
                sent, got = self.agents[i].protocol.peer(j), self.agents[j].protocol.peer(i)
                carried = Carried(
                    i,
                    j,
                    link.stats.offered,
                    link.stats.replaced,
                    message_bytes=sent.bytes_sent // sent.maps_sent if sent.maps_sent else None,
                    round_s=1.0 / self.agents[i].speed,
                    declared_rate=link.policy.rate_bytes_per_s,
                )
                out[(i, j)] = EdgeStats(
                    i,
                    j,
                    sent.maps_sent,
                    got.maps_applied,
                    got.rejected,
                    sent.bytes_sent,
                    got.bytes_applied,
                    got.last_applied,
                    carried,
                    link.stats.dropped,
                )
        return out

    # -- the run -------------------------------------------------------------------------------------
    def consensus_distance(self) -> float:
        """Mean over agent pairs of the RMS difference of their maps."""
        thetas = [a.mapper.theta.detach() for a in self.agents]
        if len(thetas) < 2:
            return 0.0
        d = [
            float(torch.sqrt(torch.mean((thetas[i] - thetas[j]) ** 2)))
            for i in range(len(thetas))
            for j in range(i + 1, len(thetas))
        ]
        return sum(d) / len(d)

    def run(self, progress: ProgressFn | None = None) -> SimResult:
        total = sum(a.rounds_total for a in self.agents)
        events = [(0.0, a.agent_id) for a in self.agents if a.rounds_total > 0]
        heapq.heapify(events)
        done, every = 0, self.cfg.consensus_distance_every
        synchronous = self.cfg.schedule == "synchronous"
        while events:
            now, i = heapq.heappop(events)
            tied = [i]  # the rounds that happen at this simulated time, ascending agent id
            while synchronous and events and events[0][0] == now:
                tied.append(heapq.heappop(events)[1])
            self._sync_policies(now)
            for i in tied:  # asynchronous: one round, so this is send then receive for it
                self._send(self.agents[i], now)
            for i in tied:
                a = self.agents[i]
                self._receive_and_step(a, now)
                done += 1
                if a.agent.round < a.rounds_total:
                    heapq.heappush(events, (a.agent.round / a.speed, i))
                if every and i == 0 and a.agent.round % every == 0:
                    self.distance.append((now, self.consensus_distance()))
                if progress is not None:
                    progress(done, total)
        edges = self.edge_stats()
        sides = [s for a in self.agents for s in a.protocol.stats.values()]
        sent = sum(s.maps_sent for s in sides)
        return SimResult(
            agents=self.agents,
            edges=edges,
            losses=self.losses,
            consensus_distance=self.distance,
            messages_sent=sent,
            messages_delivered=sum(s.maps_applied for s in sides),
            bytes_sent=sum(s.bytes_sent for s in sides),
            entries_sent=sum(s.entries_sent for s in sides),
            bytes_control=sum(s.control_bytes for s in sides),
            bytes_raw_fp32=sent * self.raw_message_bytes,
            codec_s=self.codec_s,
            mapping_s=self.mapping_s,
        )
