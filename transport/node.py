"""Node: an agent's shaped endpoint on the team network (bus + per-edge link shaping + control + stats).

Outgoing map and ack messages pass through one :class:`transport.link.Link` per edge (driven by
``time.monotonic()``), so success / rate / latency / up are applied on the SENDING side before publishing.
Receivers also drop what arrives on an edge that their table marks down, so a partition holds even against a
peer that still runs an older policy.

What the link model lets through goes on the wire: an ack as one message; a map into the edge's
:class:`transport.parts.PartSender` (one slot per peer, the newest map replacing a waiting one), which sends it
in parts paced by the peer's receipts, so nothing here waits on a slow or dead link. Arriving parts are put
back together (:class:`transport.parts.PartReceiver`) and answered with a receipt; poll() hands out whole maps.

Policy: udon-link publishes whole tables on ``udon/<team>/ctl/link/...``, signed with the operator key (kind
``link_table``, sender ``keys.OPERATOR_ID``). Every agent keeps the newest operator table it has seen (ordered by
version, then digest) and serves the operator's signed bytes as they are on ``udon/<team>/policy/<me>`` (until it
holds one: its agents.toml table, version 0, signed by itself, which tells udon-link the base); a starting agent
asks each peer it sees join for its table and adopts the newest, and every agent asks all live peers again every
POLICY_REFRESH_S, so a change it missed reaches it anyway. Only the operator's signature makes a table count, so no
robot's key can set the team's policy; the daemon keeps the table in its checkpoints (:attr:`Node.policy_frame`),
so after a restart a replayed older table is ignored. Roster updates (``udon keys push``) arrive on
``udon/<team>/ctl/roster/...`` the same way: the newest operator-signed one is adopted (transport/operator.py), passed
on as it is to each peer that joins, kept in the checkpoints (:attr:`Node.roster_frame`) and reported to the daemon
(:meth:`Node.roster_changes`), which drops what it held of the revoked robots.
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from transport import keys
from transport.bus import PeerEvent, Provider, Received, Sink, ZenohBus
from transport.codec import Codec, Rejected, RejectionLog, TeamSeal
from transport.codec.errors import MAX_TRACKED_PEERS, OTHER_PEERS
from transport.config import TransportConfig
from transport.link import Link, LinkPolicy, LinkTable
from transport.operator import RosterChange, check_update, decode_table, seal_for
from transport.parts import BadPart, PartReceiver, PartSender, Receipt, decode_receipt, encode_receipt
from udon_common.errors import ConfigError

BENIGN = ("replay", "stale")  # the same or an older table again: nothing to do, not a fault
POLICY_REFRESH_S = 10.0  # ask every live peer for its table this often, so a missed udon-link change is repaired
DELIVERABLE = ("map", "ack")  # what poll() hands to the daemon


@dataclass
class IncomingStats:
    """What this agent received from one peer."""

    maps: int = 0  # map messages handed to the daemon
    acks: int = 0  # control messages (acks, snapshot requests) handed to the daemon
    bytes_received: int = 0  # everything received from the peer (also snapshots we fetched)
    blocked: int = 0  # dropped on arrival because our table marks the edge peer -> me down
    last_contact: float | None = None  # time.time() of the last message from the peer or its (re)appearance


class Node:
    """The daemon's view of the network. Use from ONE thread (the agent's); Zenoh callbacks only enqueue."""

    def __init__(
        self,
        cfg: TransportConfig,
        agent_id: int,
        codec: Codec,
        *,
        table: LinkTable | None = None,
        seed: int = 0,
        snapshot_provider: Provider | None = None,
        status_period_s: float = 1.0,
        streams: dict[str, Sink] | None = None,
        history: tuple[str, ...] = (),
        seal: TeamSeal | None = None,
        team: frozenset[int] | None = None,
        policy_frame: bytes | None = None,
        roster_frame: bytes | None = None,
    ):
        """``streams`` / ``history``: foreign keys for the bus (transport/stream.py); ``seal``: the team seal
        (default: ``cfg.team_seal()``); ``team``: the agent ids whose messages the bus lets in (None: any);
        ``policy_frame``, ``roster_frame``: an operator table and roster update kept from before a restart (a
        checkpoint)."""
        keys.check_id(agent_id)
        if codec.cfg.team != cfg.team:
            raise ConfigError(
                f"the codec's team {codec.cfg.team!r} differs from transport.team {cfg.team!r}; "
                "use one team name for both"
            )
        if codec.agent_id != agent_id:
            raise ValueError(f"the codec signs as agent {codec.agent_id}, the node is agent {agent_id}")
        self.me = agent_id
        self.codec = codec
        self.table = (table or LinkTable()).copy()
        self.rejections = RejectionLog()  # per (peer, reason); the daemon adds the map rejections it sees
        self.ignored = RejectionLog()  # link tables seen before (BENIGN reasons): harmless, but still reported
        self._seed = seed
        self._status_period_s = status_period_s
        self._last_status = -float("inf")
        self._last_policy_ask = time.monotonic()
        self._links: dict[tuple[int, str], Link] = {}  # (peer, "map" | "ack") -> outgoing link
        self._parts = cfg.parts()
        self._senders: dict[int, PartSender] = {}  # peer -> its map transfers
        self._receiver = PartReceiver(codec.cfg.max_message_bytes)
        self.bad_parts = 0  # map parts or receipts that are not in the layout (docs/wire-format.md, "Map parts")
        self._incoming: dict[int, IncomingStats] = {}
        self._events: deque[PeerEvent] = deque(maxlen=4096)
        self._bytes_out = 0
        self.policy_frame: bytes | None = None  # the operator's signed table we hold (served as is); None: initial
        self._initial_frame = codec.encode_control("link_table", {"edges": self.table.edges()}, version=0)
        if policy_frame is not None:
            self._on_table(policy_frame, keys.OPERATOR_ID)
        self.roster_frame: bytes | None = None  # the newest operator roster update adopted (passed on as is)
        self._roster_changes: list[RosterChange] = []  # adopted, not taken yet (roster_changes())
        limits = (codec.cfg.max_message_bytes, codec.cfg.max_control_bytes)
        self.bus = ZenohBus(
            cfg,
            agent_id,
            snapshot_provider=snapshot_provider,
            policy_provider=self._served_table,
            streams=streams,
            history=history,
            seal=cfg.team_seal() if seal is None else seal,
            limits=limits,
            senders=team,
        )
        if roster_frame is not None:
            self._on_roster(roster_frame, keys.OPERATOR_ID)
            self._roster_changes.clear()  # the checkpoint's state already reflects it
        self._follow_team_key()

    # -- lifetime --------------------------------------------------------------------------------------------
    def __enter__(self) -> Node:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def open(self) -> Node:
        self.bus.open()
        return self

    def close(self) -> bool:
        """Close the bus (bounded: ZenohBus.close); True when Zenoh's session closed in time."""
        return self.bus.close()

    # -- sending ---------------------------------------------------------------------------------------------
    def send_map(self, peer: int, payload: bytes) -> None:
        """Offer a map message to edge me -> ``peer`` (it may be delayed, replaced by a newer one, or lost); never
        waits for the network."""
        now = time.monotonic()
        self._link(peer, "map", now).offer(payload, now)
        self._flush(now)

    def send_ack(self, peer: int, payload: bytes) -> None:
        """Offer an ack to ``peer``: lost with the edge's success probability, delayed by its latency, never
        rate-limited (acks are tiny and must not replace queued maps)."""
        now = time.monotonic()
        self._link(peer, "ack", now).offer(payload, now)
        self._flush(now)

    def get_snapshot(self, peer: int, timeout: float) -> bytes | None:
        """``peer``'s snapshot (blocking up to ``timeout``), or None; None at once if the edge is down either way."""
        if not (self.table.policy(self.me, peer).up and self.table.policy(peer, self.me).up):
            return None
        data = self.bus.get_snapshot(peer, timeout)
        if data is not None:
            self._contact(peer, len(data))
        return data

    def publish_status(
        self,
        round_no: int,
        frames: int = 0,
        *,
        losses: dict[str, float] | None = None,
        extra: dict[str, Any] | None = None,
        force: bool = False,
    ) -> bool:
        """Publish a status message (at most every ``status_period_s`` unless ``force``); True if sent."""
        now = time.monotonic()
        if not force and now - self._last_status < self._status_period_s:
            return False
        self._last_status = now
        self.bus.publish_status(self.codec.encode_control("status", self.status_body(round_no, frames, losses, extra)))
        return True

    # -- receiving -------------------------------------------------------------------------------------------
    def poll(self, timeout: float = 0.0) -> list[Received]:
        """Map and control (ack key) messages received since the last call (control is handled here).

        Waits up to ``timeout`` seconds when nothing is pending, waking early for a message, a peer event or
        an outgoing link's next delivery. Also publishes whatever the links release by now.
        """
        now = time.monotonic()
        self._flush(now)
        if timeout > 0:
            wake = self.next_send_time()
            wait = timeout if wake is None else max(0.0, min(timeout, wake - now))
            self.bus.wait(wait)
            self._flush(time.monotonic())
        for event in self.bus.events():
            self._events.append(event)
            if event.joined:
                self._contact(event.agent, 0)
                self.bus.ask_policy(event.agent)
                if self.roster_frame is not None:  # a peer that starts from an older roster.toml catches up
                    self.bus.publish_roster(self.roster_frame)
            elif event.agent in self._senders:
                self._senders[event.agent].drop()  # its transfer cannot finish; it gets our newest map when back
        if time.monotonic() - self._last_policy_ask >= POLICY_REFRESH_S:  # a change we missed (we were down, or
            self._last_policy_ask = time.monotonic()  # its publication was lost) reaches us from any peer
            if self.peers():
                self.bus.ask_policy(None)
        out: list[Received] = []
        receipts: dict[int, Receipt] = {}
        for item in self.bus.poll():
            if item.kind == "ctl_link":
                self._on_table(item.payload, keys.OPERATOR_ID)
            elif item.kind == "ctl_roster":
                self._on_roster(item.payload, item.sender)
            elif item.kind == "policy":
                if item.sender != self.me:  # policy/* also reaches our own queryable
                    self._on_table(item.payload, item.sender)
            elif item.kind == "receipt":
                self._on_receipt(item)
            elif item.kind in DELIVERABLE:
                if not self.table.policy(item.sender, self.me).up:
                    self._in(item.sender).blocked += 1
                    continue
                self._contact(item.sender, len(item.payload))
                if item.kind == "ack":
                    self._in(item.sender).acks += 1
                    out.append(item)
                elif (whole := self._on_part(item, receipts)) is not None:
                    self._in(item.sender).maps += 1
                    out.append(whole)
        for peer, receipt in receipts.items():  # one receipt per sender and poll: the newest, gap if any said so
            self.bus.publish_receipt(peer, encode_receipt(receipt))
        self._flush(time.monotonic())  # the parts that receipts let go
        return out

    def peers(self) -> set[int]:
        """Agents currently alive (liveliness), self excluded."""
        return self.bus.peers()

    def events(self) -> list[PeerEvent]:
        """Join/leave events seen by poll() since the last call."""
        out = list(self._events)
        self._events.clear()
        return out

    def roster_changes(self) -> list[RosterChange]:
        """Roster updates adopted since the last call."""
        out, self._roster_changes = self._roster_changes, []
        return out

    def note_rejected(self, peer: int, reason: str) -> bool:
        """Record that the daemon rejected a message of ``peer`` (codec reason code); True the first time."""
        return self.rejections.first_time(peer, reason)

    def next_send_time(self) -> float | None:
        """Monotonic time of the next delivery a link holds back or the next retransmission timeout (None: none)."""
        times = [t for link in self._links.values() if (t := link.next_event_time()) is not None]
        times += [t for sender in self._senders.values() if (t := sender.next_event_time()) is not None]
        return min(times) if times else None

    def map_edges(self) -> dict[int, tuple[int, float]]:
        """Per peer we sent maps to: (maps superseded so far, map bytes per second it confirmed over the last 10 s)."""
        now = time.monotonic()
        return {peer: (sender.stats.superseded, sender.rate(now)) for peer, sender in self._senders.items()}

    # -- stats -----------------------------------------------------------------------------------------------
    def status_body(
        self,
        round_no: int,
        frames: int = 0,
        losses: dict[str, float] | None = None,
        extra: dict[str, Any] | None = None,
    ) -> dict[str, Any]:
        """The body of a codec ``status`` message: the codec's fields plus ``edges_out`` / ``edges_in``.

        Every message that reached this agent and was not used shows in one of: ``rejections`` (per peer and
        reason), ``ignored`` (link tables it had already seen: replays and older versions, which peers re-serve
        in normal operation), ``malformed_keys`` (samples on keys outside the layout, whose sender is unknown) or
        ``queue_overflow`` (per kind: dropped because the agent's thread fell behind) or ``bad_parts`` (map parts
        and receipts outside the layout).

        Per outgoing edge: the link model's counters (offered ... bytes_delivered: what it let through), and the
        transfers of transport.parts: ``queued_bytes`` (handed to the edge, not sent yet: the model's queued map,
        the slot's map and the rest of the transfer), ``in_flight_bytes``, ``window_bytes``, ``rate_bytes_per_s``
        (confirmed by the receiver, last 10 s), ``maps_delivered`` (confirmed whole), ``maps_superseded``,
        ``newest_map_age_s`` (how long ago the newest map the receiver confirmed was offered), ``delivery_s`` (offer
        to confirmation of that map), ``wire_s_mean``, ``rtt_s``, ``bytes_sent``, ``retransmitted_bytes``,
        ``timeouts``.
        """
        now, wall = time.monotonic(), time.time()
        gate = self.bus.gate_rejections()
        out_edges = []
        for peer in sorted({p for p, _ in self._links}):
            link, ack = self._links.get((peer, "map")), self._links.get((peer, "ack"))
            s = link.stats if link else None
            wire = self._senders[peer].to_dict(now) if peer in self._senders else {}
            out_edges.append(
                {
                    "dst": peer,
                    "policy": self.table.policy(self.me, peer).to_dict(),
                    **({k: v for k, v in s.to_dict().items() if k != "last_delivery_time"} if s else {}),
                    **wire,
                    "queued_bytes": (link.queued_bytes if link else 0) + wire.get("queued_bytes", 0),
                    "in_flight": link.in_flight if link else 0,
                    "last_sent_age_s": None
                    if s is None or s.last_delivery_time is None
                    else max(0.0, now - s.last_delivery_time),
                    "acks_offered": ack.stats.offered if ack else 0,
                    "acks_dropped": ack.stats.dropped if ack else 0,
                }
            )
        in_edges = [
            {
                "src": peer,
                "received": st.maps,
                "acks_received": st.acks,
                "bytes_received": st.bytes_received,
                "blocked": st.blocked,
                "rejected": self.rejections.count(peer) + gate.count(peer),
                "last_contact_age_s": None if st.last_contact is None else max(0.0, wall - st.last_contact),
            }
            for peer, st in sorted(self._incoming.items())
        ]
        body = {
            "round": int(round_no),
            "frames": int(frames),
            "last_contact": {str(p): st.last_contact for p, st in self._incoming.items() if st.last_contact},
            "bytes_in": sum(st.bytes_received for st in self._incoming.values()),
            "bytes_out": self._bytes_out,
            "rejections": self.rejections.merged(gate),
            "ignored": self.ignored.as_dict(),
            "malformed_keys": self.bus.malformed,
            "queries_refused": self.bus.queries_refused,
            "unknown_tokens": self.bus.unknown_tokens,
            "bad_parts": self.bad_parts,
            "queue_overflow": {k: n for k, n in sorted(self.bus.overflow.items()) if n},
            "policy_version": self.table.version,
            "roster_version": None if (r := self.codec.keyring.roster) is None else r.version,
            "peers": sorted(self.peers()),
            "edges_out": out_edges,
            "edges_in": in_edges,
        }
        if losses:
            body["losses"] = {k: float(v) for k, v in losses.items()}
        body.update(extra or {})
        return body

    # -- internals -------------------------------------------------------------------------------------------
    def _link(self, peer: int, kind: str, now: float) -> Link:
        link = self._links.get((peer, kind))
        if link is None:
            keys.check_id(peer)
            rng = np.random.default_rng([self._seed, self.me, peer, 0 if kind == "map" else 1])
            link = self._links[(peer, kind)] = Link(self._shape(peer, kind), seed=rng, now=now)
        return link

    def _shape(self, peer: int, kind: str) -> LinkPolicy:
        pol = self.table.policy(self.me, peer)
        return pol if kind == "map" else dataclasses.replace(pol, rate_bytes_per_s=None)

    def _flush(self, now: float) -> None:
        """Publish what the link models let through by ``now``: acks at once, maps into their edge's sender, and
        the parts each sender's window allows."""
        for (peer, kind), link in self._links.items():
            for payload in link.poll(now):
                if kind == "map":
                    self._sender(peer).offer(payload, now)
                else:
                    self.bus.publish_ack(peer, payload)
                    self._bytes_out += len(payload)
        for peer, sender in self._senders.items():
            for frame in sender.poll(now):
                self.bus.publish_map(peer, frame)
                self._bytes_out += len(frame)

    def _sender(self, peer: int) -> PartSender:
        sender = self._senders.get(peer)
        if sender is None:
            sender = self._senders[peer] = PartSender(self._parts)
        return sender

    def _on_part(self, item: Received, receipts: dict[int, Receipt]) -> Received | None:
        """The whole map if part ``item`` completed one; the receipt to send back goes into ``receipts``."""
        try:
            whole, receipt = self._receiver.on_part(item.sender, item.payload)
        except BadPart:
            self.bad_parts += 1
            return None
        if receipt is not None:
            prev = receipts.get(item.sender)
            same = prev is not None and (prev.stream, prev.message) == (receipt.stream, receipt.message)
            receipts[item.sender] = Receipt(
                receipt.stream, receipt.message, receipt.held, receipt.gap or (same and prev.gap)
            )
        return None if whole is None else Received("map", item.key, whole, item.time)

    def _on_receipt(self, item: Received) -> None:
        sender = self._senders.get(item.sender)
        try:
            receipt = decode_receipt(item.payload)
        except BadPart:
            self.bad_parts += 1
            return
        if sender is not None:
            sender.on_receipt(receipt, time.monotonic())

    def _in(self, peer: int) -> IncomingStats:
        """``peer``'s stats; peers beyond the first MAX_TRACKED_PEERS share one entry, OTHER_PEERS (key ids are
        unauthenticated, so a flood of made-up ids must not grow the status message)."""
        stats = self._incoming.get(peer)
        if stats is None:
            if len(self._incoming) >= MAX_TRACKED_PEERS:
                peer = OTHER_PEERS
            stats = self._incoming.setdefault(peer, IncomingStats())
        return stats

    def _contact(self, peer: int, nbytes: int) -> None:
        stats = self._in(peer)
        stats.bytes_received += nbytes
        stats.last_contact = time.time()

    def _served_table(self) -> bytes:
        return self.policy_frame or self._initial_frame

    def _on_table(self, payload: bytes, via: int) -> None:
        """A link table that came from ``via`` (the agent serving it, or OPERATOR_ID for udon-link's key): only
        the operator's signature makes one count; newer than ours is adopted, the same or older (also a peer's
        initial table) is counted as ignored."""
        try:
            table, operator = decode_table(self.codec, payload, via, self.table.default)
        except Rejected as err:
            self.rejections.first_time(via, err.reason_code)
            return
        if operator and table.newer_than(self.table):
            self._adopt(table, bytes(payload))
        else:
            same = (table.version, table.digest()) == (self.table.version, self.table.digest())
            self.ignored.first_time(via, "replay" if same else "stale")

    def _on_roster(self, payload: bytes, via: int) -> None:
        """A roster update passed on by ``via`` (the operator, or an agent): adopted when it may succeed ours
        (transport/operator.py), the same or older counted as ignored; the bus then admits the new roster's ids."""
        keyring = self.codec.keyring
        try:
            roster, version = check_update(self.codec, payload)
        except Rejected as err:
            self.rejections.first_time(via, err.reason_code)
            return
        if roster is None:
            self.ignored.first_time(via, "replay" if version == keyring.roster.version else "stale")
            return
        change = RosterChange.between(keyring.roster, roster)
        keyring.adopt(roster)
        self.roster_frame = bytes(payload)
        self._roster_changes.append(change)
        self.bus.set_senders(frozenset(roster.agents))
        self._follow_team_key()
        for agent in change.revoked & set(self._senders):
            self._senders.pop(agent).drop()

    def _follow_team_key(self) -> None:
        """Seal with the team key the roster in force delivers to us, if it names one (a rotation)."""
        if (seal := seal_for(self.codec.keyring, self.me, self.bus.seal)) is not None:
            self.bus.set_seal(seal)

    def _adopt(self, table: LinkTable, frame: bytes) -> None:
        now = time.monotonic()
        self.table = table
        self.policy_frame = frame
        for (peer, kind), link in self._links.items():
            link.set_policy(self._shape(peer, kind), now)
