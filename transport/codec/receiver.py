"""The receiving end of map messages: :class:`MapReceiver` (one per local agent, one replica per peer).

Every check of docs/wire-format.md ("Map payload") happens before anything is applied; a replica takes a message's
entries in one step, or not at all. Messages of a sender apply in increasing version order (an older or repeated
one is refused as ``stale`` / ``replay``); a sender's new epoch (it restarted) starts its replica afresh, if
sealed after the newest message applied (envelope ``seq``, which grows with the sender's clock across restarts):
a map of a previous process of the sender, or a replay of one, is ``stale``.
"""

from __future__ import annotations

import secrets
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from transport.codec.arrays import WIDTHS, width_bytes
from transport.codec.envelope import MAP_KINDS, MAX_HELD, MAX_VERSION, Codec, Envelope
from transport.codec.errors import Rejected
from transport.codec.maps import (
    COUNTER_CODINGS,
    LATTICE_FIELDS,
    PAYLOAD_KEYS,
    SECTIONS,
    VALUE_DTYPES,
    EntryCoding,
    MapEnd,
    entries_kernel,
    flat,
    payload_bytes,
    read_only,
    section_items,
    unpack,
    widest,
)
from transport.codec.stored import (
    restore_counters,
    restore_values,
    restore_written,
    store_counters,
    store_values,
    store_written,
)
from transport.messages import MapMessage
from udon_common.errors import CheckpointError

_EMPTY_I64 = np.empty(0, np.int64)  # "none kept" for the kernels


@dataclass
class _Replica:
    """Our copy of one peer's map. ``theta``/``counters`` are ours alone (callers get copies)."""

    epoch: int
    version: int
    theta: np.ndarray  # float32 [P * F]
    counters: np.ndarray  # int32 [P * F]
    applied: deque = field(default_factory=lambda: deque(maxlen=MAX_HELD))  # versions applied, oldest first
    written: np.ndarray | None = None  # int64 [P * F]: the version that last wrote each entry (0: initial or unknown)
    seq: int = 0  # envelope sequence number of the newest message applied: orders the sender's epochs


@dataclass(frozen=True)
class Proposal:
    """What a checked map message would write into a replica, for a plausibility screen (``MapReceiver.receive``).

    The arrays are [K], at the message's entries ``idx``; ``old_*`` is what the replica holds there now (the initial
    map when the message starts a replica: a new sender, or a new epoch of it, ``old_version`` 0); ``old_written``
    the version that wrote each of those entries (0: the initial map; checkpoints keep it across a restart)."""

    sender: int
    old_version: int
    version: int
    idx: np.ndarray  # int64 [K]
    old_written: np.ndarray  # int64 [K]
    old_theta: np.ndarray  # float32 [K]
    theta: np.ndarray  # float32 [K]
    old_counters: np.ndarray  # int32 [K]
    counters: np.ndarray  # int32 [K]
    body: dict  # the checked payload fields (values / counters codings, step, counter_step)


@dataclass(frozen=True)
class Screened:
    """A screen's verdict: the values to write and whether they are the message's own (False: some were clipped;
    the version is then not listed as held, so the sender keeps those entries owed and sends them again)."""

    theta: np.ndarray  # float32 [K]
    counters: np.ndarray  # int32 [K]
    exact: bool


Screen = Callable[[Proposal], Screened]  # may raise Rejected (then nothing is applied)


