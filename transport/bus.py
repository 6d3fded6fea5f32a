"""ZenohBus: one Zenoh session of a team member, with liveliness discovery and byte-level queues.

Zenoh callbacks only check and enqueue; the owner drains the queues with :meth:`ZenohBus.poll` on its own thread
and does all decoding there. Payloads are opaque bytes (the codec and transport.parts make them); this module knows
keys and QoS, nothing about their content. No put ever waits on a full queue (congestion control DROP) except
udon-link's link tables; map messages travel as parts of at most a few kB (transport/parts.py), so Zenoh never
fragments them. The gate of every callback, before anything is copied or queued (docs/security.md): a key outside
the layout, a directed message claiming to come from us, a sender outside the team, a payload longer than its
kind's limit (by its length) or one without the team seal (``TeamSeal``) is dropped and counted in
:attr:`ZenohBus.rejections`; what passes goes into per-sender queues bounded in items and bytes (transport/inbox.py).
Besides the team's keys a bus may subscribe to foreign key expressions (a robot's ROS 2 topics, transport/stream.py)
whose payloads go to sinks, unsealed; those in ``history`` also fetch what their publishers cached before
(transient-local topics such as tf_static, which rmw_zenoh publishes with a cache: zenoh-ext's advanced subscriber).
"""

from __future__ import annotations

import itertools
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import zenoh
import zenoh.ext

from transport import keys
from transport.codec import Rejected, RejectionLog, TeamSeal
from transport.config import TransportConfig, short_zenoh_error
from transport.inbox import Inbox
from transport.qos import (
    AGENT_RECEIVES,
    CONTROL_LIMIT,
    DIRECTED_KEYS,
    FOREIGN_TOKENS,
    KIND_SHARE,
    MAP_LIMIT,
    OPERATOR_KINDS,
    QOS,
    QUEUE_SIZES,
    RECEIVABLE,
    SENDER_SHARE,
    ZENOH_SLACK,
)
from transport.session import TransportError, open_session, quietly

Provider = Callable[[], "bytes | None"]  # returns pre-encoded bytes; called on a Zenoh thread, must be cheap
Sink = Callable[[bytes], None]  # takes a foreign stream's payload on a Zenoh thread: it must only enqueue
QUERY_MARK = b"udon-query/3"  # the sealed payload of a query: a queryable answers only queries carrying it
CLOSE_TIMEOUT_S = 2.0  # ZenohBus.close waits this long for Zenoh's session close (docs/network.md, "Stopping")


@dataclass(frozen=True)
class Received:
    """One message taken off a subscriber queue."""

    kind: str  # "map" (a part) | "receipt" | "ack" | "status" | "ctl_link" | "policy" (a reply to ask_policy)
    key: keys.Key  # parsed key: key.sender is the agent it comes from (the edge source for ctl_link)
    payload: bytes
    time: float  # time.monotonic() when the callback enqueued it

    @property
    def sender(self) -> int:
        return self.key.sender


@dataclass(frozen=True)
class PeerEvent:
    """A team member's liveliness token appeared (joined=True) or disappeared (its session ended or died)."""

    agent: int
    joined: bool
    time: float


