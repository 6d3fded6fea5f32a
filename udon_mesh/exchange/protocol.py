"""The peer protocol of one team member, I/O-free: what it sends each peer, and what it does with what arrives.

An edge has two channels: ``MAP`` (map messages, large, rate-limited by the link) and ``CONTROL`` (acks and
snapshot requests, small). Per round of Algorithm 1 a driver (the simulator or the Zenoh daemon) does::

    out = protocol.maps(message, peers)                  # 1. Theta_i, u_i to every peer, as sparse deltas
    inc = protocol.receive(peer, channel, data, now)     # 2. each message that arrived: a map for the agent,
                                                         #    an ack for our sender, replies to send back
    out = protocol.acks(peers)                           # 3. what we hold of each peer's map

and moves the returned bytes over its transport. Bases (docs/wire-format.md): a map is a delta against the
newest of our versions the peer acked holding, else version 0, the common initial map; a receiver that lacks the
base asks for a snapshot (``snapshot_request`` on the control channel) and gets one as its next map.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import asdict, dataclass, field

from transport.codec import MAP_KINDS, Codec, MapReceiver, MapSender, NeedSnapshot, Rejected, RejectionLog
from transport.messages import MapMessage

MAP, CONTROL = "map", "control"  # the two channels of an edge
CONTROL_KINDS = ("ack", "snapshot_request")  # envelope kinds on the control channel


@dataclass(frozen=True)
class Outgoing:
    """Bytes for one peer on one channel."""

    peer: int
    channel: str  # MAP | CONTROL
    data: bytes


@dataclass(frozen=True)
class Incoming:
    """What one arrived message did: ``message`` for the consensus agent (a map applied to our replica of the
    peer's), ``replies`` to send back, or ``rejection`` (``first``: the first of its peer and reason)."""

    message: MapMessage | None = None
    replies: tuple[Outgoing, ...] = ()
    rejection: Rejected | None = None
    first: bool = False


@dataclass
class PeerStats:
    """What crossed the edges with one peer, from this member's side (bytes are encoded sizes)."""

    maps_sent: int = 0  # map messages handed to the transport for the peer
    bytes_sent: int = 0
    control_sent: int = 0  # acks and snapshot requests for the peer
    control_bytes: int = 0
    maps_applied: int = 0  # the peer's map messages decoded and handed to the agent
    bytes_applied: int = 0
    snapshots_applied: int = 0  # of those, snapshots (a delta against version 0 on request)
    rejected: int = 0  # the peer's messages refused (any reason, any channel)
    last_applied: float | None = None  # driver clock time of the last map applied


@dataclass
class PeerProtocol:
    """One member's end of the exchange with all its peers: a MapSender, a MapReceiver and per-peer state."""

    codec: Codec
    initial: MapMessage  # version 0, the common initial map
    sender: MapSender = field(init=False)
    receiver: MapReceiver = field(init=False)
    rejections: RejectionLog = field(init=False, default_factory=RejectionLog)  # per peer and reason
    stats: dict[int, PeerStats] = field(init=False, default_factory=dict)
    _snapshot_wanted: set[int] = field(init=False, default_factory=set)  # peers that asked for a snapshot

    def __post_init__(self) -> None:
        self.sender = MapSender(self.codec, self.initial)  # a new epoch per process: peers re-base on it
        self.receiver = MapReceiver(self.codec, self.initial)

    def peer(self, peer: int) -> PeerStats:
        return self.stats.setdefault(peer, PeerStats())

    # -- 1. send ---------------------------------------------------------------------------------------------
    def maps(self, message: MapMessage, peers: Iterable[int]) -> list[Outgoing]:
        """``message`` for each of ``peers``, as a delta against a version it holds (a snapshot if it asked)."""
        out = []
        for peer in peers:
            if peer in self._snapshot_wanted:
                data = self.sender.encode_snapshot(message)
                self._snapshot_wanted.discard(peer)
            else:
                data = self.sender.encode(peer, message)
            stats = self.peer(peer)
            stats.maps_sent += 1
            stats.bytes_sent += len(data)
            out.append(Outgoing(peer, MAP, data))
        return out

    # -- 2. receive ------------------------------------------------------------------------------------------
    def receive(self, peer: int, channel: str, data: bytes, now: float) -> Incoming:
        """Handle one message of ``peer`` (named by the transport) that arrived on ``channel`` at ``now``."""
        try:
            if channel == MAP:
                return self._on_map(peer, self.codec.open(data, sender=peer, kinds=MAP_KINDS), len(data), now)
            env = self.codec.open(data, sender=peer, kinds=CONTROL_KINDS)
        except NeedSnapshot:  # a delta against a version we do not hold (we or it restarted)
            return Incoming(replies=(self._control(peer, self.receiver.snapshot_request_for(peer)),))
        except Rejected as err:
            self.peer(peer).rejected += 1
            return Incoming(rejection=err, first=self.rejections.first_time(peer, err.reason_code))
        if self.sender.on_ack(env) and env.kind == "snapshot_request":
            self._snapshot_wanted.add(peer)
        return Incoming()

    def _on_map(self, peer: int, env, nbytes: int, now: float) -> Incoming:
        message = self.receiver.receive(env)  # raises NeedSnapshot / Rejected, and then changes nothing
        stats = self.peer(peer)
        stats.maps_applied += 1
        stats.bytes_applied += nbytes
        stats.snapshots_applied += env.kind == "snapshot"
        stats.last_applied = now
        return Incoming(message=message)

    # -- 3. re-announce --------------------------------------------------------------------------------------
    def acks(self, peers: Iterable[int]) -> list[Outgoing]:
        """An ack for each of ``peers`` whose map we hold: which of its versions we hold, so its next map is a delta
        against one of them (one per peer per round: on a lossy link the sender still learns a recent base)."""
        return [self._control(peer, ack) for peer in peers if (ack := self.receiver.ack_for(peer)) is not None]

    def _control(self, peer: int, data: bytes) -> Outgoing:
        stats = self.peer(peer)
        stats.control_sent += 1
        stats.control_bytes += len(data)
        return Outgoing(peer, CONTROL, data)

    # -- state -----------------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """What a resume needs: the codec's sequence state, our replicas of the peers' maps and the counters (the
        sender starts a new epoch in every process, so its history is not saved)."""
        return {"codec": self.codec.state_dict(), "receiver": self.receiver.state_dict(),
                "stats": {peer: asdict(st) for peer, st in self.stats.items()}}

    def load_state_dict(self, state: dict) -> None:
        self.receiver.load_state_dict(state["receiver"])
        self.codec.load_state_dict(state["codec"])
        self.stats = {int(peer): PeerStats(**st) for peer, st in state["stats"].items()}
