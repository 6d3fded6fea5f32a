"""Map messages as sparse zstd deltas: what :class:`MapSender` (sender.py) and :class:`MapReceiver` (receiver.py)
share — payload constants, the initial map (version 0), work buffers. One pair per local agent.

Protocol (docs/wire-format.md, "Bases"): a sender keeps an undo log of its last ``history_versions`` encoded
versions and deltas against the newest of them that the peer has acked holding (else against version 0, the
common initial map). Each message announces the oldest version the sender can still rebuild (``window``); the
receiver keeps undo steps for what it received down to that version, so any base the sender may pick is one the
receiver still holds, whatever was lost, duplicated or reordered. A base it lacks anyway (it restarted) raises
:class:`NeedSnapshot`; the snapshot is a delta against version 0, which every receiver holds.
"""

from __future__ import annotations

import hashlib

import numpy as np
import torch

from transport.codec.arrays import Zstd
from transport.codec.config import MAX_LATTICE_CODE
from transport.codec.envelope import Codec
from transport.codec.history import Lattice, Scratch, UndoLog
from transport.codec.kernels import kernels_for
from transport.messages import MapMessage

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
        self._k = kernels_for(codec.cfg.backend, self._t0.size)  # numpy or compiled per-element passes
        step = np.float32(codec.cfg.lattice_step)
        # lattice-coded undo steps need R(L(c)) == c, true when |theta0| <= 2^21 step (docs/wire-format.md)
        t0_max = float(np.abs(self._t0).max(initial=0.0))
        lattice = codec.cfg.quantize == "lattice" and t0_max <= MAX_LATTICE_CODE * step
        self._lattice = Lattice(self._t0, step) if lattice else None

    def _new_log(self) -> UndoLog:
        return UndoLog(self._zstd, self._k, self._lattice)