class ZenohBus:
    """A Zenoh session for agent ``agent_id`` (None: an observer such as udon-link, with no token)."""

    def __init__(
        self,
        cfg: TransportConfig,
        agent_id: int | None,
        *,
        receive: Iterable[str] = AGENT_RECEIVES,
        snapshot_provider: Provider | None = None,
        policy_provider: Provider | None = None,
        queue_sizes: dict[str, int] | None = None,
        streams: dict[str, Sink] | None = None,
        history: Iterable[str] = (),
        seal: TeamSeal | None = None,
        limits: tuple[int, int] = (MAP_LIMIT, CONTROL_LIMIT),
        senders: frozenset[int] | None = None,
    ):
        """``seal``: the team seal put on every payload and required of every payload received (None: raw bytes,
        tests only); ``limits``: the longest map and control payloads accepted, seal excluded; ``senders``: the
        only agent ids whose map / ack / status / policy samples are accepted (None: any)."""
        self.cfg = cfg
        self.me = None if agent_id is None else keys.check_id(agent_id)
        self.team = cfg.team
        self._receive = tuple(receive)
        unknown = set(self._receive) - set(RECEIVABLE)
        if unknown:
            raise ValueError(f"cannot receive {sorted(unknown)}; choose from {RECEIVABLE}")
        if self.me is None and ({"map", "receipt", "ack"} & set(self._receive) or snapshot_provider):
            raise ValueError("an observer bus (agent_id=None) cannot receive map/receipt/ack or serve snapshots")
        self._snapshot_provider = snapshot_provider
        self._streams = dict(streams or {})  # foreign key expression -> sink of its payloads
        self._history = set(history)  # those of the streams that also take their publishers' cached samples
        self._policy_provider = policy_provider
        self._own_policy_key = None if self.me is None else keys.policy(self.team, self.me)
        sizes = {**QUEUE_SIZES, **(queue_sizes or {})}
        queued = (*self._receive, "policy")  # and the replies to ask_policy()
        self._seal = seal
        overhead = 0 if seal is None else seal.overhead
        self._limits = {
            k: (limits[0] if k in ("map", "snapshot") else limits[1]) + overhead
            for k in (*RECEIVABLE, "snapshot", "policy")
        }
        self._senders = senders
        self._queues = {
            k: Inbox(sizes[k], SENDER_SHARE * self._limits[k], KIND_SHARE * self._limits[k]) for k in queued
        }
        self.overflow = {k: 0 for k in queued}  # items dropped because a queue was full
        self.malformed = 0  # samples whose key is not in the layout
        self.rejections = RejectionLog()  # samples the gate dropped, per (key's sender, reason); under _cond
        self.queries_refused = 0  # queries without a valid sealed payload, not answered
        self.unknown_tokens = 0  # liveliness tokens of ids outside ``senders``, ignored
        self._foreign: set[int] = set()  # ids outside ``senders`` whose token is there (at most FOREIGN_TOKENS)
        self._events: deque[PeerEvent] = deque(maxlen=4096)  # for events(); bounded, as an owner may never take them
        self._event_count = self._events_waited = 0  # peer events so far; how many of them a wait() has returned on
        self._peers: set[int] = set()
        self._seq = itertools.count()
        self._cond = threading.Condition()
        self._session: zenoh.Session | None = None
        self._declared: list = []  # subscribers, queryables, token: undeclared in reverse order on close
        self._publishers: dict[str, zenoh.Publisher] = {}

    # -- lifetime --------------------------------------------------------------------------------------------
    def __enter__(self) -> ZenohBus:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def open(self) -> ZenohBus:
        self._session = open_session(self.cfg, max_message_bytes=max(self._limits.values()) + ZENOH_SLACK)
        try:
            self._declare_all()
        except BaseException:
            self.close()
            raise
        return self

    def close(self, timeout_s: float = CLOSE_TIMEOUT_S) -> bool:
        """Undeclare everything (token last-declared first), then close the session; idempotent. Whatever Zenoh
        raises is swallowed (it may say the object is in use by another thread, or already closed).

        True when it is done within ``timeout_s``. Zenoh's close waits (up to 10 s) to flush what is queued for a
        peer whose link is down; then the close goes on on a helper thread and this returns False: end such a
        process with :func:`finish_process`, which does not wait for it."""
        pubs, self._publishers = list(self._publishers.values()), {}
        declared, self._declared = self._declared[::-1], []
        session, self._session = self._session, None
        if not pubs and not declared and session is None:
            return True

        def teardown() -> None:
            for obj in (*pubs, *declared):
                quietly(obj.undeclare)
            if session is not None:
                quietly(session.close)

        thread = threading.Thread(target=teardown, name="zenoh-close", daemon=True)
        thread.start()
        thread.join(timeout_s)
        return not thread.is_alive()

    def _declare_all(self) -> None:
        s, team = self._session, self.team
        assert s is not None
        subs = {
            "map": lambda: keys.map_for(team, self.me),
            "receipt": lambda: keys.receipt_for(team, self.me),
            "ack": lambda: keys.ack_for(team, self.me),
            "status": lambda: keys.status_all(team),
            "ctl_link": lambda: keys.ctl_link_all(team),
            "ctl_roster": lambda: keys.ctl_roster_all(team),
        }
        for kind in self._receive:
            self._declared.append(s.declare_subscriber(subs[kind](), self._on_sample_of(kind)))
        for expr, sink in self._streams.items():
            on_sample = lambda sample, sink=sink: sink(sample.payload.to_bytes())
            try:
                if expr in self._history:
                    history = zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=1)
                    self._declared.append(zenoh.ext.declare_advanced_subscriber(s, expr, on_sample, history=history))
                else:
                    self._declared.append(s.declare_subscriber(expr, on_sample))
            except zenoh.ZError as err:
                raise TransportError(
                    f"cannot subscribe to {expr!r}: {short_zenoh_error(err)}; write keys as "
                    "a/b/c (no leading '/', no empty parts; * and ** as whole parts)"
                ) from None
        if self._snapshot_provider is not None:
            key = keys.snapshot(team, self.me)
            self._declared.append(s.declare_queryable(key, self._on_query_of(key, self._snapshot_provider)))
        if self._policy_provider is not None and self.me is not None:
            key = keys.policy(team, self.me)
            self._declared.append(s.declare_queryable(key, self._on_query_of(key, self._policy_provider)))
        self._declared.append(s.liveliness().declare_subscriber(keys.alive_all(team), self._on_alive, history=True))
        if self.me is not None:  # declared last: a peer that sees the token already sees our subscribers
            self._declared.append(s.liveliness().declare_token(keys.alive(team, self.me)))

    # -- callbacks (Zenoh threads: enqueue only) -------------------------------------------------------------
    def _on_sample_of(self, kind: str) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            self._admit(sample, kind)

        return on_sample

    def _on_policy_reply(self, reply: zenoh.Reply) -> None:
        if reply.ok is not None and not self._own_reply(reply.ok):
            self._admit(reply.ok, "policy")

    def _admit(self, sample: zenoh.Sample, kind: str) -> None:
        """The gate: queue ``sample`` if its key, sender, length and seal pass, else count why not."""
        key = self._key_of(sample, kind)
        if key is None:
            return
        payload = self._gate(sample, kind, key)
        if payload is not None:
            self._enqueue(Received(kind, key, payload, time.monotonic()))

    def _gate(self, sample: zenoh.Sample, kind: str, key: keys.Key) -> bytes | None:
        """The payload without its seal, or None (counted) when the sample must not be queued."""
        reason = None
        if kind in DIRECTED_KEYS and key.sender == self.me:
            reason = "self_sender"
        elif kind not in OPERATOR_KINDS and self._senders is not None and key.sender not in self._senders:
            reason = "unknown_signer"
        elif len(sample.payload) > self._limits[kind]:
            reason = "oversize"  # by its length: nothing copied
        if reason is None:
            payload = sample.payload.to_bytes()
            if self._seal is None:
                return payload
            try:
                return self._seal.open(str(sample.key_expr), payload)
            except Rejected as err:
                reason = err.reason_code
        who = keys.OPERATOR_ID if kind == "ctl_link" else key.sender  # a link table's key names an edge, not its author
        with self._cond:
            self.rejections.first_time(who, reason)
        return None

    def _key_of(self, sample: zenoh.Sample, kind: str) -> keys.Key | None:
        """The sample's parsed key if it is a ``kind`` key of the layout, else None (counted as malformed)."""
        try:
            key = keys.parse(str(sample.key_expr))
        except keys.BadKey:
            key = None
        if key is None or key.kind != kind:
            with self._cond:
                self.malformed += 1
            return None
        return key

    def _enqueue(self, item: Received) -> None:
        with self._cond:
            self.overflow[item.kind] += self._queues[item.kind].push(
                item.sender, next(self._seq), item, len(item.payload)
            )
            self._cond.notify_all()

    def _on_query_of(self, key: str, provider: Provider) -> Callable[[zenoh.Query], None]:
        """Reply with ``provider()`` (pre-encoded bytes, sealed), or an error reply while there is nothing to serve;
        with a seal, a query whose payload is not our sealed query mark gets no answer at all (counted)."""

        def on_query(query: zenoh.Query) -> None:
            if self._seal is not None and not self._sealed_query(query):
                with self._cond:
                    self.queries_refused += 1
                return
            payload = provider()
            if payload is None:
                query.reply_err(b"not available yet")
            else:
                query.reply(key, self._sealed(key, payload))  # our concrete key, also for wildcard queries

        return on_query

    def _sealed_query(self, query: zenoh.Query) -> bool:
        assert self._seal is not None
        payload = query.payload
        if payload is None or len(payload) > len(QUERY_MARK) + self._seal.overhead:
            return False
        try:
            return self._seal.open(str(query.key_expr), payload.to_bytes()) == QUERY_MARK
        except Rejected:
            return False

    def _sealed(self, key: str, payload: bytes) -> bytes:
        return payload if self._seal is None else self._seal.seal(key, payload)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            key = keys.parse(str(sample.key_expr))
        except keys.BadKey:
            return
        if key.sender == self.me:
            return
        joined = sample.kind == zenoh.SampleKind.PUT
        with self._cond:
            if self._senders is not None and key.sender not in self._senders:
                # anyone can declare a token: one of an id outside the team is no peer of ours (until a roster
                # update lists it: set_senders)
                self.unknown_tokens += joined
                if joined and len(self._foreign) < FOREIGN_TOKENS:
                    self._foreign.add(key.sender)
                elif not joined:
                    self._foreign.discard(key.sender)
                return
            self._peer_event(key.sender, joined)

    def _peer_event(self, agent: int, joined: bool) -> None:  # under _cond
        if joined == (agent in self._peers):
            return  # duplicate (history replay racing a live event)
        (self._peers.add if joined else self._peers.discard)(agent)
        self._events.append(PeerEvent(agent, joined, time.monotonic()))
        self._event_count += 1
        self._cond.notify_all()

    def set_senders(self, senders: frozenset[int]) -> None:
        """Accept messages and tokens of ``senders`` only from now on (a roster update): a listed id whose token is
        already there joins, a peer no longer listed leaves (each a PeerEvent)."""
        with self._cond:
            self._senders = frozenset(senders) - ({self.me} if self.me is not None else set())
            for agent in sorted(self._foreign & self._senders):
                self._foreign.discard(agent)
                self._peer_event(agent, True)
            for agent in sorted(self._peers - self._senders):
                self._foreign.add(agent)
                self._peer_event(agent, False)

    # -- receiving (owner's thread) --------------------------------------------------------------------------
    def gate_rejections(self) -> RejectionLog:
        """A copy of what the gate dropped so far, per (key's sender, reason)."""
        with self._cond:
            return self.rejections.copy()

    def peers(self) -> set[int]:
        """Team members whose liveliness token is currently visible (self excluded)."""
        with self._cond:
            return set(self._peers)

    def events(self) -> list[PeerEvent]:
        """Join/leave events since the last call, oldest first."""
        with self._cond:
            out = list(self._events)
            self._events.clear()
        return out

    def poll(self) -> list[Received]:
        """Every queued message, in arrival order."""
        with self._cond:
            items = [it for q in self._queues.values() for it in q.drain()]
        return [item for _, item in sorted(items, key=lambda it: it[0])]

    def wait(self, timeout: float) -> bool:
        """Block until a message is queued or a peer joined or left since the last wait (True), or ``timeout``
        seconds pass (False). Events a caller does not take (:meth:`events`) wake one wait, not every one."""
        with self._cond:
            woke = self._cond.wait_for(self._pending, timeout)
            self._events_waited = self._event_count
            return woke

    def _pending(self) -> bool:
        return self._event_count > self._events_waited or any(self._queues.values())

    def wait_for_peers(self, agents: Iterable[int], timeout: float) -> bool:
        """Block until every agent in ``agents`` is alive (True) or ``timeout`` passes (False)."""
        want = set(agents)
        with self._cond:
            return self._cond.wait_for(lambda: want <= self._peers, timeout)

    # -- sending ---------------------------------------------------------------------------------------------
    def publish_map(self, to: int, payload: bytes) -> None:
        """Send a map part to agent ``to`` (reliable, DROP: lost rather than waiting when the link's queue is full;
        transport.parts sends it again)."""
        self._put("map", keys.map_msg(self.team, to, self._sender()), payload)

    def publish_receipt(self, to: int, payload: bytes) -> None:
        """Tell agent ``to`` how much of its current map message arrived (transport.parts)."""
        self._put("receipt", keys.receipt(self.team, to, self._sender()), payload)

    def publish_ack(self, to: int, payload: bytes) -> None:
        self._put("ack", keys.ack(self.team, to, self._sender()), payload)

    def publish_status(self, payload: bytes) -> None:
        self._put("status", keys.status(self.team, self._sender()), payload)

    def publish_ctl(self, src: int, dst: int | None, payload: bytes) -> None:
        """A link-policy update about edge ``src -> dst`` (``dst=None``: every edge of ``src``)."""
        self._put("ctl_link", keys.ctl_link(self.team, src, dst), payload)

    def publish_roster(self, payload: bytes) -> None:
        """The operator's signed roster message, as the operator (an observer bus) or an agent passing it on; after
        a team key rotation also under the key before (``TeamSeal.previous``), which peers that have not adopted
        the rotation still hold (the roster carries only public keys and sealed boxes)."""
        key = keys.ctl_roster(self.team, keys.OPERATOR_ID if self.me is None else self.me)
        self._put("ctl_roster", key, payload)
        if self._seal is not None and self._seal.previous is not None:
            self._put("ctl_roster", key, payload, self._seal.previous)

    @property
    def seal(self) -> TeamSeal | None:
        return self._seal

    def set_seal(self, seal: TeamSeal) -> None:
        """Seal with ``seal`` from now on, and open with it (a team key rotation: ``TeamSeal.rotated``)."""
        self._seal = seal  # one reference: the callbacks see the old seal or the new one, never a mix

    def _sender(self) -> int:
        if self.me is None:
            raise ValueError("an observer bus (agent_id=None) cannot publish agent messages")
        return self.me

    def _put(self, kind: str, key: str, payload: bytes, seal: TeamSeal | None = None) -> None:
        pub = self._publishers.get(key)
        if pub is None:
            pub = self._open_session().declare_publisher(key, reliability=zenoh.Reliability.RELIABLE, **QOS[kind])
            self._publishers[key] = pub
        try:
            pub.put(self._sealed(key, payload) if seal is None else seal.seal(key, payload))
        except zenoh.ZError as err:
            raise TransportError(f"cannot publish on {key}: {short_zenoh_error(err)}") from None

    # -- queries ---------------------------------------------------------------------------------------------
    def get_snapshot(self, peer: int, timeout: float) -> bytes | None:
        """Agent ``peer``'s latest snapshot bytes, or None if it does not answer within ``timeout`` seconds (blocks
        the calling thread up to ``timeout``; observers such as udon-collect use it)."""
        for _, payload in self._query(keys.snapshot(self.team, peer), "snapshot", timeout, everyone=False):
            return payload
        return None

    def ask_policy(self, peer: int | None, timeout: float = 2.0) -> None:
        """Ask ``peer`` (None: every agent) for its link table without blocking; replies arrive via poll()
        as ``Received(kind="policy")``."""
        selector = keys.policy_all(self.team) if peer is None else keys.policy(self.team, peer)
        try:
            self._open_session().get(
                selector,
                self._on_policy_reply,
                timeout=timeout,
                **QOS["policy"],
                **self._query_payload(selector),
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.QueryConsolidation(zenoh.ConsolidationMode.NONE),
            )
        except zenoh.ZError as err:
            raise TransportError(f"query {selector} failed: {short_zenoh_error(err)}") from None

    def query_policies(self, timeout: float) -> dict[int, bytes]:
        """The link table (encoded) of every agent that answers within ``timeout`` seconds, by agent id."""
        return dict(self._query(keys.policy_all(self.team), "policy", timeout, everyone=True))

    def _query(self, selector: str, kind: str, timeout: float, *, everyone: bool) -> list[tuple[int, bytes]]:
        """(agent, payload) of each reply to a ``get`` whose replies carry ``kind`` keys."""
        extra: dict = {}
        if everyone:
            extra.update(
                target=zenoh.QueryTarget.ALL, consolidation=zenoh.QueryConsolidation(zenoh.ConsolidationMode.NONE)
            )
        out = []
        try:
            for reply in self._open_session().get(selector, timeout=timeout, **self._query_payload(selector), **extra):
                sample = reply.ok
                if sample is None or self._own_reply(sample):
                    continue
                key = self._key_of(sample, kind)
                payload = None if key is None else self._gate(sample, kind, key)
                if payload is not None:
                    out.append((key.sender, payload))
        except zenoh.ZError as err:
            raise TransportError(f"query {selector} failed: {short_zenoh_error(err)}") from None
        return out

    def _own_reply(self, sample: zenoh.Sample) -> bool:
        """Our own policy queryable answering a query of every agent's table: not a message to us (not counted)."""
        return str(sample.key_expr) == self._own_policy_key

    def _query_payload(self, selector: str) -> dict:
        """The payload of our queries: the sealed query mark (a sealed queryable answers nothing else)."""
        return {} if self._seal is None else {"payload": self._seal.seal(selector, QUERY_MARK)}

    def _open_session(self) -> zenoh.Session:
        if self._session is None:
            raise TransportError("the Zenoh session is closed; use the bus inside its `with` block")
        return self._session
