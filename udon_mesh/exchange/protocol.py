"""The peer protocol of one team member, I/O-free: what it sends each peer, and what it does with what arrives.

An edge has two channels: ``MAP`` (map messages, large, rate-limited by the link) and ``CONTROL`` (acks, small).
Per round of Algorithm 1 a driver (the simulator or the Zenoh daemon) does::

    out = protocol.maps(message, peers)                  # 1. Theta_i, u_i to every peer, within its byte budget
    inc = protocol.receive(peer, channel, data, now)     # 2. each message that arrived: a map for the agent,
                                                         #    or an ack for our sender
    out = protocol.acks(peers)                           # 3. which of each peer's versions we applied

and moves the returned bytes over its transport. A map message carries the entries the peer is owed (where our map
differs from what its acks say it holds), the most useful first when the edge has a byte budget (``budget.py``);
what does not fit stays owed. A receiver that restarted starts with a new life, and its senders start its shadow
afresh from the initial map (docs/wire-format.md, "Map payload"). What arrives passes the plausibility bounds
(``bounds.py``) before the agent sees it.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from transport.codec import MAP_KINDS, Codec, MapReceiver, MapSender, Rejected, RejectionLog
from transport.messages import MapMessage
from udon_mesh.consensus.base import ConsensusAgent
from udon_mesh.exchange.bounds import Bounds
from udon_mesh.exchange.budget import (
    CANDIDATES,
    FILL_ENOUGH,
    RANKED_MESSAGES,
    PeerView,
    Ranking,
    Weights,
    best_rows,
    counter_span,
    entry_volumes,
    fill,
    row_priorities,
)

MAP, CONTROL = "map", "control"  # the two channels of an edge
CONTROL_KINDS = ("ack",)  # envelope kinds on the control channel
Budget = Callable[[int], "int | None"]  # peer -> bytes per map message (None: unlimited)


@dataclass(frozen=True)
class Outgoing:
    """Bytes for one peer on one channel."""

    peer: int
    channel: str  # MAP | CONTROL
    data: bytes


@dataclass(frozen=True)
class Incoming:
    """What one arrived message did: ``message`` for the consensus agent (a map applied to our replica of the
    peer's; ``restarted``: it began a new epoch of a peer we held, whose versions count afresh), or ``rejection``
    (``first``: the first of its peer and reason)."""

    message: MapMessage | None = None
    rejection: Rejected | None = None
    first: bool = False
    restarted: bool = False


@dataclass
class PeerStats:
    """What crossed the edges with one peer, from this member's side (bytes are encoded sizes)."""

    maps_sent: int = 0  # map messages handed to the transport for the peer
    bytes_sent: int = 0
    entries_sent: int = 0  # map entries in them
    entries_owed: int = 0  # entries the peer lacked when the last message was made (budgeted: when last ranked)
    budget: int | None = None  # bytes the last message was allowed (None: unlimited)
    control_sent: int = 0  # acks for the peer
    control_bytes: int = 0
    maps_applied: int = 0  # the peer's map messages decoded and handed to the agent
    bytes_applied: int = 0
    rejected: int = 0  # the peer's messages refused (any reason, any channel)
    last_applied: float | None = None  # driver clock time of the last map applied


@dataclass
class _Kept:
    """A peer's last :class:`Ranking`, what it was made from (``key``: ``PeerProtocol._heard``) and for which
    budget, and how many messages it served."""

    ranking: Ranking
    key: tuple
    budget: int
    uses: int = 0


@dataclass
class PeerProtocol:
    """One member's end of the exchange with all its peers: a MapSender, a MapReceiver and per-peer state.

    ``budget``: bytes per map message for each peer (None: unlimited); ``weights``: the Eq. (5) range when the
    method weighs by uncertainty (the budget's priority, ``budget.py``), None for largest change first; ``bounds``:
    the plausibility screen of what arrives (None: none, for tests of the codec path alone); ``volume``: the share
    of the scene each entry covers (``budget.entry_volumes``; None: equal)."""

    codec: Codec
    initial: MapMessage  # version 0, the common initial map
    budget: Budget = lambda peer: None
    weights: Weights | None = None
    bounds: Bounds | None = None
    volume: np.ndarray | None = None  # float32 [P * F]
    sender: MapSender = field(init=False)
    receiver: MapReceiver = field(init=False)
    rejections: RejectionLog = field(init=False, default_factory=RejectionLog)  # per peer and reason
    stats: dict[int, PeerStats] = field(init=False, default_factory=dict)
    # peer -> (*what we heard of it (_heard), the span of Eq. 5 for what it holds): that span changes only with it
    _held_spans: dict[int, tuple] = field(init=False, default_factory=dict)
    _bytes_per_entry: dict[int, float] = field(init=False, default_factory=dict)  # of its last budgeted message
    _rankings: dict[int, _Kept] = field(init=False, default_factory=dict)  # peer -> its last ranking

    def __post_init__(self) -> None:
        self.sender = MapSender(self.codec, self.initial)  # a new epoch per process: peers start our replica afresh
        self.receiver = MapReceiver(self.codec, self.initial)

    @classmethod
    def for_agent(
        cls,
        codec: Codec,
        initial: MapMessage,
        agent: ConsensusAgent,
        budget: Budget,
        bounds: Bounds | None,
        level_rows: Sequence[int] | None = None,
    ) -> PeerProtocol:
        """The protocol of ``agent``'s member: the budget's priority weighs by uncertainty if the method does, and
        by the scene volume of an entry given the map's ``level_rows`` (rows of each level, ``HashGrid``)."""
        weights = Weights(*agent.cfg.weight_bounds) if agent.weighs_uncertainty else None
        features = initial.theta.shape[1]
        volume = None if level_rows is None else entry_volumes(level_rows, features)
        return cls(codec, initial, budget, weights, bounds, volume)

    def smallest_message(self) -> int:
        """Bytes of a map message without entries: the smallest budget that works."""
        return self.sender.empty_message_bytes()

    def peer(self, peer: int) -> PeerStats:
        return self.stats.setdefault(peer, PeerStats())

    # -- 1. send ---------------------------------------------------------------------------------------------
    def maps(self, message: MapMessage, peers: Iterable[int]) -> list[Outgoing]:
        """``message`` for each of ``peers``: the entries it is owed, within its budget."""
        self.sender.advance(message)
        ours = message.counters.detach().cpu().numpy().reshape(-1)
        out = []
        for peer in peers:
            budget = self.budget(peer)
            stats = self.peer(peer)
            if budget is None:  # every row holding an owed entry (peers owed the same rows share the payload)
                rows, owed = self.sender.owed_rows(peer)
                data = self.sender.encode(peer, rows)
            else:
                data, owed = self._budgeted(peer, ours, budget)
            stats.maps_sent += 1
            stats.bytes_sent += len(data)
            stats.entries_sent += self.sender.last_entries
            stats.entries_owed, stats.budget = owed, budget
            out.append(Outgoing(peer, MAP, data))
        return out

    def _budgeted(self, peer: int, ours: np.ndarray, budget: int) -> tuple[bytes, int]:
        """The map message for ``peer`` within ``budget`` and the entries it was owed when last ranked: from the
        kept ranking; ranked again at once, keeping every row, when the message took every kept row and still fell
        short of its budget (the rows left out, or owed since, may fill it); when even that fell short (all it is
        owed fits), its next message ranks afresh."""
        kept = self._ranking(peer, ours, budget)
        data = fill(self.sender, peer, kept.ranking.rows, kept.ranking.prio, budget, self._guess(peer))
        fresh = kept.uses == 1 and kept.ranking.rows.size == kept.ranking.ranked  # nothing another ranking adds
        if not fresh and self._short(kept, data, budget):
            kept = self._ranking(peer, ours, budget, afresh=True)
            data = fill(self.sender, peer, kept.ranking.rows, kept.ranking.prio, budget, self._guess(peer))
        if self._short(kept, data, budget):
            kept.uses = RANKED_MESSAGES
        if self.sender.last_entries:
            self._bytes_per_entry[peer] = len(data) / self.sender.last_entries
        return data, kept.ranking.owed

    def _short(self, kept: _Kept, data: bytes, budget: int) -> bool:
        """Whether the message just encoded took every row of ``kept`` and is below FILL_ENOUGH of ``budget``."""
        return self.sender.last_entries == self.sender.features * kept.ranking.rows.size and (
            len(data) < FILL_ENOUGH * budget
        )

    def _ranking(self, peer: int, ours: np.ndarray, budget: int, *, afresh: bool = False) -> _Kept:
        """The ranking of the rows ``peer`` is owed for its next message: made afresh when what it holds of ours
        (its acks) or what we hold of it (its maps) changed, when the budget grew, every RANKED_MESSAGES messages
        and when asked (``afresh``: every row kept); in between the last one's best rows go again with their values
        now (``budget.py``)."""
        key = self._heard(peer)
        kept = self._rankings.get(peer)
        if afresh or kept is None or kept.key != key or kept.uses >= RANKED_MESSAGES or budget > kept.budget:
            rows, prio, owed = row_priorities(self.sender, peer, self.weights, self._view(peer, ours), self.volume)
            per_row = self.sender.features * self._bytes_per_entry.get(peer, 0.0)  # 0: no message yet, keep all
            keep = int(CANDIDATES * budget / per_row) + 1 if per_row > 0 and not afresh else rows.size
            kept = self._rankings[peer] = _Kept(best_rows(rows, prio, owed, keep), key, budget)
        kept.uses += 1
        return kept

    def _heard(self, peer: int) -> tuple[int, tuple]:
        """What we last heard of ``peer``, which its kept span and ranking are made from: the acks that changed what
        it holds of ours (``MapSender.shadow_changes``), and the (epoch, version) of our replica of its map."""
        return self.sender.shadow_changes(peer), (self.receiver.epoch(peer), self.receiver.version(peer))

    def _guess(self, peer: int) -> float:
        """Bytes per entry of the last budgeted message to ``peer`` (4 before the first)."""
        return self._bytes_per_entry.get(peer, 4.0)

    def _view(self, peer: int, ours: np.ndarray) -> PeerView | None:
        """What we know of ``peer`` for its Eq. (7) target (None for a method without uncertainty weights)."""
        if self.weights is None:
            return None
        theirs, theta, held = self.receiver.counters(peer), self.receiver.theta(peer), self.sender.held_counters(peer)
        initial = self.initial.theta.detach().cpu().numpy().reshape(-1)
        heard = self._heard(peer)
        kept = self._held_spans.get(peer)
        if kept is None or kept[:2] != heard:
            kept = self._held_spans[peer] = (*heard, counter_span(held, theirs))
        return PeerView(ours, self.sender.theta, held, theirs, initial if theta is None else theta, kept[2])

    # -- 2. receive ------------------------------------------------------------------------------------------
    def receive(self, peer: int, channel: str, data: bytes, now: float) -> Incoming:
        """Handle one message of ``peer`` (named by the transport) that arrived on ``channel`` at ``now``; a peer
        in quarantine (``bounds.py``) has its messages refused unread."""
        try:
            if self.bounds is not None and self.bounds.quarantine.holds(peer, now):
                raise Rejected("quarantined", f"agent {peer} is in quarantine after repeated rejections")
            if channel == MAP:
                screen = None if self.bounds is None else functools.partial(self.bounds.screen, now=now)
                epoch = self.receiver.epoch(peer)
                message = self.receiver.receive(self.codec.open(data, sender=peer, kinds=MAP_KINDS), screen)
            else:
                self.sender.on_ack(self.codec.open(data, sender=peer, kinds=CONTROL_KINDS))
                return Incoming()
        except Rejected as err:
            self.peer(peer).rejected += 1
            if self.bounds is not None:
                self.bounds.quarantine.count(peer, err.reason_code, now)
            return Incoming(rejection=err, first=self.rejections.first_time(peer, err.reason_code))
        stats = self.peer(peer)
        stats.maps_applied += 1
        stats.bytes_applied += len(data)
        stats.last_applied = now
        return Incoming(message=message, restarted=epoch not in (None, self.receiver.epoch(peer)))

    # -- 3. re-announce --------------------------------------------------------------------------------------
    def acks(self, peers: Iterable[int]) -> list[Outgoing]:
        """An ack for each of ``peers`` whose map we hold: which of its versions we applied, so it knows what we
        hold (one per peer per round: on a lossy link the sender still learns it)."""
        out = []
        for peer in peers:
            ack = self.receiver.ack_for(peer)
            if ack is not None:
                stats = self.peer(peer)
                stats.control_sent += 1
                stats.control_bytes += len(ack)
                out.append(Outgoing(peer, CONTROL, ack))
        return out

    # -- state -----------------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """What a resume needs: the codec's sequence state, our replicas of the peers' maps and the counters (the
        sender starts a new epoch in every process, so its shadows are not saved)."""
        return {
            "codec": self.codec.state_dict(),
            "receiver": self.receiver.state_dict(),
            "stats": {peer: asdict(st) for peer, st in self.stats.items()},
        }

    def stored_replica(self, state: dict, peer: int) -> MapMessage | None:
        """Our replica of ``peer``'s map as ``state`` (a ``state_dict``) holds it; None when it holds none."""
        return self.receiver.stored_replica(state["receiver"], peer)

    def load_state_dict(self, state: dict, *, clean: bool = True) -> None:
        """``clean``: the state was saved on a clean stop (we hold everything we acked), else our receiver starts
        a new life (the peers send us their maps afresh)."""
        self.receiver.load_state_dict(state["receiver"], same_life=clean)
        self._held_spans.clear()
        self._rankings.clear()
        self.codec.load_state_dict(state["codec"])
        self.stats = {int(peer): PeerStats(**st) for peer, st in state["stats"].items()}
