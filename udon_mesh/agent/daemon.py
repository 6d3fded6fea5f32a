"""AgentDaemon: one robot's long-running mapper, driving a consensus agent over the Zenoh bus (Algorithm 1).

The same agent class and the same round as the in-process simulator (udon_mesh/sim/simulator.py): every round
the daemon sends Theta_i, u_i (MapSender bytes) to every live peer (none at round 0: the map is still the common
Theta_initial), takes what arrived (maps -> MapReceiver -> agent.receive, acks and snapshot requests ->
MapSender.on_ack, NeedSnapshot -> fetch the peer's snapshot), streams in its next frame when one is due, and
runs ``agent.local_step()`` (dual updates, B primal steps); with UDON's matched steps it then sends each peer its
step record. After its frames it keeps mapping its keyframes. ``[daemon] schedule = "synchronous"`` starts the
rounds on the wall clock's multiples of ``round_period_s`` and takes the peers' maps ``listen_s`` after sending.

Two threads. The agent thread (the caller of :meth:`AgentDaemon.run`) owns the map, the consensus agent and
the map codec; the network thread owns the :class:`transport.node.Node` (with its own codec for status and
policy messages) and only moves bytes, so link shaping, udon-link policy changes and status messages keep their
timing however long a round takes. They talk through queues.
"""

from __future__ import annotations

import math
import queue
import signal
import time
from typing import Any

import torch

from transport.bus import PeerEvent, Received
from transport.codec import (MAP_KINDS, Codec, MapReceiver, MapSender, NeedSnapshot, Rejected, RejectionLog,
                             decode_steps, encode_steps)
from transport.node import Node
from udon_mesh.agent.checkpoint import load_checkpoint, save_checkpoint, set_aside
from udon_mesh.agent.config import SILENT_METHODS, DaemonConfig, TeamConfig
from udon_mesh.agent.network import Network, SnapshotReply
from udon_mesh.agent.status import RoundRow, StatusLog, format_bytes
from udon_mesh.consensus.base import ConsensusAgent, RoundStats
from udon_mesh.consensus.factory import make_agent
from udon_mesh.consensus.messages import MapMessage, initial_map as team_initial_map
from udon_mesh.data.frame import RGBDDataset, SceneBounds
from udon_mesh.data.registry import open_dataset
from udon_mesh.data.splits import agent_frames
from udon_mesh.errors import CheckpointError, UdonError
from udon_mesh.map.decoders import Decoders, load_decoders
from udon_mesh.optim.mapper import Mapper

BENIGN = ("replay", "stale")  # a duplicate or an older map than the one we hold: not worth a log line
CONTROL_KINDS = ("ack", "snapshot_request", "steps")  # envelopes that come on the ack key
ABORT_AFTER_S = 1.0  # a second SIGINT/SIGTERM this long after the first aborts without the final checkpoint


