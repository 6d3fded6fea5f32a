"""AgentDaemon: one robot's long-running mapper over the Zenoh bus, the wall-clock driver of the peer protocol.

The same team member (``udon_mesh.exchange.TeamMember``: mapper, consensus agent, peer protocol) and the same
round as the in-process simulator: every round it sends Theta_i, u_i to every live peer, takes what arrived
(maps, acks, snapshot requests; peers joining and leaving), re-announces what it holds, streams in its next frame
when one is due, and runs ``agent.local_step()``; after its frames it keeps mapping its keyframes. On top: a
snapshot for the queryable every few rounds, status messages, log lines and checkpoints.

Its frames come from its share of a dataset, or (``source = "live"``) from a robot's ROS 2 camera stream on the
[live] keys: the Zenoh callbacks only enqueue into a :class:`udon_mesh.data.live.LiveStream`, and every round takes
the newest [live] frames_per_round that arrived, mapped as one burst (none: it maps on); it waits up to [live]
wait_s for the first.

Two threads. The agent thread (the caller of :meth:`AgentDaemon.run`) owns the member; the network thread owns
the :class:`transport.node.Node` (with its own codec for status and policy messages) and only moves bytes, so
link shaping, udon-link policy changes and status messages keep their timing however long a round takes. They
talk through queues.
"""

from __future__ import annotations

import functools
import queue
import signal
import time
from typing import Any

import torch

from transport.bus import PeerEvent, Received
from transport.codec import Codec, Rejected
from transport.messages import MapMessage
from transport.node import Node
from transport.operator import RosterChange
from udon_mesh.agent.checkpoint import load_checkpoint, save_checkpoint, set_aside
from udon_mesh.agent.config import SILENT_METHODS, DaemonConfig, check_device_available
from udon_mesh.agent.network import Network
from udon_mesh.agent.report import live_fields, log_start, report_round
from udon_mesh.agent.status import StatusLog, format_bytes
from udon_mesh.consensus.base import ConsensusAgent, RoundStats
from udon_mesh.consensus.factory import make_agent
from udon_mesh.data.frame import Frame, RGBDDataset
from udon_mesh.data.live import LiveStream
from udon_mesh.data.registry import open_dataset
from udon_mesh.data.splits import agent_frames
from udon_mesh.errors import CheckpointError, DataError, UdonError
from udon_mesh.exchange import CONTROL, MAP, Arrival, Bounds, Outgoing, PeerProtocol, TeamMember
from udon_mesh.exchange.budget import MeasuredBudget, edge_budget
from udon_mesh.map.decoders import Decoders, load_decoders
from udon_mesh.optim.mapper import Mapper

WAIT_POLL_S = 0.1  # seconds between looks at a live stream while waiting for its first frame
BENIGN = ("replay", "stale")  # a duplicate or an older map than the one we hold: not worth a log line
ABORT_AFTER_S = 1.0  # a second SIGINT/SIGTERM this long after the first aborts without the final checkpoint


