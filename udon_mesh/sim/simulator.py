"""Deterministic in-process multi-agent simulator: N consensus agents, real codec bytes, a link model per edge.

Each agent follows Algorithm 1 every round: send Theta_i, u_i to every neighbour (one attempt per edge per
round, as in the paper), take what the links delivered, consensus round (dual updates, B primal steps).
Rounds are events on a simulated clock (agent i's k-th round happens at k / speed_i), processed in time order,
ties by agent id, so a run is a pure function of its config and seed. ``SimConfig.schedule`` says what a tie
means: ``"sequential"`` (the default, as the authors' driver) runs the tied rounds one after the other, so agent
1 already hears agent 0's map of this round while agent 0 heard agent 1's of the last one; ``"synchronous"`` (the
paper's Algorithm 1 read literally) first lets every tied agent send, then each receives and steps, so with
equal speeds both ends of an edge pair the same two maps of a round.

Maps travel as ``transport.codec`` bytes through ``transport.link.Link`` (success draw, token-bucket bandwidth,
latency, up/down); acks travel back on a separate small control link of each edge with the same policy, so a
queued map is never replaced by an ack. Every round each agent re-announces what it holds of each neighbour's map
(one ack attempt per neighbour, docs/wire-format.md "Bases"), so senders learn recent bases even on lossy links.
With UDON's ``matched_steps`` each agent also sends each neighbour its step record after the round, on that link.
"""

from __future__ import annotations

import heapq
import time
from dataclasses import dataclass, field, replace
from typing import Callable

import torch

from transport.codec import (MAP_KINDS, Codec, CodecConfig, MapReceiver, MapSender, NeedSnapshot, Rejected,
                             decode_steps, encode_steps)
from transport.link import Link, LinkPolicy
from udon_mesh.consensus.base import ConsensusAgent, RoundStats
from udon_mesh.consensus.factory import make_agent
from udon_mesh.consensus.messages import MapMessage
from udon_mesh.data.frame import RGBDDataset
from udon_mesh.data.splits import agent_frames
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


@dataclass
class SimAgent:
    """One simulated robot: its frames, mapper, consensus agent and codec state."""

    agent_id: int
    frames: list[int]
    mapper: Mapper
    agent: ConsensusAgent
    codec: Codec
    sender: MapSender
    receiver: MapReceiver
    speed: float = 1.0
    cursor: int = 0  # frames consumed
    rounds_total: int = 0
    snapshot_wanted: set[int] = field(default_factory=set)  # peers that asked us for a full snapshot


