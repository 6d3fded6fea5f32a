"""Signed msgpack envelopes: :class:`Codec` seals and opens every message; control-message schemas.

Frame = ``envelope ‖ signature``: ``envelope`` is one msgpack map, ``signature`` the sender's Ed25519 signature
(64 bytes) of ``SIGN_DOMAIN ‖ SHA-256(envelope)``, made with its own key (transport/codec/identity.py). The
signature is checked against the roster's key of the sender the Zenoh key names before a single byte of the
envelope is parsed; the parser is bounded in objects, not only in bytes. Layout: docs/wire-format.md.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import msgpack

from transport.codec.config import CodecConfig
from transport.codec.errors import Rejected
from transport.codec.identity import OPERATOR_ID, SIGNATURE_BYTES, Keyring

SIGN_DOMAIN = b"udon-envelope/3\x00"  # what is signed: SIGN_DOMAIN ‖ SHA-256(envelope)
MAP_KINDS = ("map", "snapshot")  # bodies are map payloads, checked by MapReceiver
DIRECTED = ("map", "ack")  # kinds whose envelope names one recipient ("to"); the others name none (nil)
UNORDERED = ("link_table", "roster")  # kinds ordered by their version (agents forward the operator's), not by seq
MAX_AGENT_ID = OPERATOR_ID  # as in transport/keys.py (agents 0 .. OPERATOR_ID - 1, and the operator)
MAX_HELD = 65  # versions listed in an ack: the ones a receiver applied last, newest included
MAX_VERSION = 2**40  # a map version (a round) beyond this is implausible: 3,500 years at 10 rounds per second
MAX_CONTAINERS = 1 << 14  # msgpack maps and arrays per envelope (a status of 256 peers needs ~1,000)
MAX_ELEMENTS = 1 << 18  # array items plus map pairs per envelope
_ENVELOPE_KEYS = {"schema", "team", "sender", "to", "kind", "version", "seq", "ts", "body"}


@dataclass(frozen=True)
class Envelope:
    """An authenticated, validated message. ``body``: the control body, or (map kinds) the raw map payload."""

    kind: str
    sender: int  # agent ID, equal to the sender named by the Zenoh key
    version: int  # map/snapshot: the map version; ack: the newest applied; link_table, roster: its version; else 0
    seq: int  # strictly increasing per sending codec (microseconds since the epoch, bumped when needed)
    timestamp: float  # sender's wall clock, seconds since the epoch (informational)
    body: dict
    nbytes: int  # length of the whole message on the wire
    to: int | None = None  # the recipient of a directed kind (map, ack); None for the others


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
_ACK_SCHEMA = {
    "target": (_AGENT, True),
    "epoch": (_COUNT, True),
    "life": (_COUNT, True),
    "version": (_COUNT, True),
    "held": (_versions, True),
}
_LINK_SCHEMA = {
    "src": (_AGENT, True),  # edge src -> dst (agent IDs)
    "dst": (lambda v: None if v is None else _AGENT(v), True),  # None: every edge to and from src
    "success": (_num(0.0, 1.0), False),  # probability that one message crosses the edge
    "rate_bytes_per_s": (_num(0.0, 1e12, none_ok=True), False),  # None: unlimited
    "latency_s": (_num(0.0, 3600.0), False),
    "up": (_bool, False),
    "budget_bytes": (lambda v: None if v is None else _int(1, 2**40)(v), False),  # None: the team's or the rate's
}


def _raw(n: int) -> Callable[[Any], str | None]:
    def check(v: Any) -> str | None:
        return None if isinstance(v, bytes) and len(v) == n else f"must be {n} raw bytes"

    return check


def _agent_keys(v: Any) -> str | None:
    if not isinstance(v, dict) or len(v) > 4096:
        return "must be a map of at most 4096 agents"
    for a, k in v.items():
        if not isinstance(a, str) or not a.isdigit() or _AGENT(int(a)) or int(a) == MAX_AGENT_ID:
            return f"has the agent id {str(a)[:12]!r}"
        if err := _raw(32)(k):
            return f"[{a}] {err}"
    return None


def _boxes(v: Any) -> str | None:
    if not isinstance(v, dict) or len(v) > 4096:
        return "must be a map of at most 4096 agents"
    bad = [
        a for a, k in v.items() if not (isinstance(a, str) and a.isdigit() and isinstance(k, bytes) and len(k) <= 256)
    ]
    return f"has malformed entries {[str(a)[:12] for a in bad[:3]]}" if bad else None


def _agent_list(v: Any) -> str | None:
    if not isinstance(v, list) or len(v) > 4096:
        return "must be a list of at most 4096 agent ids"
    return next((f"[{i}] {e}" for i, x in enumerate(v) if (e := _int(0, MAX_AGENT_ID - 1)(x))), None)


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
    # the team's roster as the operator signed it (identity.Roster; the envelope's version is its version)
    "roster": (
        {
            "team": (lambda v: None if isinstance(v, str) and len(v) <= 64 else "must be a team name", True),
            "operator": (_raw(32), True),
            "agents": (_agent_keys, True),
            "revoked": (_agent_list, True),
            "signature": (_raw(64), True),
            "key_epoch": (_COUNT, False),
            "team_keys": (_boxes, False),
        },
        True,
    ),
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


class _Bounded:
    """msgpack hooks that count containers and their elements, and stop the parser past the limits: an 8 MiB
    envelope of empty maps would otherwise cost ~500 MB of Python objects before any field is checked."""

    def __init__(self) -> None:
        self.containers = self.elements = 0

    def _count(self, n: int) -> None:
        self.containers += 1
        self.elements += n
        if self.containers > MAX_CONTAINERS or self.elements > MAX_ELEMENTS:
            raise ValueError(f"more than {MAX_CONTAINERS} containers or {MAX_ELEMENTS} elements")

    def on_list(self, items: list) -> list:
        self._count(len(items))
        return items

    def on_map(self, pairs: list) -> dict:
        self._count(len(pairs))
        return dict(pairs)


def _unpack(packed: memoryview, cfg: CodecConfig) -> Any:
    hooks = _Bounded()
    return msgpack.unpackb(
        packed,
        raw=False,
        strict_map_key=True,
        use_list=True,
        list_hook=hooks.on_list,
        object_pairs_hook=hooks.on_map,
        max_bin_len=cfg.max_message_bytes,
        max_str_len=1 << 16,
        max_array_len=1 << 16,
        max_map_len=1 << 12,
        max_ext_len=0,
    )


def signed_digest(packed: bytes | memoryview) -> bytes:
    """What a signature covers: SIGN_DOMAIN ‖ SHA-256(envelope)."""
    return SIGN_DOMAIN + hashlib.sha256(packed).digest()


class Codec:
    """Signs and checks the envelopes of one local agent (``agent_id``).

    ``keyring``: the private key it signs with and the team's public keys (transport/codec/identity.py); None:
    shared mode, every key derived from the team ``key``. Keeps, per (sender, control kind), the newest accepted
    sequence number so replays are refused. Not thread-safe: use it from one thread.
    """

    def __init__(
        self,
        cfg: CodecConfig,
        key: bytes | None,
        agent_id: int,
        *,
        keyring: Keyring | None = None,
        clock: Callable[[], float] = time.time,
    ):
        if _AGENT(agent_id):
            raise ValueError(f"agent_id must be in [0, {MAX_AGENT_ID}], got {agent_id!r}")
        if keyring is None:
            if not isinstance(key, bytes) or len(key) < 16:
                raise ValueError("the team key must be at least 16 bytes (see load_team_key)")
            keyring = Keyring.shared(key, cfg.team, agent_id)
        elif keyring.agent_id != agent_id:
            raise ValueError(f"the keyring is agent {keyring.agent_id}'s, the codec agent {agent_id}'s")
        self.cfg = cfg
        self.agent_id = agent_id
        self.keyring = keyring
        self._clock = clock
        self._seq = 0  # last sequence number written
        self._seen: dict[tuple[int, str], int] = {}  # (sender, control kind) -> newest accepted seq

    # ---- writing --------------------------------------------------------------------------------------------

    def encode_control(self, kind: str, body: dict, *, version: int = 0, to: int | None = None) -> bytes:
        """A signed control message (any kind of ``CONTROL_SCHEMAS``); raises ValueError on a bad body."""
        if kind not in CONTROL_SCHEMAS:
            raise ValueError(f"unknown control kind {kind!r}; known: {', '.join(CONTROL_SCHEMAS)}")
        schema, closed = CONTROL_SCHEMAS[kind]
        if err := _check_body(schema, body, closed=closed):
            raise ValueError(f"{kind} message: {err}")
        return self.seal(kind, body, version=version, to=to)

    def seal(self, kind: str, body: dict, *, version: int, to: int | None = None) -> bytes:
        """Low level (MapSender uses it): wrap ``body`` in an envelope from this agent (for ``to``: required by
        the directed kinds, refused by the others) and sign it."""
        if kind not in KINDS:
            raise ValueError(f"unknown kind {kind!r}; known: {', '.join(KINDS)}")
        if (kind in DIRECTED) != (to is not None) or (to is not None and _AGENT(to)):
            raise ValueError(f"a {kind} message {'needs' if kind in DIRECTED else 'takes no'} recipient, got {to!r}")
        self._seq = max(self._seq + 1, int(self._clock() * 1e6))
        envelope = {
            "schema": self.cfg.schema_version,
            "team": self.cfg.team,
            "sender": self.agent_id,
            "to": to,
            "kind": kind,
            "version": int(version),
            "seq": self._seq,
            "ts": float(self._clock()),
            "body": body,
        }
        packed = msgpack.packb(envelope, use_bin_type=True)
        return packed + self.keyring.sign(signed_digest(packed))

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
        if view.nbytes <= SIGNATURE_BYTES:
            raise Rejected("truncated", f"{view.nbytes} bytes")
        if sender == self.agent_id and sender != OPERATOR_ID:  # the operator reads its own tables back
            raise Rejected("self_sender", f"a message on a key naming agent {sender}, which is this agent")
        if not self.keyring.knows(sender):
            raise Rejected(
                "unknown_signer",
                f"agent {sender} has no key in the roster"
                + ("" if self.keyring.roster is None else f" (version {self.keyring.roster.version})"),
            )
        packed, signature = view[:-SIGNATURE_BYTES], view[-SIGNATURE_BYTES:]
        if not self.keyring.verify(sender, bytes(signature), signed_digest(packed)):
            raise Rejected("bad_signature", f"{view.nbytes}-byte message is not signed by agent {sender}'s key")
        try:
            env = _unpack(packed, cfg)
        except Exception as err:  # untrusted bytes: msgpack raises many types (ValueError, ExtraData, StackError ...)
            raise Rejected("bad_envelope", f"not msgpack within the limits: {type(err).__name__}") from None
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
        if not isinstance(env["ts"], float) or not math.isfinite(env["ts"]) or not isinstance(env["body"], dict):
            raise Rejected("bad_envelope", "field 'ts' must be a finite float and 'body' a map")
        if env["team"] != cfg.team:
            raise Rejected("wrong_team", f"team {env['team']!r}; we are {cfg.team!r}")
        kind = env["kind"]
        if kind not in KINDS:
            raise Rejected("unknown_kind", f"kind {kind[:40]!r}; known: {', '.join(KINDS)}")
        if env["sender"] != sender:
            raise Rejected("wrong_sender", f"envelope says agent {env['sender']}, the key says agent {sender}")
        to = env["to"]
        if kind in DIRECTED:
            if isinstance(to, bool) or not isinstance(to, int) or to != self.agent_id:
                raise Rejected("wrong_recipient", f"a {kind} for {to!r}; this is agent {self.agent_id}")
        elif to is not None:
            raise Rejected("bad_envelope", f"a {kind} message names no recipient, got 'to' = {to!r}")
        if kind not in kinds:
            raise Rejected("wrong_kind", f"a {kind} message where {', '.join(kinds)} was expected")
        if not (0 <= env["version"] < 2**63 and 0 <= env["seq"] < 2**63):
            raise Rejected("bad_envelope", "version and seq must be in [0, 2**63)")
        if env["version"] > MAX_VERSION:
            raise Rejected("implausible", f"version {env['version']} > {MAX_VERSION}")
        if kind not in MAP_KINDS:
            schema_, closed = CONTROL_SCHEMAS[kind]
            if err := _check_body(schema_, env["body"], closed=closed):
                raise Rejected("bad_body", f"{kind}: {err}")
            if kind not in UNORDERED:
                last = self._seen.get((sender, kind), -1)
                if env["seq"] <= last:
                    raise Rejected(
                        "replay" if env["seq"] == last else "stale", f"{kind} seq {env['seq']} <= accepted seq {last}"
                    )
                self._seen[(sender, kind)] = env["seq"]
        return Envelope(kind, sender, env["version"], env["seq"], env["ts"], env["body"], view.nbytes, to)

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
