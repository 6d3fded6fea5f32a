"""The receiving end of map messages: :class:`MapReceiver` (one per local agent, one replica per peer).

Every check of docs/wire-format.md ("Map payload") happens before anything is applied; a replica moves to a new
version in one step, or not at all.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from transport.codec.envelope import MAP_KINDS, MAX_HELD, Codec, Envelope
from transport.codec.errors import NeedSnapshot, Rejected
from transport.codec.history import Step, UndoLog
from transport.codec.maps import (
    _COUNTER_BYTES,
    _COUNTER_CODINGS,
    _INDEX_BYTES,
    _LATTICE_FIELDS,
    _PAYLOAD_KEYS,
    _VALUE_DTYPES,
    _flat,
    _MapEnd,
)
from transport.codec.quantize import dequantize_fp16
from transport.messages import MapMessage
from udon_common.errors import CheckpointError


@dataclass
class _Replica:
    """Our copy of one peer's map. ``theta``/``counters`` are ours alone (callers get copies)."""

    epoch: int
    version: int
    theta: np.ndarray  # float32 [P * F]
    counters: np.ndarray  # int32 [P * F]
    log: UndoLog


@dataclass(frozen=True)
class _Payload:
    epoch: int
    base: int
    window: int
    coding: str
    nnz: int
    blob: bytes
    step: np.float32 | None  # values "lat": the lattice step
    counter_coding: str
    counter_step: int  # counters "lat": the counter-lattice step (else 1)