class MapReceiver(MapEnd):
    """Holds one local agent's replicas of its peers' maps, and applies their map messages to them.

    ``life`` names this receiver's state in its acks: a sender whose shadow of us counts from another life starts
    it afresh (we restarted and may lack what we had acked); ``backend``: maps.BACKENDS. Not thread-safe: use it
    from the agent's thread."""

    def __init__(self, codec: Codec, initial: MapMessage, backend: str = "auto"):
        super().__init__(codec, initial, backend)
        self.life = secrets.randbits(62) + 1
        self._replicas: dict[int, _Replica] = {}

    def decode(self, data: bytes, *, sender: int) -> MapMessage:
        """Apply a "map" or "snapshot" message from ``sender`` (named by the Zenoh key); return the new replica.

        Raises :class:`Rejected`, and then changes nothing. The returned tensors are the caller's own copies."""
        return self.receive(self._codec.open(data, sender=sender, kinds=MAP_KINDS))

    def receive(self, env: Envelope, screen: Screen | None = None) -> MapMessage:
        """``decode`` for an envelope already opened with ``Codec.open``; ``screen``: the plausibility bounds the
        entries pass before they are written (udon_mesh/exchange/bounds.py)."""
        if env.kind not in MAP_KINDS:
            raise Rejected("wrong_kind", f"a {env.kind} message given to MapReceiver")
        body = self._check(env)
        r = self._replicas.get(env.sender)
        if r is not None and r.epoch == body["epoch"] and env.version <= r.version:
            what = "replay" if env.version == r.version else "stale"
            raise Rejected(what, f"agent {env.sender}'s map version {env.version}; we hold version {r.version}")
        if r is not None and r.epoch != body["epoch"] and env.seq <= r.seq:
            raise Rejected(
                "stale",
                f"a map of another epoch of agent {env.sender} sealed before the one we hold "
                f"(seq {env.seq} <= {r.seq}): a previous process of it, or a replay",
            )
        rows, coding, f = body["rows"], body["values"], self.features
        sizes = (width_bytes(n, w) for n, w in zip(section_items(rows, f), body["widths"], strict=True))
        sections = [self._section(blob, n) for blob, n in zip(body["zstd"], sizes, strict=True)]
        idx, vcodes, ccodes = unpack(sections, body["widths"], rows, coding, f, self._shape[0], self._backend)
        coding = EntryCoding.from_body(body, self._t0)
        values = coding.values(vcodes, idx, self._backend)
        if not np.isfinite(values).all():
            raise Rejected("non_finite", f"{int((~np.isfinite(values)).sum())} NaN/Inf values")
        counts = coding.counts(ccodes)
        fresh = r is None or r.epoch != body["epoch"]  # a new sender, or a new life of it: from the initial map
        exact = True
        if screen is not None:
            old_t, old_c, old_w = self._held_at(idx, None if fresh else r)
            verdict = screen(
                Proposal(
                    env.sender, 0 if fresh else r.version, env.version, idx, old_w, old_t, values, old_c, counts, body
                )
            )
            values, counts, exact = verdict.theta, verdict.counters, verdict.exact
        # ---- every check passed: commit ----
        if fresh:
            r = self._replicas[env.sender] = _Replica(body["epoch"], 0, self._t0.copy(), self._c0.copy())
        self._commit(r, idx, values, counts, env.version if screen is not None else None)
        r.version, r.seq = env.version, env.seq
        if exact:  # a clipped message is not acked as held: its entries stay owed
            r.applied.append(env.version)
        return self._message(env.sender, r)

    def senders(self) -> list[int]:
        """The agents whose map we hold a replica of."""
        return sorted(self._replicas)

    def forget(self, sender: int) -> None:
        """Drop our replica of ``sender``'s map (its key was revoked)."""
        self._replicas.pop(sender, None)

    def ack_for(self, sender: int) -> bytes | None:
        """An "ack" telling ``sender`` which of its versions we applied; None before any of its maps was."""
        r = self._replicas.get(sender)
        if r is None:
            return None
        body = {"target": sender, "epoch": r.epoch, "life": self.life, "version": r.version, "held": list(r.applied)}
        return self._codec.encode_control("ack", body, version=r.version, to=sender)

    def replica(self, sender: int) -> MapMessage | None:
        """A copy of our replica of ``sender``'s map; None before any of its maps was applied."""
        r = self._replicas.get(sender)
        return self._message(sender, r) if r else None

    def theta(self, sender: int) -> np.ndarray | None:
        """Our replica of ``sender``'s theta (float32 [P * F], read-only view); None before any of its maps."""
        r = self._replicas.get(sender)
        return None if r is None else read_only(r.theta)

    def counters(self, sender: int) -> np.ndarray | None:
        """Our replica of ``sender``'s counters (int32 [P * F], read-only view); None before any of its maps."""
        r = self._replicas.get(sender)
        return None if r is None else read_only(r.counters)

    def epoch(self, sender: int) -> int | None:
        """The epoch of ``sender``'s map we hold (None: no replica of it)."""
        r = self._replicas.get(sender)
        return r.epoch if r else None

    def version(self, sender: int) -> int:
        """The version of ``sender``'s map we hold (0: only the initial map)."""
        r = self._replicas.get(sender)
        return r.version if r else 0

    def state_dict(self) -> dict:
        """Replicas and our life, for a checkpoint."""
        return {"life": self.life, "replicas": {s: self._stored(r) for s, r in self._replicas.items()}}

    def load_state_dict(self, state: dict, *, same_life: bool = True) -> None:
        """Restore what ``state_dict`` saved. ``same_life``: keep the saved life (a clean stop: we hold all we
        acked); else a new one, and no replicas (we may lack entries we acked: the senders start afresh)."""
        # an implausible version (saved before the bound existed) must not outlive a restart: start afresh
        if not same_life or any(not 0 <= int(d["version"]) <= MAX_VERSION for d in state["replicas"].values()):
            self._replicas, self.life = {}, secrets.randbits(62) + 1
            return
        self._replicas = {int(s): self._restored(int(s), d) for s, d in state["replicas"].items()}
        self.life = int(state["life"])

    def stored_replica(self, state: dict, sender: int) -> MapMessage | None:
        """Our replica of ``sender``'s map as ``state`` (a ``state_dict``) saved it; None when it holds none."""
        d = state["replicas"].get(sender)
        return None if d is None else self._message(sender, self._restored(sender, d))

    # ---- internals --------------------------------------------------------------------------------------------
    def _check(self, env: Envelope) -> dict:
        """The payload's fields against our map and limits (no decompression yet)."""
        b = env.body
        keys = PAYLOAD_KEYS | {k for k, coding in LATTICE_FIELDS.items() if b.get(coding) == "lat"}
        if set(b) != keys:
            raise Rejected("bad_payload", f"fields {sorted(b)[:12]}; expected {sorted(keys)}")
        if any(isinstance(b[k], bool) or not isinstance(b[k], int) or not 0 <= b[k] < 2**63 for k in ("epoch", "rows")):
            raise Rejected("bad_payload", "epoch and rows must be integers in [0, 2**63)")
        if not isinstance(b["init"], bytes):
            raise Rejected("bad_payload", "init must be binary")
        blobs, widths = b["zstd"], b["widths"]
        if not isinstance(blobs, list) or len(blobs) != len(SECTIONS) or not all(isinstance(z, bytes) for z in blobs):
            raise Rejected("bad_payload", f"zstd must be a list of {len(SECTIONS)} binaries, one per section")
        if not isinstance(widths, list) or len(widths) != len(SECTIONS) or not all(type(w) is int for w in widths):
            raise Rejected("bad_payload", f"widths must be a list of {len(SECTIONS)} integers, one per section")
        shape = b["shape"]
        if not isinstance(shape, list) or any(type(n) is not int for n in shape) or shape != list(self._shape):
            raise Rejected("bad_shape", f"map shape {b['shape']!r}; ours is {list(self._shape)}")
        if b["init"] != self._init:
            raise Rejected("wrong_initial", "the sender's initial map differs; check the team seed and grid config")
        if not (isinstance(b["values"], str) and b["values"] in VALUE_DTYPES and b["counters"] in COUNTER_CODINGS):
            raise Rejected("bad_dtype", f"values {b['values']!r}, counters {b['counters']!r}")
        step, cstep = b.get("step"), b.get("counter_step", 1)  # present exactly with "lat" (keys checked above)
        if b["values"] == "lat" and (
            not isinstance(step, float) or not 2**-60 <= step <= 1.0 or float(np.float32(step)) != step
        ):
            raise Rejected("bad_payload", f"lattice step {step!r}: must be a float32 value in [2**-60, 1]")
        if isinstance(cstep, bool) or not isinstance(cstep, int) or not 1 <= cstep <= 2**20:
            raise Rejected("bad_payload", f"counter_step {cstep!r}: must be an integer in [1, 2**20]")
        if any(w not in WIDTHS or w > most for w, most in zip(widths, widest(b["values"]), strict=True)):
            raise Rejected("bad_payload", f"section widths {widths}: each one of {WIDTHS}, values in f16d at most 16")
        rows, limit = b["rows"], self._codec.cfg.max_decompressed_bytes
        if payload_bytes(widths, self.features, rows) > limit:
            raise Rejected("oversize_decompressed", f"{rows} rows need more than {limit} bytes")
        if rows > self._shape[0]:
            raise Rejected("bad_payload", f"{rows} rows in a map of {self._shape[0]}")
        return b

    def _section(self, blob: bytes, size: int) -> np.ndarray:
        """One section's ``size`` bytes from its frame (b"" and no frame for a section of no bytes)."""
        if size == 0 and blob == b"":
            return np.empty(0, np.uint8)
        if size == 0:
            raise Rejected("bad_compression", "a section of no bytes must come as b'', not a frame")
        return self._zstd.decompress(blob, size)

    def _stored(self, r: _Replica) -> dict:
        """A replica for a checkpoint: lattice codes and zstd (transport/codec/stored.py), exact."""
        step = np.float32(self._codec.cfg.lattice_step)
        return {
            "epoch": r.epoch,
            "version": r.version,
            "seq": r.seq,
            "applied": list(r.applied),
            "values": store_values(self._t0, r.theta, step, self._zstd),
            "counters": store_counters(r.counters, self._zstd),
        } | ({} if r.written is None else {"written": store_written(r.written, self._zstd)})

    def _restored(self, sender: int, d: dict) -> _Replica:
        """Inverse of ``_stored`` (also reads the float32 tensors that checkpoint version 1 stored)."""
        if "values" in d:
            t, c = (
                restore_values(d["values"], self._t0, self._zstd),
                restore_counters(d["counters"], self.size, self._zstd),
            )
        else:
            msg = MapMessage(sender, int(d["version"]), d["theta"], d["counters"])
            try:
                t, c = (a.copy() for a in flat(msg, f"checkpointed replica of agent {sender}", self._shape))
            except ValueError as err:
                raise CheckpointError(f"{err}; the checkpoint does not match this map configuration") from None
        applied = deque((int(v) for v in d["applied"]), maxlen=MAX_HELD)
        version = int(d["version"])
        written = restore_written(d["written"], self.size, version, self._zstd) if "written" in d else None
        return _Replica(int(d["epoch"]), version, t, c, applied, written, seq=int(d.get("seq", 0)))

    def _held_at(self, idx: np.ndarray, r: _Replica | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What replica ``r`` (None: the initial map) holds at entries ``idx``: theta (float32 [K]), counters (int32
        [K]) and the version that wrote each (int64 [K]; 0 where none is kept)."""
        theta, counters = (self._t0, self._c0) if r is None else (r.theta, r.counters)
        written = None if r is None else r.written
        kernel = entries_kernel(self._backend)
        if kernel is None:
            return theta[idx], counters[idx], np.zeros(idx.size, np.int64) if written is None else written[idx]
        out = np.empty(idx.size, np.float32), np.empty(idx.size, np.int32), np.empty(idx.size, np.int64)
        kernel.held_at(idx, theta, counters, _EMPTY_I64 if written is None else written, *out)
        return out

    def _commit(
        self, r: _Replica, idx: np.ndarray, theta: np.ndarray, counters: np.ndarray, version: int | None
    ) -> None:
        """Write a message's entries into ``r`` (and, with ``version``, which version wrote them: ``r.written``,
        kept from the first screened message on)."""
        if version is not None and r.written is None:
            r.written = np.zeros(self.size, np.int64)
        kernel = entries_kernel(self._backend)
        if kernel is None:
            r.theta[idx], r.counters[idx] = theta, counters
            if version is not None:
                r.written[idx] = version
            return
        written = _EMPTY_I64 if version is None else r.written
        theta, counters = np.ascontiguousarray(theta, np.float32), np.ascontiguousarray(counters, np.int32)
        kernel.commit(idx, theta, counters, version or 0, r.theta, r.counters, written)

    def _tensors(self, r: _Replica) -> dict[str, torch.Tensor]:
        return {
            "theta": torch.from_numpy(r.theta.reshape(self._shape).copy()),
            "counters": torch.from_numpy(r.counters.reshape(self._shape).copy()),
        }

    def _message(self, sender: int, r: _Replica) -> MapMessage:
        return MapMessage(sender, r.version, **self._tensors(r))