@dataclass
class SimResult:
    agents: list[SimAgent]
    edges: dict[tuple[int, int], EdgeStats]
    losses: list[dict]  # one row per agent round
    consensus_distance: list[tuple[float, float]]  # (simulated time, mean pairwise RMS distance)
    messages_sent: int
    messages_delivered: int
    bytes_sent: int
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
        self.graph = neighbours(cfg) if cfg.method not in ("centralized", "none") else {i: [] for i in range(cfg.n_agents)}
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
            codec = Codec(codec_cfg, key, i, clock=lambda: 0.0)
            speed = cfg.speeds[i] if cfg.speeds else 1.0
            sa = SimAgent(i, frames, mapper, agent, codec, MapSender(codec, initial), MapReceiver(codec, initial), speed)
            sa.rounds_total = len(frames) + cfg.extra_rounds
            self.agents.append(sa)
        base = LinkPolicy(success=cfg.success_rate, rate_bytes_per_s=cfg.rate_bytes_per_s, latency_s=cfg.latency_s)
        self.base_policy = base
        self.map_links: dict[tuple[int, int], Link] = {}
        self.ctl_links: dict[tuple[int, int], Link] = {}
        self.edges: dict[tuple[int, int], EdgeStats] = {}
        for i, peers in self.graph.items():
            for j in peers:
                s = cfg.seed * 100_003 + 1000 * i + j
                s_map = cfg.seed * 100_003 + 1000 * min(i, j) + max(i, j) if cfg.symmetric_links else s
                self.map_links[(i, j)] = Link(base, seed=s_map)
                self.ctl_links[(i, j)] = Link(replace(base, rate_bytes_per_s=None), seed=s + 7_919_000)
                self.edges[(i, j)] = EdgeStats(i, j)
        self.raw_message_bytes = 2 * 4 * initial.theta.numel()  # float32 theta + 32-bit counters
        self.losses: list[dict] = []
        self.distance: list[tuple[float, float]] = []
        self.messages_sent = self.messages_delivered = self.bytes_sent = self.bytes_control = 0
        self.codec_s = self.mapping_s = 0.0

    # -- links ---------------------------------------------------------------------------------------
    def _edge_up(self, i: int, j: int, now: float) -> bool:
        return not any(p.agent in (i, j) and p.start_s <= now < p.end_s for p in self.cfg.partitions)

    def _sync_policies(self, now: float) -> None:
        for (i, j), link in self.map_links.items():
            up = self._edge_up(i, j, now)
            if link.policy.up != up:
                link.set_policy(replace(link.policy, up=up), now)
                ctl = self.ctl_links[(i, j)]
                ctl.set_policy(replace(ctl.policy, up=up), now)

    # -- one round of Algorithm 1 for agent i: _send, then _receive_and_step -------------------------------
    def _send(self, a: SimAgent, now: float) -> None:
        """1. Theta_i^t, u_i^t to every neighbour (one attempt per edge per round); at round 0 the map is still
        Theta_initial, which every peer holds, so there is nothing to send yet."""
        t0 = time.perf_counter()
        for j in self.graph[a.agent_id] if a.agent.round > 0 else []:
            msg = a.agent.make_message(j)
            if j in a.snapshot_wanted:
                data = a.sender.encode_snapshot(msg)
                a.snapshot_wanted.discard(j)
            else:
                data = a.sender.encode(j, msg)
            self.map_links[(a.agent_id, j)].offer(data, now)
            e = self.edges[(a.agent_id, j)]
            e.offered += 1
            e.bytes_offered += len(data)
            self.messages_sent += 1
            self.bytes_sent += len(data)
        self.codec_s += time.perf_counter() - t0

    def _receive_and_step(self, a: SimAgent, now: float) -> RoundStats:
        """2.-5. of the round: take what the links delivered, ack, a new frame, the consensus round."""
        peers = self.graph[a.agent_id]
        t0 = time.perf_counter()
        # 2. receive what the links delivered by now
        for j in peers:
            for data in self.ctl_links[(j, a.agent_id)].poll(now):
                self._on_control(a, j, data)
            for data in self.map_links[(j, a.agent_id)].poll(now):
                self._on_map(a, j, data, now)
        # 3. re-announce what we hold of each neighbour's map (one ack attempt per neighbour per round)
        for j in peers:
            self._reply(a, j, a.receiver.ack_for(j), now)
        self.codec_s += time.perf_counter() - t0
        # 4. a new frame arrives, 5. consensus round (Eq. 5-7, B primal steps, Eq. 4 counters)
        t1 = time.perf_counter()
        if a.cursor < len(a.frames):
            a.mapper.add_frame(self.dataset[a.frames[a.cursor]])
            a.cursor += 1
        stats = a.agent.local_step()
        self.mapping_s += time.perf_counter() - t1
        # 6. UDON's matched steps: tell each neighbour which steps this round took on its edge (control link)
        for j in peers:
            record = a.agent.step_record(j)
            if record is not None:
                self._reply(a, j, encode_steps(a.codec, j, record), now)
        self.losses.append(
            {"agent": a.agent_id, "round": stats.round, "time_s": round(now, 6), "reconstruction": stats.reconstruction,
             "dual": stats.dual, "l2": stats.l2, "dual_norm": stats.dual_norm, "heard": len(stats.heard)}
        )
        return stats

    def _reply(self, a: SimAgent, j: int, data: bytes | None, now: float) -> None:
        if data is not None:
            self.ctl_links[(a.agent_id, j)].offer(data, now)
            self.bytes_control += len(data)

    def _on_map(self, a: SimAgent, j: int, data: bytes, now: float) -> None:
        e = self.edges[(j, a.agent_id)]
        try:
            env = a.codec.open(data, sender=j)
            if env.kind not in MAP_KINDS:
                raise Rejected("wrong_kind", f"{env.kind} on the map link")
            msg = a.receiver.receive(env)
        except NeedSnapshot:
            self._reply(a, j, a.receiver.snapshot_request_for(j), now)
            return
        except Rejected:
            e.rejected += 1
            return
        e.delivered += 1
        e.bytes_delivered += len(data)
        e.last_delivery_s = now
        self.messages_delivered += 1
        a.agent.receive(j, msg)

    def _on_control(self, a: SimAgent, j: int, data: bytes) -> None:
        try:
            env = a.codec.open(data, sender=j)
        except Rejected:
            self.edges[(j, a.agent_id)].rejected += 1
            return
        if env.kind in ("ack", "snapshot_request") and a.sender.on_ack(env) and env.kind == "snapshot_request":
            a.snapshot_wanted.add(j)
        elif env.kind == "steps":
            try:
                record = decode_steps(env, a.agent_id)
            except Rejected:
                self.edges[(j, a.agent_id)].rejected += 1
                return
            if record is not None:
                a.agent.receive_steps(j, record)

    # -- the run -------------------------------------------------------------------------------------
    def consensus_distance(self) -> float:
        """Mean over agent pairs of the RMS difference of their maps."""
        thetas = [a.mapper.theta.detach() for a in self.agents]
        if len(thetas) < 2:
            return 0.0
        d = [float(torch.sqrt(torch.mean((thetas[i] - thetas[j]) ** 2)))
             for i in range(len(thetas)) for j in range(i + 1, len(thetas))]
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
            for i in tied:  # sequential: one round, so this is send then receive for it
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
        return SimResult(
            agents=self.agents, edges=self.edges, losses=self.losses, consensus_distance=self.distance,
            messages_sent=self.messages_sent, messages_delivered=self.messages_delivered,
            bytes_sent=self.bytes_sent, bytes_control=self.bytes_control,
            bytes_raw_fp32=self.messages_sent * self.raw_message_bytes,
            codec_s=self.codec_s, mapping_s=self.mapping_s,
        )