class MapReceiver(_MapEnd):
    """Holds one local agent's replicas of its peers' maps, and applies their map messages to them.

    Not thread-safe: use it from the agent's thread."""

    def __init__(self, codec: Codec, initial: MapMessage):
        super().__init__(codec, initial)
        self._replicas: dict[int, _Replica] = {}

    def decode(self, data: bytes, *, sender: int) -> MapMessage:
        """Apply a "map" or "snapshot" message from ``sender`` (named by the Zenoh key); return the new replica.

        Raises :class:`Rejected` or :class:`NeedSnapshot`, and then changes nothing. On success the replica
        moves to the message's version at once. The returned tensors are the caller's own copies."""
        return self.receive(self._codec.open(data, sender=sender, kinds=MAP_KINDS))

    def receive(self, env: Envelope) -> MapMessage:
        """``decode`` for an envelope already opened with ``Codec.open``."""
        if env.kind not in MAP_KINDS:
            raise Rejected("wrong_kind", f"a {env.kind} message given to MapReceiver")
        r = self._replicas.get(env.sender)
        cur_v, cur_t, cur_c = (r.version, r.theta, r.counters) if r else (0, self._t0, self._c0)
        if env.version <= cur_v:
            what = "replay" if env.version == cur_v else "stale"
            raise Rejected(what, f"agent {env.sender}'s map version {env.version}; we hold version {cur_v}")
        p = self._parse(env)
        same_epoch = r is not None and r.epoch == p.epoch
        if p.base not in (0, cur_v) and not (same_epoch and p.base in r.log.versions()):  # type: ignore[union-attr]
            raise NeedSnapshot(env.sender, env.version, p.base)
        if p.base == cur_v and p.base != 0 and not same_epoch:
            raise NeedSnapshot(env.sender, env.version, p.base)
        idx, coded, dcount = self._sections(p)
        # the base around idx: base_t / base_c [M] hold it at the elements S (`where`: idx and everything where
        # the base differs from our current copy), idx[i] is S[pos[i]]; full maps when the base is one we hold
        rebuilt = p.base != cur_v and r is not None and p.base in r.log.versions()
        if rebuilt:
            where, base_t, base_c = r.log.rebuild(p.base, cur_t, cur_c, idx, self._scratch)  # type: ignore[union-attr]
            pos = np.searchsorted(where, idx)
        else:  # the current version (the usual case), or version 0 outside our log: the initial map
            base_t, base_c, pos = (cur_t, cur_c, idx) if p.base == cur_v else (self._t0, self._c0, idx)
        values, counts = self._k.reconstruct(  # raises Rejected for codes beyond the lattice
            self._t0, idx, base_t, base_c, pos, coded, dcount, step=p.step if p.coding == "lat" else None,
            counter_step=p.counter_step if p.counter_coding == "lat" else None,
        )
        # ---- every check passed: commit (the replica moves where the new version differs from it) ----
        if r is None:
            r = _Replica(p.epoch, 0, self._t0.copy(), self._c0.copy(), self._new_log())
            self._replicas[env.sender] = r
        if rebuilt:
            new_t, new_c = base_t.copy(), base_c.copy()
            new_t[pos], new_c[pos] = values, counts
            d = self._k.commit(r.theta, r.counters, where, new_t, new_c)
        elif p.base == cur_v:
            d = self._k.commit(r.theta, r.counters, idx, values, counts)
        else:
            d = self._k.commit_onto(r.theta, r.counters, self._t0, self._c0, idx, values, counts)
        assert d is not None  # (no finiteness check asked)
        if r.epoch != p.epoch:  # the sender restarted: its old versions are no bases any more
            r.log.clear()
        elif r.version > 0:  # version 0 needs no step: it is rebuilt from the initial map
            r.log.push(Step(r.version, d.idx, d.old_t, d.old_c), d.new_t, d.new_c)
        r.epoch, r.version = p.epoch, env.version
        r.log.trim(before=p.window, max_steps=MAX_HELD - 1, max_bytes=self._codec.cfg.history_cap(self._t0.size))
        return self._message(env.sender, r)

    def senders(self) -> list[int]:
        """The agents whose map we hold a replica of."""
        return sorted(self._replicas)

    def ack_for(self, sender: int) -> bytes | None:
        """An "ack" telling ``sender`` which of its versions we hold; None before any of its maps was applied."""
        r = self._replicas.get(sender)
        if r is None:
            return None
        return self._codec.encode_control("ack", self._held(sender, r), version=r.version)

    def snapshot_request_for(self, sender: int) -> bytes:
        """A "snapshot_request" for ``sender``'s snapshot queryable (after :class:`NeedSnapshot`)."""
        r = self._replicas.get(sender)
        body = self._held(sender, r) if r else {"target": sender, "epoch": 0, "version": 0, "held": []}
        return self._codec.encode_control("snapshot_request", body, version=body["version"])

    def replica(self, sender: int) -> MapMessage | None:
        """A copy of our replica of ``sender``'s map; None before any of its maps was applied."""
        r = self._replicas.get(sender)
        return self._message(sender, r) if r else None

    def version(self, sender: int) -> int:
        """The version of ``sender``'s map we hold (0: only the initial map)."""
        r = self._replicas.get(sender)
        return r.version if r else 0

    def state_dict(self) -> dict:
        """Replicas for a checkpoint: ``{"replicas": {sender: {"epoch", "version", "theta", "counters"}}}``."""
        return {
            "replicas": {
                s: {"epoch": r.epoch, "version": r.version, **self._tensors(r)} for s, r in self._replicas.items()
            }
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore replicas saved by ``state_dict`` (history is not saved: bases restart from the replica)."""
        replicas = {}
        for s, d in state["replicas"].items():
            msg = MapMessage(int(s), int(d["version"]), d["theta"], d["counters"])
            try:
                t, c = _flat(msg, f"checkpointed replica of agent {s}", self._shape)
            except ValueError as err:
                raise CheckpointError(f"{err}; the checkpoint does not match this map configuration") from None
            replicas[int(s)] = _Replica(int(d["epoch"]), msg.version, t.copy(), c.copy(), self._new_log())
        self._replicas = replicas

    # ---- internals --------------------------------------------------------------------------------------------

    def _held(self, sender: int, r: _Replica) -> dict:
        held = sorted({*r.log.versions(), r.version})[-MAX_HELD:]
        return {"target": sender, "epoch": r.epoch, "version": r.version, "held": held}

    def _tensors(self, r: _Replica) -> dict[str, torch.Tensor]:
        return {
            "theta": torch.from_numpy(r.theta.reshape(self._shape).copy()),
            "counters": torch.from_numpy(r.counters.reshape(self._shape).copy()),
        }

    def _message(self, sender: int, r: _Replica) -> MapMessage:
        return MapMessage(sender, r.version, **self._tensors(r))

    def _parse(self, env: Envelope) -> _Payload:
        """Check the payload's fields against our map and limits (no decompression yet)."""
        b = env.body
        keys = _PAYLOAD_KEYS | {k for k, coding in _LATTICE_FIELDS.items() if b.get(coding) == "lat"}
        if set(b) != keys:
            raise Rejected("bad_payload", f"fields {sorted(b)[:12]}; expected {sorted(keys)}")
        ints = ("epoch", "base", "window", "nnz")
        if any(isinstance(b[k], bool) or not isinstance(b[k], int) or not 0 <= b[k] < 2**63 for k in ints):
            raise Rejected("bad_payload", f"{', '.join(ints)} must be integers in [0, 2**63)")
        if not isinstance(b["init"], bytes) or not isinstance(b["zstd"], bytes):
            raise Rejected("bad_payload", "init and zstd must be binary")
        if b["shape"] != list(self._shape):
            raise Rejected("bad_shape", f"map shape {b['shape']!r}; ours is {list(self._shape)}")
        if b["init"] != self._init:
            raise Rejected("wrong_initial", "the sender's initial map differs; check the team seed and grid config")
        known = isinstance(b["values"], str) and b["values"] in _VALUE_DTYPES and b["counters"] in _COUNTER_CODINGS
        if not known:
            raise Rejected("bad_dtype", f"values {b['values']!r}, counters {b['counters']!r}")
        step, cstep = b.get("step"), b.get("counter_step", 1)  # present exactly with "lat" (keys checked above)
        if b["values"] == "lat":
            if not isinstance(step, float) or not 2**-60 <= step <= 1.0 or float(np.float32(step)) != step:
                raise Rejected("bad_payload", f"lattice step {step!r}: must be a float32 value in [2**-60, 1]")
            step = np.float32(step)
        if isinstance(cstep, bool) or not isinstance(cstep, int) or not 1 <= cstep <= 2**20:
            raise Rejected("bad_payload", f"counter_step {cstep!r}: must be an integer in [1, 2**20]")
        if not b["base"] < env.version or b["window"] > env.version or (env.kind == "snapshot" and b["base"] != 0):
            raise Rejected("bad_payload", f"base {b['base']}, window {b['window']} for version {env.version}")
        if b["base"] != 0 and b["base"] < b["window"]:
            raise Rejected("bad_payload", f"base {b['base']} is older than the sender's window {b['window']}")
        nnz, limit = b["nnz"], self._codec.cfg.max_decompressed_bytes
        if nnz * self._element_bytes(b["values"]) > limit:
            raise Rejected("oversize_decompressed", f"{nnz} changed elements need more than {limit} bytes")
        if nnz > self._t0.size:
            raise Rejected("bad_payload", f"{nnz} changed elements in a map of {self._t0.size}")
        return _Payload(b["epoch"], b["base"], b["window"], b["values"], nnz, b["zstd"], step, b["counters"], cstep)

    @staticmethod
    def _element_bytes(coding: str) -> int:
        return _INDEX_BYTES + np.dtype(_VALUE_DTYPES[coding]).itemsize + _COUNTER_BYTES

    def _sections(self, p: _Payload) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Decompress and check: indices (int64 [K]), coded values ([K]: "lat" the zigzag uint32 lattice-code
        differences against the base, else the new theta, float32), counter differences (int32 [K]: of
        counters, or "lat" of their codes)."""
        raw = self._zstd.decompress(p.blob, p.nnz * self._element_bytes(p.coding))
        idx, coded, dcount = self._k.unpack(raw, p.nnz, _VALUE_DTYPES[p.coding], features=self._shape[1],
                                            size=self._t0.size)
        if p.coding == "lat":
            return idx, coded, dcount
        if not np.isfinite(coded).all():
            raise Rejected("non_finite", f"{int((~np.isfinite(coded)).sum())} NaN/Inf values")
        values = coded if p.coding == "f32" else dequantize_fp16(self._t0[idx], coded)
        if not np.isfinite(values).all():
            raise Rejected("non_finite", "a dequantised value overflows float32")
        return idx, values, dcount
