"""Signed msgpack envelopes: :class:`Codec` seals and opens every message; control-message schemas.

Frame = ``envelope ‖ tag``: ``envelope`` is one msgpack map, ``tag`` is HMAC-SHA256(team key, envelope), 32 bytes.
The tag is checked before a single byte of the envelope is parsed. Layout: docs/wire-format.md.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import msgpack

from transport.codec.config import CodecConfig
from transport.codec.errors import Rejected

TAG_BYTES = 32
MAP_KINDS = ("map", "snapshot")  # bodies are map payloads, checked by MapReceiver
MAX_AGENT_ID = 10**9 - 1  # as in transport/keys.py
MAX_HELD = 65  # versions listed in an ack: the ones a receiver applied last, newest included
_ENVELOPE_KEYS = {"schema", "team", "sender", "kind", "version", "seq", "ts", "body"}


@dataclass(frozen=True)
class Envelope:
    """An authenticated, validated message. ``body``: the control body, or (map kinds) the raw map payload."""

    kind: str
    sender: int  # agent ID, equal to the sender named by the Zenoh key
    version: int  # map/snapshot: the map version; ack: the newest version applied; else 0
    seq: int  # strictly increasing per sending codec (microseconds since the epoch, bumped when needed)
    timestamp: float  # sender's wall clock, seconds since the epoch (informational)
    body: dict
    nbytes: int  # length of the whole message on the wire


# ---- control-message schemas: field -> (check(value) -> error text or None, required) -------------------------


def _int(lo: int, hi: int) -> Callable[[Any], str | None]:
    def check(v: Any) -> str | None:
        if isinstance(v, bool) or not isinstance(v, int):
            return f"must be an integer, got {type(v).__name__}"
        return None if lo <= v <= hi else f"must be in [{lo}, {hi}], got {v}"

    return check


def _num(lo: float, hi: float, *, none_ok: bool = False) -> Callable[[Any], str | None]:
    def check(v: Any) -> str | None:
        if v is None and none_ok:
            return None
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return f"must be a number, got {type(v).__name__}"
        if not math.isfinite(v) or not lo <= v <= hi:
            return f"must be a finite number in [{lo}, {hi}], got {v}"
        return None

    return check


def _bool(v: Any) -> str | None:
    return None if isinstance(v, bool) else f"must be true or false, got {type(v).__name__}"


def _versions(v: Any) -> str | None:
    if not isinstance(v, list) or len(v) > MAX_HELD:
        return f"must be a list of at most {MAX_HELD} versions"
    bad = [x for x in v if _int(0, 2**63 - 1)(x)]
    return f"has non-version entries {bad[:3]}" if bad else None


def _plain(v: Any, depth: int = 0) -> str | None:
    """Plain values only: None, bool, int, finite float, str, and lists / str-keyed maps of them (depth <= 4)."""
    if depth > 4:
        return "nests deeper than 4 levels"
    if v is None or isinstance(v, (bool, int, str)):
        return None
    if isinstance(v, float):
        return None if math.isfinite(v) else f"holds a non-finite number {v}"
    if isinstance(v, list):
        return next((e for e in (_plain(x, depth + 1) for x in v) if e), None)
    if isinstance(v, dict):
        if not all(isinstance(k, str) for k in v):
            return "has a map with non-string keys"
        return next((e for e in (_plain(x, depth + 1) for x in v.values()) if e), None)
    return f"holds a {type(v).__name__}, not a plain value"


def _map_of(check_value: Callable[[Any], str | None]) -> Callable[[Any], str | None]:
    def check(v: Any) -> str | None:
        if not isinstance(v, dict) or not all(isinstance(k, str) for k in v):
            return "must be a map with string keys"
        return next((f"[{k!r}] {e}" for k, x in v.items() if (e := check_value(x))), None)

    return check


_AGENT = _int(0, MAX_AGENT_ID)
_COUNT = _int(0, 2**63 - 1)
_ACK_SCHEMA = {"target": (_AGENT, True), "epoch": (_COUNT, True), "life": (_COUNT, True), "version": (_COUNT, True),
               "held": (_versions, True)}
_LINK_SCHEMA = {
    "src": (_AGENT, True),  # edge src -> dst (agent IDs)
    "dst": (lambda v: None if v is None else _AGENT(v), True),  # None: every edge to and from src
    "success": (_num(0.0, 1.0), False),  # probability that one message crosses the edge
    "rate_bytes_per_s": (_num(0.0, 1e12, none_ok=True), False),  # None: unlimited
    "latency_s": (_num(0.0, 3600.0), False),
    "up": (_bool, False),
    "budget_bytes": (lambda v: None if v is None else _int(1, 2**40)(v), False),  # None: the team's or the rate's
}


def _edges(v: Any) -> str | None:
    if not isinstance(v, list) or len(v) > 4096:
        return "must be a list of at most 4096 edges"
    return next((f"edge {i}: {e}" for i, x in enumerate(v) if (e := _check_body(_LINK_SCHEMA, x, closed=True))), None)


# kind -> (schema, closed): closed schemas refuse unknown fields; status also carries extra plain fields.
CONTROL_SCHEMAS: dict[str, tuple[dict[str, tuple[Callable[[Any], str | None], bool]], bool]] = {
    # receiver -> sender: "of your map (epoch `epoch`) I applied versions `held`, newest `version`; my state's life
    # is `life`" (docs/wire-format.md, "Acks")
    "ack": (_ACK_SCHEMA, True),
    "status": (
        {
            "round": (_COUNT, True),
            "frames": (_COUNT, False),
            "losses": (_map_of(_num(-1e30, 1e30)), False),
            "last_contact": (_map_of(_num(0.0, 1e12)), False),  # str(peer) -> seconds since the epoch
            "bytes_in": (_COUNT, False),
            "bytes_out": (_COUNT, False),
            "rejections": (_map_of(_map_of(_COUNT)), False),  # RejectionLog.as_dict()
        },
        False,
    ),
    "link_ctl": (_LINK_SCHEMA, True),  # a policy update for one edge; absent fields stay as they are
    "link_query": ({"src": (_AGENT, False), "dst": (_AGENT, False)}, True),  # ask for the policy table
    "link_table": ({"edges": (_edges, True)}, True),  # the policy table: full link_ctl entries
}
KINDS = MAP_KINDS + tuple(CONTROL_SCHEMAS)


def _check_body(schema: dict, body: Any, *, closed: bool) -> str | None:
    if not isinstance(body, dict) or not all(isinstance(k, str) for k in body):
        return "body must be a map with string keys"
    if closed and (extra := sorted(set(body) - set(schema))):
        return f"unknown field {extra[0]!r}; known: {', '.join(schema)}"
    for name, (check, required) in schema.items():
        if name not in body:
            if required:
                return f"missing field {name!r}"
            continue
        if err := check(body[name]):
            return f"field {name!r} {err}"
    if not closed:
        return next((f"field {k!r} {e}" for k, v in body.items() if k not in schema and (e := _plain(v))), None)
    return None


class Codec:
    """Signs and checks the envelopes of one local agent (``agent_id``) with the team ``key``.

    Keeps, per (sender, control kind), the newest accepted sequence number so replays are refused.
    Not thread-safe: use it from the agent's own thread.
    """

    def __init__(self, cfg: CodecConfig, key: bytes, agent_id: int, *, clock: Callable[[], float] = time.time):
        if not isinstance(key, bytes) or len(key) < 16:
            raise ValueError("the team key must be at least 16 bytes (see load_team_key)")
        if _AGENT(agent_id):
            raise ValueError(f"agent_id must be in [0, {MAX_AGENT_ID}], got {agent_id!r}")
        self.cfg = cfg
        self.agent_id = agent_id
        self._key = key
        self._clock = clock
        self._seq = 0  # last sequence number written
        self._seen: dict[tuple[int, str], int] = {}  # (sender, control kind) -> newest accepted seq

    # ---- writing --------------------------------------------------------------------------------------------

    def encode_control(self, kind: str, body: dict, *, version: int = 0) -> bytes:
        """A signed control message (any kind of ``CONTROL_SCHEMAS``); raises ValueError on a bad body."""
        if kind not in CONTROL_SCHEMAS:
            raise ValueError(f"unknown control kind {kind!r}; known: {', '.join(CONTROL_SCHEMAS)}")
        schema, closed = CONTROL_SCHEMAS[kind]
        if err := _check_body(schema, body, closed=closed):
            raise ValueError(f"{kind} message: {err}")
        return self.seal(kind, body, version=version)

    def seal(self, kind: str, body: dict, *, version: int) -> bytes:
        """Low level (MapSender uses it): wrap ``body`` in an envelope from this agent and sign it."""
        if kind not in KINDS:
            raise ValueError(f"unknown kind {kind!r}; known: {', '.join(KINDS)}")
        self._seq = max(self._seq + 1, int(self._clock() * 1e6))
        envelope = {
            "schema": self.cfg.schema_version,
            "team": self.cfg.team,
            "sender": self.agent_id,
            "kind": kind,
            "version": int(version),
            "seq": self._seq,
            "ts": float(self._clock()),
            "body": body,
        }
        packed = msgpack.packb(envelope, use_bin_type=True)
        return packed + hmac.new(self._key, packed, hashlib.sha256).digest()

    # ---- reading --------------------------------------------------------------------------------------------

    def open(self, data: bytes, *, sender: int, kinds: tuple[str, ...] = KINDS) -> Envelope:
        """Authenticate and validate ``data`` from the agent that the Zenoh key names ``sender``.

        ``kinds``: the kinds the caller accepts (others are ``wrong_kind``). Control kinds: the body is checked
        against its schema and replays are refused. Map kinds: the body is returned as is, for
        ``MapReceiver.receive``. Raises :class:`Rejected`; nothing is changed then.
        """
        cfg = self.cfg
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise Rejected("bad_envelope", f"expected bytes, got {type(data).__name__}")
        view = memoryview(data)
        if view.nbytes > cfg.max_message_bytes:
            raise Rejected("oversize", f"{view.nbytes} bytes > max_message_bytes {cfg.max_message_bytes}")
        if view.nbytes <= TAG_BYTES:
            raise Rejected("truncated", f"{view.nbytes} bytes")
        packed, tag = view[:-TAG_BYTES], view[-TAG_BYTES:]
        if not hmac.compare_digest(hmac.new(self._key, packed, hashlib.sha256).digest(), tag):
            raise Rejected("bad_signature", f"{view.nbytes}-byte message claimed to be from agent {sender}")
        try:
            env = msgpack.unpackb(
                packed,
                raw=False,
                strict_map_key=True,
                use_list=True,
                max_bin_len=cfg.max_message_bytes,
                max_str_len=1 << 16,
                max_array_len=1 << 16,
                max_map_len=1 << 12,
                max_ext_len=0,
            )
        except Exception as err:  # untrusted bytes: msgpack raises many types (ValueError, ExtraData, StackError ...)
            raise Rejected("bad_envelope", f"not msgpack: {type(err).__name__}") from None
        if not isinstance(env, dict):
            raise Rejected("bad_envelope", f"the envelope is a {type(env).__name__}, not a map")
        schema = env.get("schema")
        if type(schema) is not int or schema != cfg.schema_version:  # not 2.0 or True either
            raise Rejected("unknown_schema", f"schema {schema!r}; this agent speaks {cfg.schema_version}")
        if set(env) != _ENVELOPE_KEYS:
            raise Rejected("bad_envelope", f"fields {sorted(env)}; expected {sorted(_ENVELOPE_KEYS)}")
        for name, typ in (("team", str), ("kind", str), ("sender", int), ("version", int), ("seq", int)):
            if not isinstance(env[name], typ) or isinstance(env[name], bool):
                raise Rejected("bad_envelope", f"field {name!r} is a {type(env[name]).__name__}")
        if not isinstance(env["ts"], float) or not isinstance(env["body"], dict):
            raise Rejected("bad_envelope", "field 'ts' must be a float and 'body' a map")
        if env["team"] != cfg.team:
            raise Rejected("wrong_team", f"team {env['team']!r}; we are {cfg.team!r}")
        kind = env["kind"]
        if kind not in KINDS:
            raise Rejected("unknown_kind", f"kind {kind[:40]!r}; known: {', '.join(KINDS)}")
        if env["sender"] != sender:
            raise Rejected("wrong_sender", f"envelope says agent {env['sender']}, the key says agent {sender}")
        if kind not in kinds:
            raise Rejected("wrong_kind", f"a {kind} message where {', '.join(kinds)} was expected")
        if not (0 <= env["version"] < 2**63 and 0 <= env["seq"] < 2**63):
            raise Rejected("bad_envelope", "version and seq must be in [0, 2**63)")
        if kind not in MAP_KINDS:
            schema_, closed = CONTROL_SCHEMAS[kind]
            if err := _check_body(schema_, env["body"], closed=closed):
                raise Rejected("bad_body", f"{kind}: {err}")
            last = self._seen.get((sender, kind), -1)
            if env["seq"] <= last:
                raise Rejected(
                    "replay" if env["seq"] == last else "stale", f"{kind} seq {env['seq']} <= accepted seq {last}"
                )
            self._seen[(sender, kind)] = env["seq"]
        return Envelope(kind, sender, env["version"], env["seq"], env["ts"], env["body"], view.nbytes)

    def decode_control(self, data: bytes, *, sender: int, kind: str | None = None) -> Envelope:
        """``open`` for control messages only (of ``kind``, when given); map kinds are ``wrong_kind``."""
        return self.open(data, sender=sender, kinds=(kind,) if kind else tuple(CONTROL_SCHEMAS))

    # ---- checkpoints ----------------------------------------------------------------------------------------

    def state_dict(self) -> dict:
        """Replay state (plain values): ``{"seq": int, "seen": {"sender/kind": seq}}``."""
        return {"seq": self._seq, "seen": {f"{s}/{k}": q for (s, k), q in self._seen.items()}}

    def load_state_dict(self, state: dict) -> None:
        """Restore what ``state_dict`` returned."""
        self._seq = int(state["seq"])
        self._seen = {(int(s), k): int(q) for s, k, q in ((*key.split("/", 1), q) for key, q in state["seen"].items())}
