"""The sending end of map messages: :class:`MapSender` (one per local agent, shared by all its peers).

It keeps its newest encoded version as receivers rebuild it (exact, fp16 or on the lattice), an undo log of older
versions, what each peer acked, and full copies of the older bases peers' deltas are against (docs/wire-format.md,
"Bases").
"""

from __future__ import annotations

import secrets

import numpy as np

from transport.codec.envelope import Codec, Envelope
from transport.codec.history import Step
from transport.codec.kernels import Delta
from transport.codec.maps import _flat, _MapEnd
from transport.codec.quantize import (
    counter_codes,
    counter_values,
    dequantize_fp16,
    lattice_codes,
    lattice_values,
)
from transport.messages import MapMessage
from udon_common.errors import ConfigError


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
        if self._quantized and self._codes is not None:  # lattice: new values only where a code or counter moved
            delta = self._k.advance_lattice(
                self._t, self._c, self._codes, t, c, self._t0, self._step,  # type: ignore[arg-type]
                self._cstep, step_codes=self._lattice is not None,
            )
            if delta is not None:
                self._log_step(msg.version, delta, None)
                return
        if self._cstep > 1:
            c = self._counters(c)
        if self._codec.cfg.quantize == "none":  # exact: the new values wherever they differ
            delta = self._k.commit(self._t, self._c, None, t, c, check_finite=True)
            if delta is None:  # a NaN differs from every value before it
                raise ValueError(f"{what}: theta holds NaN or Inf; refusing to send it")
            self._log_step(msg.version, delta, None)
            return
        if self._quantized and self._codes is None:  # fp16, current version quantised: look where the input moved
            fp16 = self._k.advance_fp16(self._t, self._c, self._h, self._tin, t, c, self._t0)  # type: ignore[arg-type]
            if fp16 is not None:
                self._log_step(msg.version, *fp16)
                return
        q_all = None  # the general path: the whole reconstruction, compared with the current one
        if self._codec.cfg.quantize != "none":
            if not np.isfinite(t).all():
                raise ValueError(f"{what}: theta holds NaN or Inf; refusing to send it")
            q_all = self._quantize(self._t0, t)  # None: out of range, this version goes exactly, as float32
        target = t if q_all is None else q_all[0]
        changed = self._k.changed(self._t, self._c, target, c)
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
        delta = Delta(changed, self._t[changed], self._c[changed], new_t, new_c, step_codes)
        self._t[changed], self._c[changed] = new_t, new_c
        if new_h is not None and self._h is not None:
            self._h[changed] = new_h
        self._log_step(version, delta, new_h)

    def _log_step(self, version: int, d: Delta, new_h: np.ndarray | None) -> None:
        """The current maps (already moved at ``d.idx``; ``new_h``: their fp16 codes there) are ``version``;
        log the step back."""
        if self._version > 0:  # version 0 needs no step: it is rebuilt from the initial map
            self._log.push(Step(self._version, d.idx, d.old_t, d.old_c, d.step_codes), d.new_t, d.new_c)
        self._version = version
        self._fresh = (d.idx, d.new_t, d.new_c, new_h)
        self._sealed = {}
        cfg = self._codec.cfg
        self._log.trim(max_steps=cfg.history_versions, max_bytes=cfg.history_cap(self._t0.size))
        kept = set(self._log.versions())
        self._bases = {v: full for v, full in self._bases.items() if v in kept}

    def _base_copy(self, base: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Full theta/counters of logged version ``base``; keeps copies only of bases some peer uses now."""
        if base not in self._bases:
            t, c = self._t.copy(), self._c.copy()
            self._log.rebuild_full(base, t, c)
            codes = None if self._step is None else self._k.recover(self._t0, t, self._step).astype(np.int32)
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
        versions = self._log.versions()
        lattice = self._step is not None and self._quantized  # values as lattice-code differences to the base
        extra: dict = {"step": float(self._step)} if lattice else {}  # type: ignore[arg-type]
        if self._cstep > 1:
            extra["counter_step"] = self._cstep
        if not versions or base != versions[-1]:
            # an older base (a full copy of it, rebuilt once) or version 0 outside the log (the initial map):
            # every element where the current version differs, read from the full maps by the kernel
            t_full, c_full, codes_full = self._base_copy(base) if base in versions else (self._t0, self._c0, None)
            where = self._k.changed(self._t, self._c, t_full, c_full)
            if self._h is not None:
                values, values_base = self._h, None
            elif lattice:
                values, values_base = self._codes, codes_full  # None: version 0, whose codes are all 0
            else:
                values, values_base = self._t, None
            raw = self._k.pack(where, values, self._c, c_full, features=self._shape[1], counter_step=self._cstep,
                               values_base=values_base, zigzag_values=lattice, gather=True)
            return self._sealed_message(kind, base, where.size, raw, lattice, extra)
        # the previous version: its undo step says where and what
        where, t_b, c_b = self._log.rebuild(base, self._t, self._c, np.empty(0, np.int64), self._scratch)
        step = self._log.steps[-1]
        if self._fresh is not None and where is self._fresh[0]:
            t_v, c_v, h_v = self._fresh[1:]
        else:
            t_v, c_v, h_v = self._t[where], self._c[where], None if self._h is None else self._h[where]
        if self._h is not None:  # fp16 steps also list moved inputs whose float16 code stayed: list what differs
            keep = self._k.changed(t_v, c_v, t_b, c_b)  # positions in the step
            raw = self._k.pack(where, h_v, c_v, c_b, features=self._shape[1],  # type: ignore[arg-type]
                               counter_step=self._cstep, positions=keep)
            return self._sealed_message(kind, base, keep.size, raw, lattice, extra)
        values_base = None  # every path lists only elements that differ from the base
        if lattice and getattr(step, "codes", None) is not None:
            values = -step.codes  # type: ignore[union-attr]  # current codes minus the base's (step: base - current)
        elif lattice:  # the base's codes from its float32 bits
            values = self._codes[where]  # type: ignore[index]
            values_base = self._k.recover(self._t0[where], t_b, self._step).astype(np.int32)  # type: ignore[arg-type]
        else:
            values = t_v
        raw = self._k.pack(where, values, c_v, c_b, features=self._shape[1], counter_step=self._cstep,
                           values_base=values_base, zigzag_values=lattice)
        return self._sealed_message(kind, base, where.size, raw, lattice, extra)

    def _sealed_message(
        self, kind: str, base: int, nnz: int, raw: bytes | np.ndarray, lattice: bool, extra: dict
    ) -> bytes:
        """Compress the sections ``raw`` of the delta listing ``nnz`` elements against ``base``; sign the envelope."""
        cfg = self._codec.cfg
        coding = "lat" if lattice else "f16d" if self._h is not None else "f32"
        c_coding = "lat" if self._cstep > 1 else "i32zd"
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
            "nnz": int(nnz),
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