class AgentDaemon:
    """One robot of the team (``cfg.agent_id``): its share of the dataset, its map, its consensus agent."""

    def __init__(
        self,
        cfg: DaemonConfig,
        *,
        log: StatusLog | None = None,
        dataset: RGBDDataset | None = None,
        decoders: Decoders | None = None,
    ) -> None:
        team = cfg.team
        self.cfg = cfg
        self.me = cfg.agent_id
        self.method = team.team.method
        self.log = log or StatusLog(self.me, json_lines=cfg.log_json, period_s=team.daemon.log_period_s)
        check_device_available(cfg.device)
        self.live: LiveStream | None = None  # source "live": the stream the frames come from
        self.dataset: RGBDDataset | None = None
        if cfg.source == "live":
            self.live = LiveStream(team.live, team.namespace(self.me))
            self.frames: list[int] = []
            self.bounds = team.live_bounds()
            self.source_name = f"live:{team.namespace(self.me)}"  # what checkpoints and the status name
        else:
            self.dataset = (
                dataset
                if dataset is not None
                else open_dataset(cfg.dataset, config_path=None if team.file is None else team.file)
            )
            self.frames = self._share(len(self.dataset))
            self.bounds = self.dataset.bounds
            self.source_name = cfg.dataset
        self._first: list[Frame] = []  # a live source's first frames, taken while waiting for them
        self.map_cfg = team.map_config(self.me, cfg.device)
        grid_dim = self.map_cfg.grid.n_levels * self.map_cfg.grid.n_features
        self.decoders = decoders if decoders is not None else load_decoders(self.map_cfg.decoder, grid_dim)
        self.key = cfg.transport.team_key()
        self.keyring = cfg.transport.keyring(self.me)  # ConfigError naming the key file when it is missing or open
        self.initial = team.initial_map(self.bounds)
        self._build()
        if not torch.equal(self.initial.theta, self.mapper.theta.detach().cpu()):
            raise RuntimeError("the Mapper's grid does not start from initial_map(); they must build it alike")
        self.checkpoint_round: int | None = None  # round of the last checkpoint written or loaded
        self._snapshot: bytes | None = None  # what the snapshot queryable serves (pre-encoded)
        self._signals: queue.SimpleQueue = queue.SimpleQueue()  # stop requests (safe to put from a signal handler)
        self._stop_reason: str | None = None
        self._net: Network | None = None
        self._stream_start, self._stream_cursor = 0.0, 0  # when (monotonic) and at which cursor streaming began
        self._policy_frame: bytes | None = None  # the operator's link table of the checkpoint resumed from
        self._roster_frame: bytes | None = None  # and its roster update (docs/security.md, "Roster updates")
        self._round_s = max(cfg.team.daemon.round_period_s, 0.1)  # seconds per round (moving average): budgets
        self._smallest = self.protocol.smallest_message()  # bytes of a map message without entries: no budget below
        self._measured: dict[int, MeasuredBudget] = {}  # per peer: the budget of an edge without a declared one
        self.cfg.check_map_budget(self._smallest)

    def _share(self, n: int) -> list[int]:
        """This agent's frames of a dataset of ``n``: its split share (centralized: every agent's, in order)."""
        team = self.cfg.team.team
        if self.method == "centralized":  # the oracle: one agent streams every agent's frames in order
            return sorted(f for a in range(team.n_agents) for f in agent_frames(n, team.n_agents, a, team.split))
        return agent_frames(n, team.n_agents, self.me, team.split)

    def _build(self) -> None:
        """A fresh team member: mapper, consensus agent, peer protocol (also after a rejected checkpoint)."""
        mapper = Mapper(self.map_cfg, self.bounds, self.decoders, grid_seed=self.cfg.team.team.seed)
        agent: ConsensusAgent = make_agent(self.method, self.me, mapper, self.cfg.team.consensus_config())
        codec = Codec(self.cfg.team.codec, self.key, self.me, keyring=self.keyring)
        bounds = Bounds.for_optimiser(self.cfg.team.bounds, self.map_cfg.mapper, self.cfg.team.consensus.primal_steps)
        rows = mapper.field.grid.level_rows()
        protocol = PeerProtocol.for_agent(codec, self.initial, agent, self.budget, bounds, rows)
        self.member = TeamMember(
            self.me,
            self.frames,
            mapper,
            agent,
            protocol,
            communicates=self.method not in SILENT_METHODS,
            on_rejected=self._rejected,
        )

    def budget(self, peer: int) -> int | None:
        """Bytes per map message to ``peer``: its edge's budget_bytes, else [transport] map_budget, else 80 % of what
        the edge's declared rate carries in a round, else what it carries as measured (exchange/budget.py)."""
        policy = (self.cfg.team.links if self._net is None else self._net.node.table).policy(self.me, peer)
        explicit = policy.budget_bytes if policy.budget_bytes is not None else self.cfg.transport.map_budget_bytes
        if explicit is not None or policy.rate_bytes_per_s is not None or self._net is None:
            return edge_budget(explicit, policy.rate_bytes_per_s, self._round_s)
        edge = self._measured.setdefault(peer, MeasuredBudget(self._smallest, self.cfg.team.codec.max_message_bytes))
        return edge.next(*self._net.map_edges.get(peer, (0, 0.0)), self._round_s)

    @property
    def mapper(self) -> Mapper:
        return self.member.mapper

    @property
    def agent(self) -> ConsensusAgent:
        return self.member.agent

    @property
    def protocol(self) -> PeerProtocol:
        return self.member.protocol

    @property
    def cursor(self) -> int:
        """Frames of this agent's share streamed in so far."""
        return self.member.cursor

    @property
    def net(self) -> Network:
        """The network thread (while :meth:`run` runs)."""
        assert self._net is not None
        return self._net

    # -- lifetime ----------------------------------------------------------------------------------------------
    def request_stop(self, reason: str) -> None:
        """Finish the current round, write a checkpoint and return from run() (callable from a signal handler)."""
        self._signals.put(reason)

    def run(self) -> dict[str, Any]:
        """Map until stopped (request_stop), ``cfg.rounds`` or ``cfg.duration_s``; returns a summary."""
        log_start(self)
        self.resume()
        start = self._stream_start = time.monotonic()
        self._stream_cursor = self.cursor
        node = Node(
            self.cfg.transport,
            self.me,
            Codec(self.cfg.team.codec, self.key, self.me, keyring=self.keyring),
            table=self.cfg.team.links,
            seed=self.cfg.team.team.seed,
            snapshot_provider=lambda: self._snapshot,
            status_period_s=self.cfg.team.daemon.status_period_s,
            streams=self._streams(),
            history=self._latched(),
            team=self.keyring.members(self.cfg.team.team.n_agents) - {self.me},  # whose messages the bus lets in
            policy_frame=self._policy_frame,
            roster_frame=self._roster_frame,
        )
        node.open()
        try:
            self._net = Network(node)
            self._net.start()
            try:
                self._send(self.protocol.acks(self.protocol.receiver.senders()))  # after a resume: our bases
                while not self._should_stop(start):
                    began = time.monotonic()
                    if self._waiting_for_stream(start):
                        self._wait(WAIT_POLL_S)
                        continue
                    self.round()
                    self._wait(self.cfg.team.daemon.round_period_s - (time.monotonic() - began))
                # the stop: 1. the final checkpoint, 2. the network thread, 3. Zenoh (each bounded: docs/network.md)
                path, size, seconds = self.checkpoint(clean=True)
            finally:
                self._net.stop()
        finally:
            closed = node.close()
        error, self._net = self._net.error, None
        live = {} if self.live is None else live_fields(self.live)
        frames = (
            f"{self.cursor}/{len(self.frames)} frames"
            if self.live is None
            else f"{self.cursor} live frames mapped of {live['frames_received']} received ({live['frames_dropped']} "
            f"dropped, {live['frames_unpaired']} unpaired, lag {live['source_lag_s']} s)"
        )
        self.log.event(
            "stop",
            f"stopped ({self._stop_reason or 'network error'}) at round {self.agent.round}, "
            f"{frames}; checkpoint {path} ({format_bytes(size)} in {seconds:.2f} s)"
            f"{'' if closed else '; Zenoh still closing (a link is down): not waited for'}",
            reason=self._stop_reason,
            round=self.agent.round,
            frames=self.cursor,
            zenoh_closed=closed,
            **live,
        )
        if error is not None:
            raise UdonError(f"the network thread failed: {error}") from error
        return {
            "round": self.agent.round,
            "frames": self.cursor,
            "reason": self._stop_reason,
            "checkpoint": str(path),
            "maps_applied": self._maps_applied(),
            "zenoh_closed": closed,
        }

    def _should_stop(self, start: float) -> bool:
        try:
            self._stop_reason = self._signals.get_nowait()
        except queue.Empty:
            pass
        if self._stop_reason is None and self.cfg.rounds is not None and self.agent.round >= self.cfg.rounds:
            self._stop_reason = f"{self.cfg.rounds} rounds done"
        if self._stop_reason is None and self.cfg.duration_s is not None:
            if time.monotonic() - start >= self.cfg.duration_s:
                self._stop_reason = f"{self.cfg.duration_s:g} s elapsed"
        if self._stop_reason is None and self._net is not None and self._net.error is not None:
            self._stop_reason = "network error"
        return self._stop_reason is not None

    def _wait(self, seconds: float) -> None:
        """Sleep ``seconds`` (what is left of ``round_period_s``) unless a stop request comes first."""
        if seconds > 0 and self._stop_reason is None:
            try:
                self._stop_reason = self._signals.get(timeout=seconds)
            except queue.Empty:
                pass

    # -- one round of Algorithm 1 ------------------------------------------------------------------------------
    def round(self) -> RoundStats:
        """One round: send, receive and re-announce, new frame, consensus round, then snapshot, report, checkpoint."""
        net, m = self._net, self.member
        assert net is not None, "round() runs inside run()"
        began = time.monotonic()
        peers = sorted(net.peers())
        self._send(m.send(peers))  # 1. Theta_i^t, u_i^t (the Node's links shape them and may drop them)
        arrivals = [a for item in net.take() if (a := self._arrival(item)) is not None]
        self._send(m.receive(arrivals, sorted(net.peers()), time.monotonic()))  # 2. what arrived, 3. acks
        if self.live is None:
            stats = m.step(self.dataset, frame_due=self._frame_due())  # 4. a frame when due, 5. the consensus round
        else:  # 4. the frames that arrived (the newest few), 5. the consensus round
            stats = m.step_with(self._first or self.live.take(time.time()))
            self._first = []
        if self.agent.round == 1 or self.agent.round % self.cfg.team.daemon.snapshot_every_rounds == 0:
            self._snapshot = self.protocol.sender.encode_snapshot(self._current_message())
        round_s = time.monotonic() - began
        self._round_s = 0.9 * self._round_s + 0.1 * max(round_s, self.cfg.team.daemon.round_period_s)
        report_round(self, stats, round_s)
        every = self.cfg.team.checkpoint.every_rounds
        if every and self.agent.round % every == 0:
            path, size, seconds = self.checkpoint(clean=False)
            self.log.event(
                "checkpoint",
                f"checkpoint round {self.agent.round} -> {path} ({format_bytes(size)} in {seconds:.2f} s)",
                round=self.agent.round,
                path=str(path),
                bytes=size,
                seconds=seconds,
            )
        return stats

    def _send(self, items: list[Outgoing]) -> None:
        assert self._net is not None
        for out in items:
            (self._net.send_map if out.channel == MAP else self._net.send_ack)(out.peer, out.data)

    def _arrival(self, item: Received | PeerEvent | RosterChange) -> Arrival | None:
        """A map or control message for the member; peers joining and leaving and roster updates are handled here."""
        if isinstance(item, (PeerEvent, RosterChange)):
            self._on_event(item)
            return None
        return Arrival(item.sender, MAP if item.kind == "map" else CONTROL, item.payload)

    # -- a live source -----------------------------------------------------------------------------------------------
    def _streams(self) -> dict[str, Any]:
        """{key: sink} of the live source's keys (none for a dataset): the Zenoh callbacks only enqueue."""
        if self.live is None:
            return {}
        return {key: functools.partial(self._put, role) for role, key in self.live.keys.items()}

    def _latched(self) -> tuple[str, ...]:
        """The live keys whose publishers' cached last sample is fetched at start (published once, transient
        local: tf_static, and camera info where a driver latches it)."""
        if self.live is None:
            return ()
        return tuple(self.live.keys[r] for r in ("tf_static", "camera_info") if r in self.live.keys)

    def _put(self, role: str, payload: bytes) -> None:
        assert self.live is not None
        self.live.put(role, payload, time.time())

    def _waiting_for_stream(self, start: float) -> bool:
        """True while a live agent has no frame to map yet (it takes the first one here); DataError after wait_s."""
        if self.live is None or self.mapper.current is not None or self._first:
            return False
        self._first = self.live.take(time.time())
        if self._first:
            return False
        waited = time.monotonic() - start
        if waited > self.cfg.team.live.wait_s:
            raise DataError(
                f"agent {self.me}: no frame came on its live stream in {waited:.0f} s "
                f"([live] wait_s); {self.live.waiting_for()}. Check that the robot (or udon-feed) "
                "publishes on these keys and reaches this agent's endpoints (--listen / --connect)"
            )
        assert self._net is not None
        self._net.set_status(
            self.agent.round, self.cursor, {}, {"method": self.method, "state": "waiting", **live_fields(self.live)}
        )
        return True

    def _frame_due(self) -> bool:
        rate = self.cfg.frame_rate
        if rate is None:
            return True
        return time.monotonic() >= self._stream_start + (self.cursor - self._stream_cursor) / rate

    def _current_message(self) -> MapMessage:
        """Theta_i, u_i at version = round (what make_message gives every peer this round)."""
        return MapMessage(self.me, self.agent.round, self.mapper.theta.detach().clone(), self.mapper.counters.clone())

    def _on_event(self, event: PeerEvent | RosterChange) -> None:
        if isinstance(event, RosterChange):  # a revoked peer's maps, duals and replica go: it may not shape ours
            self.member.forget(*sorted(event.revoked))
            said = f"revoked {sorted(event.revoked) or 'none'}, added {sorted(event.added) or 'none'}"
            self.log.event("roster", f"roster version {event.version} adopted: {said}", version=event.version)
            if self.me in event.revoked:  # the team refuses us from now on: say so loudly, map on alone (security.md)
                self.log.event("revoked", f"this robot ({self.me}) is revoked: no peer accepts its messages any more")
        elif event.joined:
            self.log.event("peer_joined", f"peer {event.agent} joined", peer=event.agent)
            if self.member.communicates:  # tell it what we hold of its map (after our restart)
                self._send(self.protocol.acks([event.agent]))
        else:
            self.log.event("peer_left", f"peer {event.agent} left (its duals and replica are kept)", peer=event.agent)

    def _rejected(self, peer: int, err: Rejected, first: bool) -> None:
        assert self._net is not None
        self._net.note_rejected(peer, err.reason_code)
        if first and err.reason_code not in BENIGN:
            self.log.event(
                "rejected",
                f"rejected a message of peer {peer}: {err} (reported once per peer and reason)",
                peer=peer,
                reason=err.reason_code,
            )

    def _maps_applied(self) -> dict[int, int]:
        return {p: s.maps_applied for p, s in sorted(self.protocol.stats.items()) if s.maps_applied}

    # -- checkpoints ---------------------------------------------------------------------------------------------
    def checkpoint(self, *, clean: bool) -> tuple[str, int, float]:
        """Write the checkpoint (``clean``: on exit, every map version sent is in it); (path, bytes, seconds)."""
        began = time.perf_counter()
        agent_state = self.agent.state_dict(held=self.protocol.receiver.replica)  # peers' maps once: the receiver's
        problem = agent_state["problem"]  # the Mapper's state: theta / counters are cpu copies (saved once)
        payload = {
            "agent_id": self.me,
            "team": self.cfg.transport.team,
            "method": self.method,
            "dataset": self.source_name,
            "round": self.agent.round,
            "frames_mapped": self.cursor,
            "written_at": time.time(),
            "theta": problem["theta"],
            "counters": problem["counters"],
            "config": self.cfg.team.describe(self.me, self.cfg.device),
            "agent": agent_state,
            "protocol": self.protocol.state_dict(),
            "frames": list(self.frames),
            "cursor": self.cursor,
            "clean": clean,
            "policy": self._net.node.policy_frame if self._net is not None else self._policy_frame,
            "roster": self._net.node.roster_frame if self._net is not None else self._roster_frame,
        }
        size = save_checkpoint(self.cfg.checkpoint_path, payload)
        self.checkpoint_round = self.agent.round
        return str(self.cfg.checkpoint_path), size, time.perf_counter() - began

    def resume(self) -> bool:
        """Load the checkpoint if there is one; a corrupt or mismatched one is reported, set aside, not used."""
        path = self.cfg.checkpoint_path
        expect = {
            "agent_id": self.me,
            "team": self.cfg.transport.team,
            "method": self.method,
            "dataset": self.source_name,
            "shape": tuple(self.mapper.theta.shape),
        }
        try:
            data = load_checkpoint(path, expect=expect)
            if list(data["frames"]) != list(self.frames):
                raise CheckpointError(
                    f"checkpoint {path} holds another frame list (the dataset's length or "
                    "team.split / team.n_agents changed)"
                )
            self._load(data)
        except FileNotFoundError:
            return False
        except (CheckpointError, KeyError, TypeError, ValueError, RuntimeError) as err:
            aside = set_aside(path)
            self.log.event(
                "checkpoint_rejected",
                f"not resuming: {err}; moved it to {aside}, starting fresh",
                reason=str(err),
                moved_to=str(aside),
            )
            self._build()  # loading may have changed part of the state
            return False
        self.log.event(
            "resumed",
            f"resumed from {path} at round {data['round']}"
            f"{'' if data['clean'] else f' (continuing at round {self.agent.round})'}, "
            f"{self.cursor}/{len(self.frames)} frames",
            round=data["round"],
            continue_round=self.agent.round,
            frames=self.cursor,
            path=str(path),
        )
        return True

    def _load(self, data: dict[str, Any]) -> None:
        agent_state = data["agent"]
        if not data["clean"] and self.member.communicates:
            # killed without a final checkpoint: versions up to round + K - 1 may have reached peers, which ignore
            # versions they already hold; continue past them so peers take our next map at once
            agent_state = {**agent_state, "round": int(agent_state["round"]) + self.cfg.team.checkpoint.every_rounds}
        self.agent.load_state_dict(agent_state, held=functools.partial(self.protocol.stored_replica, data["protocol"]))
        self.protocol.load_state_dict(data["protocol"], clean=bool(data["clean"]))
        self.member.cursor = int(data["cursor"])
        self.checkpoint_round = int(data["round"])
        self._policy_frame = data["policy"] if isinstance(data.get("policy"), bytes) else None  # Node checks them again
        self._roster_frame = data["roster"] if isinstance(data.get("roster"), bytes) else None


def run(cfg: DaemonConfig, *, handle_signals: bool = True) -> dict[str, Any]:
    """The udon-agent process: build the daemon, stop it cleanly on SIGINT/SIGTERM (a second signal at least
    ABORT_AFTER_S later aborts without a checkpoint), run it. Returns the summary of AgentDaemon.run().

    Signals that come together count once: when a multi-threaded parent (``udon demo``) dies, Linux sends the
    parent-death SIGTERM once per exiting thread, and that must still end in a final checkpoint."""
    torch.set_num_threads(cfg.team.daemon.threads)
    daemon = AgentDaemon(cfg)
    if handle_signals:
        first: list[float] = []  # monotonic time of the first stop signal

        def on_signal(signum: int, _frame: Any) -> None:
            now = time.monotonic()
            if first and now - first[0] >= ABORT_AFTER_S:
                raise KeyboardInterrupt
            if not first:
                first.append(now)
                daemon.request_stop(signal.Signals(signum).name)

        previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        return daemon.run()
    finally:
        if handle_signals:
            for s, handler in previous.items():
                signal.signal(s, handler)
