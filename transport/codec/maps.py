"""Map messages as sparse zstd deltas: :class:`MapSender` and :class:`MapReceiver` (one pair per local agent).

Protocol (docs/wire-format.md, "Bases"): a sender keeps an undo log of its last ``history_versions`` encoded
versions and deltas against the newest of them that the peer has acked holding (else against version 0, the
common initial map). Each message announces the oldest version the sender can still rebuild (``window``); the
receiver keeps undo steps for what it received down to that version, so any base the sender may pick is one the
receiver still holds, whatever was lost, duplicated or reordered. A base it lacks anyway (it restarted) raises
:class:`NeedSnapshot`; the snapshot is a delta against version 0, which every receiver holds.
"""

from __future__ import annotations

import hashlib
import secrets
from dataclasses import dataclass

import numpy as np
import torch

from transport.codec.arrays import (
    Zstd,
    planes_decode,
    planes_encode,
    rows_predict,
    rows_unpredict,
    zigzag_decode,
    zigzag_encode,
)
from transport.codec.config import MAX_LATTICE_CODE
from transport.codec.quantize import (
    counter_codes,
    counter_values,
    dequantize_fp16,
    lattice_codes,
    lattice_recover,
    lattice_values,
)
from transport.codec.envelope import MAP_KINDS, MAX_HELD, Codec, Envelope
from transport.codec.errors import NeedSnapshot, Rejected
from transport.codec.history import Lattice, Scratch, Step, UndoLog, differs
from udon_mesh.consensus.messages import MapMessage
from udon_mesh.errors import CheckpointError, ConfigError

_PAYLOAD_KEYS = {"epoch", "base", "window", "init", "shape", "values", "counters", "nnz", "zstd"}
# exact float32 theta | float16 of (theta - initial theta) | zigzag of lattice-code differences against the base
_VALUE_DTYPES = {"f32": "<f4", "f16d": "<f2", "lat": "<u4"}
# zigzag of the int32 counter differences against the base (wrapping) | of counter-lattice code differences
_COUNTER_CODINGS = ("i32zd", "lat")
_LATTICE_FIELDS = {"step": "values", "counter_step": "counters"}  # body key present iff that section is "lat"
_INDEX_BYTES = 4  # index gaps as uint32 planes
_COUNTER_BYTES = 4


