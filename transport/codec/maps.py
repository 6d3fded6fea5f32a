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

from transport.codec.arrays import Zstd, planes_decode, planes_encode, zigzag_decode, zigzag_encode
from transport.codec.envelope import MAP_KINDS, MAX_HELD, Codec, Envelope
from transport.codec.errors import NeedSnapshot, Rejected
from transport.codec.history import Scratch, Step, UndoLog, differs
from udon_mesh.consensus.messages import MapMessage
from udon_mesh.errors import CheckpointError, ConfigError

_PAYLOAD_KEYS = {"epoch", "base", "window", "init", "shape", "values", "counters", "nnz", "zstd"}
_VALUE_DTYPES = {"f32": "<f4", "f16d": "<f2"}  # exact float32 theta | float16 of (theta - initial theta)
_COUNTER_CODING = "i32zd"  # zigzag of the int32 counter differences against the base (wrapping), uint32 planes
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


def _dequantize(theta0: np.ndarray, h: np.ndarray) -> np.ndarray:
    """theta0 + h in float32, and exactly theta0 where h == 0 (the rule both ends apply)."""
    q = theta0 + h.astype(np.float32)
    np.copyto(q, theta0, where=h == 0)
    return q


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


class MapSender(_MapEnd):
    """Encodes one local agent's map for each peer, as a delta against a version that peer holds.

    ``initial``: the common version-0 map (every agent builds the same one from the team seed). The sender
    keeps its own copy of the newest version it encoded (as receivers rebuild it) and an undo log of older ones;
    encoding the same version for several peers reuses that copy. Not thread-safe: use it from the agent's thread.
    """

    def __init__(self, codec: Codec, initial: MapMessage):
        super().__init__(codec, initial)
        self.epoch = secrets.randbits(63)  # names this sender's versions; a restarted sender gets a new one
        self._log = UndoLog()
        self._version = 0
        self._t, self._c = self._t0.copy(), self._c0.copy()  # current version as receivers rebuild it (updated)
        # float16 [P * F] of (theta - theta0) when the current version is quantised (then _t == dequantised _h)
        self._h = np.zeros(self._t0.size, np.float16) if codec.cfg.quantize == "fp16" else None
        self._tin = self._t0.copy() if self._h is not None else None  # fp16: the newest input theta, exact
        self._acked: dict[int, tuple[int, int, frozenset[int]]] = {}  # peer -> (ack seq, version, held versions)
        # the last step's indices and the current values there (theta, counters, fp16 codes): saves gathers
        self._fresh: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None] | None = None

    @property
    def version(self) -> int:
        """The newest version encoded so far (0: none)."""
        return self._version

    def encode(self, peer: int, msg: MapMessage) -> bytes:
        """Kind "map": ``msg`` as a delta against the newest version ``peer`` acked that is still in our history
        (version 0 when none). ``msg.version`` must be >= every version encoded before."""
        self._advance(msg)
        return self._seal("map", self._base_for(peer))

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
        if self._h is not None:  # fp16, current version quantised: look only where the input moved
            moved = self._scratch.changed(t, c, self._tin, self._c)
            with np.errstate(over="ignore", invalid="ignore"):
                h = (t[moved] - self._t0[moved]).astype(np.float16)
            if np.isfinite(h).all():
                self._commit(msg.version, moved, _dequantize(self._t0[moved], h), c[moved], h)
                self._tin[moved] = t[moved]
                return
        h_all = None  # the general path: the whole reconstruction, compared with the current one
        if self._codec.cfg.quantize == "fp16":
            if not np.isfinite(t).all():
                raise ValueError(f"{what}: theta holds NaN or Inf; refusing to send it")
            with np.errstate(over="ignore"):
                h_all = (t - self._t0).astype(np.float16)  # [P * F]
            if not np.isfinite(h_all).all():
                h_all = None  # some |theta - theta0| > 65504: this version goes exactly, as float32
        target = t if h_all is None else _dequantize(self._t0, h_all)
        changed = self._scratch.changed(self._t, self._c, target, c)
        new_t = target[changed]
        if not np.isfinite(new_t).all():  # a NaN differs from every value before it
            raise ValueError(f"{what}: theta holds NaN or Inf; refusing to send it")
        self._commit(msg.version, changed, new_t, c[changed], None if h_all is None else h_all[changed])
        self._h = h_all
        if h_all is not None:
            self._tin = t.copy()

    def _commit(
        self, version: int, changed: np.ndarray, new_t: np.ndarray, new_c: np.ndarray, new_h: np.ndarray | None
    ) -> None:
        """Move the current version to ``version`` (new values at ``changed``), logging the step back."""
        if self._version > 0:  # version 0 needs no step: it is rebuilt from the initial map
            self._log.push(Step(self._version, changed, self._t[changed], self._c[changed]))
        self._t[changed], self._c[changed] = new_t, new_c
        if new_h is not None and self._h is not None:
            self._h[changed] = new_h
        self._version = version
        self._fresh = (changed, new_t, new_c, new_h)
        cfg = self._codec.cfg
        self._log.trim(max_steps=cfg.history_versions, max_bytes=cfg.history_bytes)

    def _base_for(self, peer: int) -> int:
        acked = self._acked.get(peer)
        if acked is None:
            return 0
        usable = set(self._log.versions())
        return max((v for v in acked[2] if v in usable and v < self._version), default=0)

    def _seal(self, kind: str, base: int) -> bytes:
        cfg = self._codec.cfg
        none = np.empty(0, np.int64)
        if base in self._log.versions():
            where, t_b, c_b = self._log.rebuild(base, self._t, self._c, none, self._scratch)
        else:  # version 0, no longer in the log: compare with the initial map
            where = self._scratch.changed(self._t, self._c, self._t0, self._c0)
            t_b, c_b = self._t0[where], self._c0[where]
        if self._fresh is not None and where is self._fresh[0]:
            t_v, c_v, h_v = self._fresh[1:]
        else:
            t_v, c_v, h_v = self._t[where], self._c[where], None if self._h is None else self._h[where]
        changed = differs(t_v, c_v, t_b, c_b)
        idx = where[changed]  # int64 [K] sorted
        if self._h is not None:
            values, coding = planes_encode(h_v[changed]), "f16d"  # type: ignore[index]
        else:
            values, coding = planes_encode(t_v[changed]), "f32"
        gaps = planes_encode(np.diff(idx, prepend=-1).astype(np.uint32))  # >= 1; idx = cumsum(gaps) - 1
        counters = planes_encode(zigzag_encode(c_v[changed] - c_b[changed]))  # int32, wrapping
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
            "counters": _COUNTER_CODING,
            "nnz": int(idx.size),
            "zstd": self._zstd.compress(raw),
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
        new_t, new_c = t_b.copy(), c_b.copy()
        new_t[pos], new_c[pos] = values, c_b[pos] + dcount  # int32, wrapping like the sender's difference
        # ---- every check passed: commit ----
        changed = differs(t_cur, c_cur, new_t, new_c)
        step_idx = where[changed]
        if r is None:
            r = _Replica(p.epoch, 0, self._t0.copy(), self._c0.copy(), UndoLog())
            self._replicas[env.sender] = r
        if r.epoch != p.epoch:  # the sender restarted: its old versions are no bases any more
            r.log.clear()
        elif r.version > 0:  # version 0 needs no step: it is rebuilt from the initial map
            r.log.push(Step(r.version, step_idx, t_cur[changed], c_cur[changed]))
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
            replicas[int(s)] = _Replica(int(d["epoch"]), msg.version, t.copy(), c.copy(), UndoLog())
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
        if set(b) != _PAYLOAD_KEYS:
            raise Rejected("bad_payload", f"fields {sorted(b)[:12]}; expected {sorted(_PAYLOAD_KEYS)}")
        ints = ("epoch", "base", "window", "nnz")
        if any(isinstance(b[k], bool) or not isinstance(b[k], int) or not 0 <= b[k] < 2**63 for k in ints):
            raise Rejected("bad_payload", f"{', '.join(ints)} must be integers in [0, 2**63)")
        if not isinstance(b["init"], bytes) or not isinstance(b["zstd"], bytes):
            raise Rejected("bad_payload", "init and zstd must be binary")
        if b["shape"] != list(self._shape):
            raise Rejected("bad_shape", f"map shape {b['shape']!r}; ours is {list(self._shape)}")
        if b["init"] != self._init:
            raise Rejected("wrong_initial", "the sender's initial map differs; check the team seed and grid config")
        if not isinstance(b["values"], str) or b["values"] not in _VALUE_DTYPES or b["counters"] != _COUNTER_CODING:
            raise Rejected("bad_dtype", f"values {b['values']!r}, counters {b['counters']!r}")
        if not b["base"] < env.version or b["window"] > env.version or (env.kind == "snapshot" and b["base"] != 0):
            raise Rejected("bad_payload", f"base {b['base']}, window {b['window']} for version {env.version}")
        if b["base"] != 0 and b["base"] < b["window"]:
            raise Rejected("bad_payload", f"base {b['base']} is older than the sender's window {b['window']}")
        nnz, limit = b["nnz"], self._codec.cfg.max_decompressed_bytes
        if nnz * self._element_bytes(b["values"]) > limit:
            raise Rejected("oversize_decompressed", f"{nnz} changed elements need more than {limit} bytes")
        if nnz > self._t0.size:
            raise Rejected("bad_payload", f"{nnz} changed elements in a map of {self._t0.size}")
        return _Payload(b["epoch"], b["base"], b["window"], b["values"], nnz, b["zstd"])

    @staticmethod
    def _element_bytes(coding: str) -> int:
        return _INDEX_BYTES + np.dtype(_VALUE_DTYPES[coding]).itemsize + _COUNTER_BYTES

    def _sections(self, p: _Payload) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Decompress and check: indices (int64 [K]), new theta values (float32 [K]), counter deltas (int32 [K])."""
        n_val = p.nnz * np.dtype(_VALUE_DTYPES[p.coding]).itemsize
        raw = self._zstd.decompress(p.blob, p.nnz * self._element_bytes(p.coding))
        gaps = planes_decode(raw[: _INDEX_BYTES * p.nnz], "<u4", p.nnz)
        if p.nnz and int(gaps.min()) == 0:
            raise Rejected("index_order", "changed-element indices repeat or go backwards")
        idx = np.cumsum(gaps, dtype=np.int64) - 1
        if p.nnz and int(idx[-1]) >= self._t0.size:
            raise Rejected("index_range", f"index {int(idx[-1])} >= {self._t0.size} elements")
        coded = planes_decode(raw[_INDEX_BYTES * p.nnz : _INDEX_BYTES * p.nnz + n_val], _VALUE_DTYPES[p.coding], p.nnz)
        if not np.isfinite(coded).all():
            raise Rejected("non_finite", f"{int((~np.isfinite(coded)).sum())} NaN/Inf values")
        values = coded if p.coding == "f32" else _dequantize(self._t0[idx], coded)
        if not np.isfinite(values).all():
            raise Rejected("non_finite", "a dequantised value overflows float32")
        dcount = zigzag_decode(planes_decode(raw[_INDEX_BYTES * p.nnz + n_val :], "<u4", p.nnz))
        return idx, values, dcount