class AgentDaemon:
    """One robot of the team (``cfg.agent_id``): its share of the dataset, its map, its consensus agent."""

    def __init__(self, cfg: DaemonConfig, *, log: StatusLog | None = None, dataset: RGBDDataset | None = None,
                 decoders: Decoders | None = None) -> None:
        team = cfg.team
        self.cfg = cfg
        self.me = cfg.agent_id
        self.method = team.team.method
        self.log = log or StatusLog(self.me, json_lines=cfg.log_json, period_s=team.daemon.log_period_s)
        self.communicates = self.method not in SILENT_METHODS
        check_device(cfg.device)
        self.dataset = dataset if dataset is not None else open_dataset(
            cfg.dataset, config_path=None if team.file is None else team.file)
        n = len(self.dataset)
        split = team.team.split
        if self.method == "centralized":  # the oracle: one agent streams every agent's frames in order
            self.frames = sorted(f for a in range(team.team.n_agents) for f in agent_frames(n, team.team.n_agents, a, split))
        else:
            self.frames = agent_frames(n, team.team.n_agents, self.me, split)
        self.map_cfg = team.map_config(self.me, cfg.device)
        grid_dim = self.map_cfg.grid.n_levels * self.map_cfg.grid.n_features
        self.decoders = decoders if decoders is not None else load_decoders(self.map_cfg.decoder, grid_dim)
        self.key = cfg.transport.team_key()
        self.codec_cfg = team.codec
        self._build()
        self.initial = initial_map(team, self.dataset.bounds)
        if not torch.equal(self.initial.theta, self.mapper.theta.detach().cpu()):
            raise RuntimeError("the Mapper's grid does not start from initial_map(); they must build it alike")
        self.sender = MapSender(self.codec, self.initial)  # a new epoch per process: peers re-base on it
        self.receiver = MapReceiver(self.codec, self.initial)
        self.cursor = 0  # frames of self.frames consumed
        self.maps_applied: dict[int, int] = {}  # per peer: maps decoded and handed to the agent
        self.maps_sent: dict[int, int] = {}  # per peer: map messages offered to the link
        self.snapshots = 0  # peer snapshots fetched and applied
        self.rejections = RejectionLog()  # codec rejections of peer messages (first one of each kind is logged)
        self.checkpoint_round: int | None = None  # round of the last checkpoint written or loaded
        self._snapshot: bytes | None = None  # what the snapshot queryable serves (pre-encoded)
        self._snapshot_wait: set[int] = set()  # peers whose snapshot we asked for
        self._timing_warned: set[int] = set()  # synchronous schedule: peers whose maps came outside listen_s
        self._signals: queue.SimpleQueue = queue.SimpleQueue()  # stop requests (safe to put from a signal handler)
        self._stop_reason: str | None = None
        self._net: Network | None = None
        self._stream_start, self._stream_cursor = 0.0, 0  # when (monotonic) and at which cursor streaming began

    def _build(self) -> None:
        """A fresh mapper, consensus agent and map codec (also after a rejected checkpoint)."""
        self.mapper = Mapper(self.map_cfg, self.dataset.bounds, self.decoders, grid_seed=self.cfg.team.team.seed)
        self.agent: ConsensusAgent = make_agent(self.method, self.me, self.mapper, self.cfg.team.consensus_config())
        self.codec = Codec(self.codec_cfg, self.key, self.me)

    # -- lifetime ----------------------------------------------------------------------------------------------
    def request_stop(self, reason: str) -> None:
        """Finish the current round, write a checkpoint and return from run() (callable from a signal handler)."""
        self._signals.put(reason)

    def run(self) -> dict[str, Any]:
        """Map until stopped (request_stop), ``cfg.rounds`` or ``cfg.duration_s``; returns a summary."""
        self._log_start()
        self.resume()
        start = self._stream_start = time.monotonic()
        self._stream_cursor = self.cursor
        node = Node(self.cfg.transport, self.me, Codec(self.codec_cfg, self.key, self.me), table=self.cfg.team.links,
                    seed=self.cfg.team.team.seed, snapshot_provider=lambda: self._snapshot,
                    status_period_s=self.cfg.team.daemon.status_period_s)
        with node:
            self._net = Network(node, snapshot_timeout_s=self.cfg.team.daemon.snapshot_timeout_s)
            self._net.start()
            try:
                self._ack_replicas()
                if self.cfg.team.daemon.schedule == "synchronous":
                    self._pace(time.monotonic())  # the first round starts on a slot too
                while not self._should_stop(start):
                    began = time.monotonic()
                    self.round()
                    self._pace(began)
            finally:
                self._net.stop()
        error, self._net = self._net.error, None
        path, size, seconds = self.checkpoint(clean=True)
        self.log.event("stop", f"stopped ({self._stop_reason or 'network error'}) at round {self.agent.round}, "
                       f"{self.cursor}/{len(self.frames)} frames; checkpoint {path} ({format_bytes(size)} in "
                       f"{seconds:.2f} s)", reason=self._stop_reason, round=self.agent.round, frames=self.cursor)
        if error is not None:
            raise UdonError(f"the network thread failed: {error}") from error
        return {"round": self.agent.round, "frames": self.cursor, "reason": self._stop_reason,
                "checkpoint": str(path), "maps_applied": dict(self.maps_applied)}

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

    def _pace(self, began: float) -> None:
        """Wait out ``round_period_s``, or with the synchronous schedule until the wall clock's next multiple of
        it (the next common slot; a round that overran skips to the one after)."""
        d = self.cfg.team.daemon
        if d.schedule == "synchronous":
            now = time.time()
            left = (math.floor(now / d.round_period_s) + 1) * d.round_period_s - now
        else:
            left = d.round_period_s - (time.monotonic() - began)
        self._wait(left)

    def _wait(self, seconds: float) -> None:
        """Sleep ``seconds`` unless a stop request comes first."""
        if seconds > 0 and self._stop_reason is None:
            try:
                self._stop_reason = self._signals.get(timeout=seconds)
            except queue.Empty:
                pass

    # -- one round of Algorithm 1 ------------------------------------------------------------------------------
    def round(self) -> RoundStats:
        """One round: send, receive, new frame, consensus round (dual updates + B primal steps), report."""
        net, a = self._net, self.agent
        assert net is not None, "round() runs inside run()"
        began = time.monotonic()
        # 1. send Theta_i^t, u_i^t to every live peer (the Node's links shape and may drop them); at round 0 the
        #    map is still Theta_initial, which every peer holds, so there is nothing to send yet
        if self.communicates and a.round > 0:
            for peer in sorted(net.peers()):
                net.send_map(peer, self.sender.encode(peer, a.make_message(peer)))
                self.maps_sent[peer] = self.maps_sent.get(peer, 0) + 1
        # 2. take what arrived: maps, acks, snapshot requests and answers, peers joining and leaving (with the
        #    synchronous schedule first give the peers' maps of this slot listen_s to come)
        if self.cfg.team.daemon.schedule == "synchronous":
            self._wait(self.cfg.team.daemon.listen_s)
        for item in net.take():
            self._on_incoming(item)
        #    and re-announce what we hold of each live peer's map (one ack attempt per peer per round, as the
        #    simulator does: on a lossy link the sender learns a recent base even when the ack after a map is lost)
        if self.communicates:
            self._ack_replicas(net.peers())
        # 3. a new frame arrives (when the camera has one: frame_rate, else every round)
        if self.cursor < len(self.frames) and self._frame_due():
            self.mapper.add_frame(self.dataset[self.frames[self.cursor]])
            self.cursor += 1
        # 4. consensus round: dual updates for the peers heard (Eq. 6), B primal steps (Eq. 7), counters (Eq. 4)
        stats = a.local_step()
        #    UDON's matched steps: tell each live peer which steps this round took on its edge (ack key)
        for peer in sorted(net.peers()) if self.communicates else ():
            record = a.step_record(peer)
            if record is not None:
                net.send_ack(peer, encode_steps(self.codec, peer, record))
        # 5. serve a fresh snapshot every few rounds, report, checkpoint every K rounds
        if a.round == 1 or a.round % self.cfg.team.daemon.snapshot_every_rounds == 0:
            self._snapshot = self.sender.encode_snapshot(self._current_message())
        self._report(stats, time.monotonic() - began)
        every = self.cfg.team.checkpoint.every_rounds
        if every and a.round % every == 0:
            path, size, seconds = self.checkpoint(clean=False)
            self.log.event("checkpoint", f"checkpoint round {a.round} -> {path} ({format_bytes(size)} in "
                           f"{seconds:.2f} s)", round=a.round, path=str(path), bytes=size, seconds=seconds)
        return stats

    def _frame_due(self) -> bool:
        rate = self.cfg.frame_rate
        if rate is None:
            return True
        return time.monotonic() >= self._stream_start + (self.cursor - self._stream_cursor) / rate

    def _current_message(self) -> MapMessage:
        """Theta_i, u_i at version = round (what make_message gives every peer this round)."""
        return MapMessage(self.me, self.agent.round, self.mapper.theta.detach().clone(), self.mapper.counters.clone())

    # -- incoming ------------------------------------------------------------------------------------------------
    def _on_incoming(self, item: Received | PeerEvent | SnapshotReply) -> None:
        if isinstance(item, PeerEvent):
            self._on_peer(item)
        elif isinstance(item, SnapshotReply):
            self._snapshot_wait.discard(item.peer)
            if item.data is not None:
                self._on_map(item.peer, item.data, snapshot=True)
        elif item.kind == "map":
            self._on_map(item.sender, item.payload, arrived=item.time)
        elif item.kind in ("ack", "snapshot_request"):  # bus kinds; the envelope says which control it is
            try:
                env = self.codec.open(item.payload, sender=item.sender, kinds=CONTROL_KINDS)
                if env.kind != "steps":
                    self.sender.on_ack(env)
                elif (record := decode_steps(env, self.me)) is not None and self.communicates:
                    self.agent.receive_steps(item.sender, record)
            except Rejected as err:
                self._rejected(item.sender, err)

    def _on_map(self, peer: int, data: bytes, *, snapshot: bool = False, arrived: float | None = None) -> None:
        try:
            env = self.codec.open(data, sender=peer, kinds=MAP_KINDS)
            if arrived is not None:
                self.check_slot_timing(peer, env.timestamp, arrived)
            msg = self.receiver.receive(env)
        except NeedSnapshot:  # a delta against a version we do not hold (we or it restarted): get its snapshot
            if peer not in self._snapshot_wait and not snapshot:
                self._snapshot_wait.add(peer)
                self._net.fetch_snapshot(peer, self.receiver.snapshot_request_for(peer))
            return
        except Rejected as err:
            self._rejected(peer, err)
            return
        if not self.communicates:
            return
        self.agent.receive(peer, msg)
        self.maps_applied[peer] = self.maps_applied.get(peer, 0) + 1
        self.snapshots += snapshot
        ack = self.receiver.ack_for(peer)
        if ack is not None:
            self._net.send_ack(peer, ack)

    def check_slot_timing(self, peer: int, stamped: float, arrived: float) -> None:
        """Synchronous schedule: say once per peer when its map arrived more than listen_s from the moment its clock
        stamped it (``stamped``: the envelope's wall-clock time; ``arrived``: time.monotonic() at receipt), i.e. when
        the two clocks or the link are too far apart for both ends to pair the maps of the same slot."""
        d = self.cfg.team.daemon
        if d.schedule != "synchronous" or peer in self._timing_warned:
            return
        delay = time.time() - (time.monotonic() - arrived) - stamped  # our clock at arrival minus the peer's stamp
        if abs(delay) > d.listen_s:
            self._timing_warned.add(peer)
            self.log.event("slot_timing", f"peer {peer}'s map arrived {delay:+.3f} s after its clock stamped it, more "
                           f"than listen_s = {d.listen_s:g} s: the two ends cannot pair the maps of a slot, so their "
                           "dual steps are undone (synchronise the clocks, e.g. NTP, or raise listen_s)",
                           peer=peer, delay_s=round(delay, 4))

    def _on_peer(self, event: PeerEvent) -> None:
        if event.joined:
            self.log.event("peer_joined", f"peer {event.agent} joined", peer=event.agent)
            ack = self.receiver.ack_for(event.agent)  # tell it what we hold of its map (after our restart)
            if ack is not None:
                self._net.send_ack(event.agent, ack)
        else:
            self.log.event("peer_left", f"peer {event.agent} left (its duals and replica are kept)",
                           peer=event.agent)

    def _ack_replicas(self, peers: set[int] | None = None) -> None:
        """Tell every peer whose map we hold (only those in ``peers`` if given) which of its versions we hold, so
        that its next map is a delta against one of them (after a resume, and every round: wire-format "Bases")."""
        for peer in self.receiver.senders():
            if peers is not None and peer not in peers:
                continue
            ack = self.receiver.ack_for(peer)
            if ack is not None:
                self._net.send_ack(peer, ack)

    def _rejected(self, peer: int, err: Rejected) -> None:
        self._net.note_rejected(peer, err.reason_code)
        if self.rejections.first_time(peer, err.reason_code) and err.reason_code not in BENIGN:
            self.log.event("rejected", f"rejected a message of peer {peer}: {err} (reported once per peer and reason)",
                           peer=peer, reason=err.reason_code)

    # -- reporting -----------------------------------------------------------------------------------------------
    def _report(self, stats: RoundStats, round_s: float) -> None:
        net = self._net
        losses = {k: v for k, v in (("reconstruction", stats.reconstruction), ("dual", stats.dual),
                                    ("l2", stats.l2), ("dual_norm", stats.dual_norm)) if math.isfinite(v)}
        rejected = sum(n for peer in self.rejections.as_dict().values() for n in peer.values())
        extra = {
            "method": self.method,
            "dataset": self.cfg.dataset,
            "frames_total": len(self.frames),
            "state": "streaming" if self.cursor < len(self.frames) else "mapping",
            "round_s": round(round_s, 4),
            "heard": list(stats.heard),
            "maps_applied": {str(p): n for p, n in sorted(self.maps_applied.items())},
            "maps_sent": {str(p): n for p, n in sorted(self.maps_sent.items())},
            "snapshots": self.snapshots,
            "maps_superseded": net.superseded,
            "rejected": rejected,
            "checkpoint_round": self.checkpoint_round,
            "device": self.cfg.device,
        }
        if (steps := self.agent.step_counts()) is not None:  # UDON's matched steps
            extra["dual_steps"] = steps
        net.set_status(stats.round + 1, self.cursor, losses, extra)
        self.log.round(RoundRow(
            round=stats.round + 1, frames=self.cursor, frames_total=len(self.frames), losses=losses,
            peers=tuple(sorted(net.peers())), heard=stats.heard, maps_applied=sum(self.maps_applied.values()),
            bytes_in=net.bytes_in, bytes_out=net.bytes_out, round_s=round_s, rejected=rejected,
        ))

    def _log_start(self) -> None:
        t = self.cfg.transport
        frames = f"frames {self.frames[0]}..{self.frames[-1]} ({len(self.frames)})" if self.frames else "no frames"
        self.log.event(
            "start",
            f"team '{t.team}' ({self._method_label()}, {self.cfg.team.team.n_agents} agents) | dataset "
            f"{self.cfg.dataset}: {frames} | map {list(self.mapper.theta.shape)} on {self.cfg.device} | listen "
            f"{list(t.listen) or ['tcp/127.0.0.1:0']} connect {list(t.connect)} | checkpoint {self.cfg.checkpoint_path}",
            team=t.team, method=self.method, silent_edges=self.agent.cfg.silent_edges, frames=len(self.frames),
            listen=list(t.listen), connect=list(t.connect), checkpoint=str(self.cfg.checkpoint_path))

    def _method_label(self) -> str:
        """The method as the logs name it: UDON with its silent-edge rule (anchor or the paper's drop)."""
        if self.method != "udon":
            return self.method
        return f"udon, silent edges: {self.agent.cfg.silent_edges}"

    # -- checkpoints ---------------------------------------------------------------------------------------------
    def checkpoint(self, *, clean: bool) -> tuple[str, int, float]:
        """Write the checkpoint (``clean``: on exit, every map version sent is in it); (path, bytes, seconds)."""
        began = time.perf_counter()
        agent_state = self.agent.state_dict()
        problem = agent_state["problem"]  # the Mapper's state: theta / counters are cpu copies (saved once)
        payload = {
            "agent_id": self.me,
            "team": self.cfg.transport.team,
            "method": self.method,
            "dataset": self.cfg.dataset,
            "round": self.agent.round,
            "frames_mapped": self.cursor,
            "written_at": time.time(),
            "theta": problem["theta"],
            "counters": problem["counters"],
            "config": self.cfg.team.describe(self.me, self.cfg.device),
            "agent": agent_state,
            "codec": {"codec": self.codec.state_dict(), "receiver": self.receiver.state_dict()},
            "frames": list(self.frames),
            "cursor": self.cursor,
            "clean": clean,
            "stats": {"maps_applied": dict(self.maps_applied), "maps_sent": dict(self.maps_sent),
                      "snapshots": self.snapshots},
        }
        size = save_checkpoint(self.cfg.checkpoint_path, payload)
        self.checkpoint_round = self.agent.round
        return str(self.cfg.checkpoint_path), size, time.perf_counter() - began

    def resume(self) -> bool:
        """Load the checkpoint if there is one; a corrupt or mismatched one is reported, set aside, not used."""
        path = self.cfg.checkpoint_path
        expect = {"agent_id": self.me, "team": self.cfg.transport.team, "method": self.method,
                  "dataset": self.cfg.dataset, "shape": tuple(self.mapper.theta.shape)}
        try:
            data = load_checkpoint(path, expect=expect)
            if list(data["frames"]) != list(self.frames):
                raise CheckpointError(f"checkpoint {path} holds another frame list (the dataset's length or "
                                      "team.split / team.n_agents changed)")
            self._load(data)
        except FileNotFoundError:
            return False
        except (CheckpointError, KeyError, TypeError, ValueError, RuntimeError) as err:
            aside = set_aside(path)
            self.log.event("checkpoint_rejected", f"not resuming: {err}; moved it to {aside}, starting fresh",
                           reason=str(err), moved_to=str(aside))
            self._build()  # loading may have changed part of the state
            self.receiver = MapReceiver(self.codec, self.initial)
            self.sender = MapSender(self.codec, self.initial)
            self.cursor, self.maps_applied, self.maps_sent, self.snapshots = 0, {}, {}, 0
            return False
        self.log.event("resumed", f"resumed from {path} at round {data['round']}"
                       f"{'' if data['clean'] else f' (continuing at round {self.agent.round})'}, "
                       f"{self.cursor}/{len(self.frames)} frames", round=data["round"], continue_round=self.agent.round,
                       frames=self.cursor, path=str(path))
        return True

    def _load(self, data: dict[str, Any]) -> None:
        agent_state = data["agent"]
        if not data["clean"] and self.communicates:
            # killed without a final checkpoint: versions up to round + K - 1 may have reached peers, which ignore
            # versions they already hold; continue past them so peers take our next map at once
            agent_state = {**agent_state, "round": int(agent_state["round"]) + self.cfg.team.checkpoint.every_rounds}
        self.agent.load_state_dict(agent_state)
        if not data["clean"] and self.communicates:
            # the peers may have confirmed dual steps of the rounds lost (matched steps): start the duals afresh
            self.agent.restart_duals()
        self.receiver.load_state_dict(data["codec"]["receiver"])
        self.codec.load_state_dict(data["codec"]["codec"])
        self.cursor = int(data["cursor"])
        stats = data["stats"]
        self.maps_applied, self.maps_sent = dict(stats["maps_applied"]), dict(stats["maps_sent"])
        self.snapshots = int(stats["snapshots"])
        self.checkpoint_round = int(data["round"])


def initial_map(team: TeamConfig, bounds: SceneBounds) -> MapMessage:
    """Theta_initial (version 0, counters 0): every agent of ``team`` starts from it (Algorithm 1), and every
    reader of its map messages and snapshots (MapReceiver) needs it; drawn from the team seed and the grid."""
    return team_initial_map(team.mapping.grid, bounds, team.team.seed)


def check_device(device: str) -> None:
    """UdonError when ``device`` asks for CUDA on a machine without it."""
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise UdonError(f"--device {device}: CUDA is not available here (torch {torch.__version__}, "
                            f"built for CUDA {torch.version.cuda or 'none'}); use --device cpu")
        index = torch.device(device).index
        if index is not None and index >= torch.cuda.device_count():
            raise UdonError(f"--device {device}: this machine has {torch.cuda.device_count()} CUDA device(s); "
                            "use cuda:0 .. cuda:N-1")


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