def _flat(
    msg: MapMessage, what: str, shape: tuple[int, int] | None, *, check_finite: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """``msg``'s theta (float32 [P * F]) and counters (int32 [P * F]) as numpy views; ValueError if unusable."""
    theta, counters = msg.theta.detach().cpu(), msg.counters.detach().cpu()
    if theta.dtype != torch.float32 or counters.dtype != torch.int32:
        raise ValueError(f"{what}: theta must be float32 and counters int32, got {theta.dtype}, {counters.dtype}")
    if theta.dim() != 2 or theta.shape != counters.shape or (shape and tuple(theta.shape) != shape):
        raise ValueError(f"{what}: theta {list(theta.shape)} / counters {list(counters.shape)} must both be {shape}")
    t, c = theta.contiguous().numpy().reshape(-1), counters.contiguous().numpy().reshape(-1)
    if t.size >= 2**32:
        raise ValueError(f"{what}: {t.size} parameters; the wire format indexes at most 2**32 - 1")
    if check_finite and not np.isfinite(t).all():
        raise ValueError(f"{what}: theta holds NaN or Inf")
    return t, c


def _fingerprint(theta: np.ndarray, counters: np.ndarray, shape: tuple[int, int]) -> bytes:
    """16-byte BLAKE2b of the initial map, so agents built from different seeds or grids notice."""
    h = hashlib.blake2b(digest_size=16)
    h.update(np.asarray(shape, "<i8").tobytes())
    h.update(theta.astype("<f4", copy=False).tobytes())
    h.update(counters.astype("<i4", copy=False).tobytes())
    return h.digest()


class _MapEnd:
    """What both ends of map messages share: the codec, the common initial map (version 0), work buffers."""

    def __init__(self, codec: Codec, initial: MapMessage):
        if initial.version != 0:
            raise ValueError(f"the initial map must be version 0, got {initial.version}")
        self._codec = codec
        self._shape: tuple[int, int] = tuple(initial.theta.shape)  # type: ignore[assignment]
        t0, c0 = _flat(initial, "initial map", None)
        self._t0, self._c0 = t0.copy(), c0.copy()  # [P * F]
        self._init = _fingerprint(self._t0, self._c0, self._shape)
        self._zstd = Zstd(codec.cfg.zstd_level)
        self._scratch = Scratch(self._t0.size)
        step = np.float32(codec.cfg.lattice_step)
        # lattice-coded undo steps need R(L(c)) == c, true when |theta0| <= 2^21 step (docs/wire-format.md)
        lattice = codec.cfg.quantize == "lattice" and float(np.abs(self._t0).max(initial=0.0)) <= MAX_LATTICE_CODE * step
        self._lattice = Lattice(self._t0, step) if lattice else None

    def _new_log(self) -> UndoLog:
        return UndoLog(self._zstd, self._lattice)


class MapSender(_MapEnd):
    """Encodes one local agent's map for each peer, as a delta against a version that peer holds.

    ``initial``: the common version-0 map (every agent builds the same one from the team seed). The sender
    keeps its own copy of the newest version it encoded (as receivers rebuild it) and an undo log of older ones;
    encoding the same version for several peers reuses that copy. Not thread-safe: use it from the agent's thread.
    """

    def __init__(self, codec: Codec, initial: MapMessage):
        super().__init__(codec, initial)
        self.epoch = secrets.randbits(63)  # names this sender's versions; a restarted sender gets a new one
        self._log = self._new_log()
        # full copies of older versions that peers' deltas are against (base version -> theta, counters [P * F],
        # lattice codes or None): rebuilt once from the packed log when a peer's base changes, dropped when unused
        self._bases: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray | None]] = {}
        self._version = 0
        self._t, self._c = self._t0.copy(), self._c0.copy()  # current version as receivers rebuild it (updated)
        mode = codec.cfg.quantize
        self._step = np.float32(codec.cfg.lattice_step) if mode == "lattice" else None
        self._cstep = codec.cfg.counter_step if mode == "lattice" else 1  # counters on multiples of it (1: exact)
        # fp16: float16 [P * F] of (theta - theta0) of the current version (then _t == dequantised _h)
        self._h = np.zeros(self._t0.size, np.float16) if mode == "fp16" else None
        self._quantized = mode != "none"  # the current version is quantised (version 0 is, by definition)
        self._tin = self._t0.copy() if mode == "fp16" else None  # fp16: the newest input theta, exact
        # lattice: int32 [P * F] codes of the current version (then _t == lattice_values(_codes)); version 0: all 0
        self._codes = np.zeros(self._t0.size, np.int32) if mode == "lattice" else None
        self._acked: dict[int, tuple[int, int, frozenset[int]]] = {}  # peer -> (ack seq, version, held versions)
        # the last step's indices and the current values there (theta, counters, fp16 codes): saves gathers
        self._fresh: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None] | None = None
        self._sealed: dict[int, bytes] = {}  # base -> the current version's "map" message (peers sharing a base)

    @property
    def version(self) -> int:
        """The newest version encoded so far (0: none)."""
        return self._version

    def encode(self, peer: int, msg: MapMessage) -> bytes:
        """Kind "map": ``msg`` as a delta against the newest version ``peer`` acked that is still in our history
        (version 0 when none). ``msg.version`` must be >= every version encoded before."""
        self._advance(msg)
        base = self._base_for(peer)
        if base not in self._sealed:
            self._sealed[base] = self._seal("map", base)
        return self._sealed[base]

    def encode_snapshot(self, msg: MapMessage | None = None) -> bytes:
        """Kind "snapshot": ``msg`` (default: the newest encoded version) against version 0; any receiver applies it."""
        if msg is not None:
            self._advance(msg)
        if self._version == 0:
            raise ValueError("no map version >= 1 was encoded yet; there is nothing to snapshot")
        return self._seal("snapshot", 0)

    def on_ack(self, env: Envelope) -> bool:
        """Learn what ``env.sender`` holds from an "ack" or "snapshot_request" envelope; False if not about us."""
        if env.kind not in ("ack", "snapshot_request") or env.body["target"] != self._codec.agent_id:
            return False
        prev = self._acked.get(env.sender)
        if prev is not None and env.seq <= prev[0]:
            return False  # an older ack (or request) than one already seen
        if env.body["epoch"] != self.epoch:  # it holds versions of a previous life of ours: useless as bases
            self._acked[env.sender] = (env.seq, 0, frozenset())
        else:
            self._acked[env.sender] = (env.seq, env.body["version"], frozenset(env.body["held"]))
        return True

    def acked_version(self, peer: int) -> int:
        """The newest of our versions ``peer`` is known to hold (0: only the initial map); skip sending if >=."""
        acked = self._acked.get(peer)
        return acked[1] if acked else 0

    # ---- internals --------------------------------------------------------------------------------------------

    def _advance(self, msg: MapMessage) -> None:
        """Make ``msg`` the current version (once per version), logging the step back to the previous one."""
        if msg.sender != self._codec.agent_id:
            raise ValueError(f"message of agent {msg.sender} given to agent {self._codec.agent_id}'s MapSender")
        if msg.version == self._version and msg.version > 0:
            return
        if msg.version <= self._version:
            raise ValueError(f"map version {msg.version} after version {self._version}: versions must increase")
        what = f"map version {msg.version}"
        t, c = _flat(msg, what, self._shape, check_finite=False)  # checked below where it changed
        if self._cstep > 1:
            c = self._counters(c)
        if self._quantized and self._codes is not None:  # lattice: new values only where a code or counter moved
            codes = lattice_codes(self._t0, t, self._step)  # type: ignore[arg-type]
            if codes is not None:
                changed = self._scratch.changed(codes, c, self._codes, self._c)
                new_t = lattice_values(self._t0[changed], codes[changed], self._step)  # type: ignore[arg-type]
                self._commit(msg.version, changed, new_t, c[changed], None, codes[changed])
                return
        elif self._quantized:  # fp16, current version quantised: look only where the input moved
            moved = self._scratch.changed(t, c, self._tin, self._c)
            q = self._quantize(self._t0[moved], t[moved])
            if q is not None:
                target, h, _ = q
                self._commit(msg.version, moved, target, c[moved], h)
                self._tin[moved] = t[moved]
                return
        q_all = None  # the general path: the whole reconstruction, compared with the current one
        if self._codec.cfg.quantize != "none":
            if not np.isfinite(t).all():
                raise ValueError(f"{what}: theta holds NaN or Inf; refusing to send it")
            q_all = self._quantize(self._t0, t)  # None: out of range, this version goes exactly, as float32
        target = t if q_all is None else q_all[0]
        changed = self._scratch.changed(self._t, self._c, target, c)
        new_t = target[changed]
        if not np.isfinite(new_t).all():  # a NaN differs from every value before it
            raise ValueError(f"{what}: theta holds NaN or Inf; refusing to send it")
        h_all, codes_all = (None, None) if q_all is None else q_all[1:]
        self._commit(msg.version, changed, new_t, c[changed], None if h_all is None else h_all[changed],
                     None if codes_all is None or not self._quantized else codes_all[changed])
        self._h, self._quantized = h_all, q_all is not None
        self._tin = t.copy() if h_all is not None else None
        if codes_all is not None:
            self._codes = codes_all

    def _counters(self, c: np.ndarray) -> np.ndarray:
        """Counters [K] on the counter lattice (int32)."""
        return counter_values(counter_codes(c, self._cstep), self._cstep)

    def _quantize(self, theta0: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, ...] | None:
        """(reconstruction float32 [K], fp16 codes or None, lattice codes int32 or None) of ``theta`` [K]; None if it
        cannot be quantised (NaN/Inf, or out of range: |theta - theta0| > 65504 for fp16, > 2**21 steps)."""
        with np.errstate(over="ignore", invalid="ignore"):
            if self._step is not None:
                if not np.isfinite(theta).all():
                    return None
                codes = lattice_codes(theta0, theta, self._step)
                return None if codes is None else (lattice_values(theta0, codes, self._step), None, codes)
            h = (theta - theta0).astype(np.float16)
        return (dequantize_fp16(theta0, h), h, None) if np.isfinite(h).all() else None

    def _commit(
        self, version: int, changed: np.ndarray, new_t: np.ndarray, new_c: np.ndarray, new_h: np.ndarray | None,
        new_codes: np.ndarray | None = None,
    ) -> None:
        """Move the current version to ``version`` (new values at ``changed``), logging the step back.
        ``new_codes``: lattice codes at ``changed`` when both versions are on the lattice (the step packs them)."""
        step_codes = None
        if new_codes is not None and self._codes is not None:
            if self._lattice is not None:
                step_codes = (self._codes[changed] - new_codes).astype(np.int32)
            self._codes[changed] = new_codes
        if self._version > 0:  # version 0 needs no step: it is rebuilt from the initial map
            self._log.push(Step(self._version, changed, self._t[changed], self._c[changed], step_codes), new_t, new_c)
        self._t[changed], self._c[changed] = new_t, new_c
        if new_h is not None and self._h is not None:
            self._h[changed] = new_h
        self._version = version
        self._fresh = (changed, new_t, new_c, new_h)
        self._sealed = {}
        cfg = self._codec.cfg
        self._log.trim(max_steps=cfg.history_versions, max_bytes=cfg.history_bytes)
        kept = set(self._log.versions())
        self._bases = {v: full for v, full in self._bases.items() if v in kept}

    def _base_copy(self, base: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Full theta/counters of logged version ``base``; keeps copies only of bases some peer uses now."""
        if base not in self._bases:
            t, c = self._t.copy(), self._c.copy()
            self._log.rebuild_full(base, t, c)
            codes = None if self._step is None else lattice_recover(self._t0, t, self._step).astype(np.int32)
            self._bases[base] = (t, c, codes)
        in_use = {self._base_for(p) for p in self._acked} | {base}
        self._bases = {v: full for v, full in self._bases.items() if v in in_use}
        return self._bases[base]

    def _base_for(self, peer: int) -> int:
        acked = self._acked.get(peer)
        if acked is None:
            return 0
        usable = set(self._log.versions())
        return max((v for v in acked[2] if v in usable and v < self._version), default=0)

    def _seal(self, kind: str, base: int) -> bytes:
        cfg = self._codec.cfg
        versions = self._log.versions()
        base_codes = None  # lattice codes of the base at `where` (None: recover them from its values)
        if versions and base == versions[-1]:  # the previous version: its undo step says where and what
            where, t_b, c_b = self._log.rebuild(base, self._t, self._c, np.empty(0, np.int64), self._scratch)
            step = self._log.steps[-1]
            if getattr(step, "codes", None) is not None:
                base_codes = self._codes[where] + step.codes  # type: ignore[index, union-attr]
        elif base in versions:  # older: compare with a full copy of it, rebuilt once per base
            t_full, c_full, codes_full = self._base_copy(base)
            where = self._scratch.changed(self._t, self._c, t_full, c_full)
            t_b, c_b = t_full[where], c_full[where]
            base_codes = None if codes_full is None else codes_full[where]
        else:  # version 0, no longer in the log: compare with the initial map
            where = self._scratch.changed(self._t, self._c, self._t0, self._c0)
            t_b, c_b = self._t0[where], self._c0[where]
            base_codes = np.zeros(where.size, np.int32)
        if self._fresh is not None and where is self._fresh[0]:
            t_v, c_v, h_v = self._fresh[1:]
        else:
            t_v, c_v, h_v = self._t[where], self._c[where], None if self._h is None else self._h[where]
        if self._h is not None:  # fp16 steps also list moved inputs whose float16 code stayed: keep what differs
            keep = differs(t_v, c_v, t_b, c_b)
            where, t_v, c_v, t_b, c_b, h_v = where[keep], t_v[keep], c_v[keep], t_b[keep], c_b[keep], h_v[keep]
        idx = where  # int64 [K] sorted; every path above lists only elements that differ from the base
        extra = {}
        if self._h is not None:
            values, coding = planes_encode(h_v), "f16d"
        elif self._step is not None and self._quantized:  # lattice-code differences against the base
            b_codes = lattice_recover(self._t0[idx], t_b, self._step) if base_codes is None else base_codes
            d = self._codes[idx].astype(np.int64) - b_codes  # type: ignore[index]
            values, coding, extra = planes_encode(zigzag_encode(d)), "lat", {"step": float(self._step)}
        else:
            values, coding = planes_encode(t_v), "f32"
        gaps = planes_encode(np.diff(idx, prepend=-1).astype(np.uint32))  # >= 1; idx = cumsum(gaps) - 1
        if self._cstep > 1:  # counter-lattice code differences
            d = counter_codes(c_v, self._cstep) - counter_codes(c_b, self._cstep)
            c_coding, extra["counter_step"] = "lat", self._cstep
        else:
            d, c_coding = c_v - c_b, "i32zd"  # int32, wrapping
        counters = planes_encode(zigzag_encode(rows_predict(idx, d.astype(np.int32), self._shape[1])))
        raw = b"".join((gaps, values, counters))
        if len(raw) > cfg.max_decompressed_bytes:
            raise ConfigError(
                f"map version {self._version} needs {len(raw)} decompressed bytes > max_decompressed_bytes "
                f"{cfg.max_decompressed_bytes}; raise it for the whole team"
            )
        versions = self._log.versions()
        body = {
            "epoch": self.epoch,
            "base": base,
            "window": versions[0] if versions else self._version,
            "init": self._init,
            "shape": list(self._shape),
            "values": coding,
            "counters": c_coding,
            "nnz": int(idx.size),
            "zstd": self._zstd.compress(raw),
            **extra,
        }
        data = self._codec.seal(kind, body, version=self._version)
        if len(data) > cfg.max_message_bytes:
            raise ConfigError(
                f"map version {self._version} encodes to {len(data)} bytes > max_message_bytes "
                f"{cfg.max_message_bytes}; raise it for the whole team, or set quantize = 'fp16'"
            )
        return data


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
        idx, values, dcount = self._sections(p)
        # base values around idx: S covers idx and everything where the base differs from our current copy
        if p.base == cur_v:
            where, pos = idx, slice(None)
            t_b, c_b = t_cur, c_cur = cur_t[idx], cur_c[idx]
        elif r is not None and p.base in r.log.versions():
            where, t_b, c_b = r.log.rebuild(p.base, cur_t, cur_c, idx, self._scratch)
            pos = np.searchsorted(where, idx)
        else:  # version 0, outside our log: compare our copy with the initial map
            mask = self._scratch.mask
            mask[self._scratch.changed(cur_t, cur_c, self._t0, self._c0)] = True
            mask[idx] = True
            where = np.flatnonzero(mask)
            mask[where] = False
            t_b, c_b, pos = self._t0[where], self._c0[where], np.searchsorted(where, idx)
        if p.base != cur_v:
            t_cur, c_cur = cur_t[where], cur_c[where]
        if p.coding == "lat":  # the version's codes: the base's (recovered from its bits) plus the differences
            t0 = self._t0[idx]
            codes = lattice_recover(t0, t_b[pos], p.step) + values  # type: ignore[arg-type]
            if p.nnz and int(np.abs(codes).max()) > MAX_LATTICE_CODE:
                raise Rejected("bad_payload", f"a lattice code beyond +-{MAX_LATTICE_CODE}")
            values = lattice_values(t0, codes, p.step)  # type: ignore[arg-type]
        if p.counter_coding == "lat":
            ccodes = counter_codes(c_b[pos], p.counter_step) + dcount
            if p.nnz and int(np.abs(ccodes).max()) > (2**31 - 1) // p.counter_step:
                raise Rejected("bad_payload", "a counter-lattice code beyond the int32 range")
            new_counts = counter_values(ccodes, p.counter_step)
        else:
            new_counts = c_b[pos] + dcount  # int32, wrapping like the sender's difference
        new_t, new_c = t_b.copy(), c_b.copy()
        new_t[pos], new_c[pos] = values, new_counts
        # ---- every check passed: commit ----
        changed = differs(t_cur, c_cur, new_t, new_c)
        step_idx = where[changed]
        if r is None:
            r = _Replica(p.epoch, 0, self._t0.copy(), self._c0.copy(), self._new_log())
            self._replicas[env.sender] = r
        if r.epoch != p.epoch:  # the sender restarted: its old versions are no bases any more
            r.log.clear()
        elif r.version > 0:  # version 0 needs no step: it is rebuilt from the initial map
            r.log.push(Step(r.version, step_idx, t_cur[changed], c_cur[changed]), new_t[changed], new_c[changed])
        r.theta[step_idx], r.counters[step_idx] = new_t[changed], new_c[changed]
        r.epoch, r.version = p.epoch, env.version
        r.log.trim(before=p.window, max_steps=MAX_HELD - 1, max_bytes=self._codec.cfg.history_bytes)
        return self._message(env.sender, r)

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
        if not isinstance(b["values"], str) or b["values"] not in _VALUE_DTYPES or b["counters"] not in _COUNTER_CODINGS:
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
        """Decompress and check: indices (int64 [K]), new theta values (float32 [K]; "lat": the int64 lattice-code
        differences against the base), counter differences (int32 [K]: of counters, or "lat" of their codes)."""
        n_val = p.nnz * np.dtype(_VALUE_DTYPES[p.coding]).itemsize
        raw = self._zstd.decompress(p.blob, p.nnz * self._element_bytes(p.coding))
        gaps = planes_decode(raw[: _INDEX_BYTES * p.nnz], "<u4", p.nnz)
        if p.nnz and int(gaps.min()) == 0:
            raise Rejected("index_order", "changed-element indices repeat or go backwards")
        idx = np.cumsum(gaps, dtype=np.int64) - 1
        if p.nnz and int(idx[-1]) >= self._t0.size:
            raise Rejected("index_range", f"index {int(idx[-1])} >= {self._t0.size} elements")
        coded = planes_decode(raw[_INDEX_BYTES * p.nnz : _INDEX_BYTES * p.nnz + n_val], _VALUE_DTYPES[p.coding], p.nnz)
        residuals = zigzag_decode(planes_decode(raw[_INDEX_BYTES * p.nnz + n_val :], "<u4", p.nnz))
        dcount = rows_unpredict(idx, residuals, self._shape[1])
        if p.coding == "lat":
            return idx, zigzag_decode(coded).astype(np.int64), dcount
        if not np.isfinite(coded).all():
            raise Rejected("non_finite", f"{int((~np.isfinite(coded)).sum())} NaN/Inf values")
        values = coded if p.coding == "f32" else dequantize_fp16(self._t0[idx], coded)
        if not np.isfinite(values).all():
            raise Rejected("non_finite", "a dequantised value overflows float32")
        return idx, values, dcount
