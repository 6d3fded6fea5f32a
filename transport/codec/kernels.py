"""The codec's per-element passes over maps and payload sections, in numpy or compiled: one result, bit for bit.

:class:`NumpyKernels` is the reference (vectorised numpy, runs everywhere); :class:`CompiledKernels` runs the same
passes fused in ``codec_cpu.cpp`` (JIT-compiled once per machine, like the hash grid), several times faster on a
delta that lists most of the map. ``CodecConfig.backend`` picks one: "auto" (compiled when it builds, else numpy
with one warning), "cpp" or "numpy". Which one wrote a message never shows in its bytes
(tests/test_codec_kernels.py compares them on random maps and on the edge cases).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

import numpy as np

from transport.codec.arrays import (
    planes_decode,
    planes_encode,
    rows_predict,
    rows_unpredict,
    zigzag_decode,
    zigzag_encode,
)
from transport.codec.config import CODEC_BACKENDS, MAX_LATTICE_CODE
from transport.codec.errors import Rejected
from transport.codec.quantize import (
    counter_codes,
    counter_values,
    dequantize_fp16,
    lattice_codes,
    lattice_recover,
    lattice_values,
)
from udon_common.jit import JitExtension

_EXTENSION = JitExtension(
    # no FMA contraction (the float rounding of numpy); no traps (selects vectorise; results are the same)
    "udon_codec_cpu", Path(__file__).with_name("codec_cpu.cpp"), ["-O3", "-ffp-contract=off", "-fno-trapping-math"], [],
    what="map-codec CPU kernel", hint="check the compiler, or set codec.backend = 'numpy'", compile_seconds=30,
)


@dataclass(frozen=True)
class Delta:
    """The elements where a map moved to a new version: indices (int64 [K], sorted) and both versions there."""

    idx: np.ndarray
    old_t: np.ndarray  # float32 [K]
    old_c: np.ndarray  # int32 [K]
    new_t: np.ndarray  # float32 [K]
    new_c: np.ndarray  # int32 [K]
    step_codes: np.ndarray | None = None  # int32 [K]: lattice codes of the old version minus the new one


class NumpyKernels:
    """The reference implementation. ``size``: elements of the map (work buffers)."""

    name = "numpy"

    def __init__(self, size: int):
        self._a, self._b = np.empty(size, bool), np.empty(size, bool)
        self._mask: np.ndarray | None = None  # commit_onto's, made on first use

    def changed(self, ta: np.ndarray, ca: np.ndarray, tb: np.ndarray, cb: np.ndarray) -> np.ndarray:
        """Sorted indices (int64) where full-size maps differ bit for bit (4-byte values) or in the counters."""
        if self._a.size != ta.size:  # (work buffers for another map size)
            self._a, self._b = np.empty(ta.size, bool), np.empty(ta.size, bool)
        np.not_equal(ta.view(np.uint32), tb.view(np.uint32), out=self._a)
        np.not_equal(ca, cb, out=self._b)
        return np.flatnonzero(np.logical_or(self._a, self._b, out=self._a))

    def commit(
        self, rep_t: np.ndarray, rep_c: np.ndarray, idx: np.ndarray | None, new_t: np.ndarray, new_c: np.ndarray,
        *, check_finite: bool = False,
    ) -> Delta | None:
        """Move ``rep_t``/``rep_c`` (full maps, in place) to ``new_t``/``new_c`` at ``idx`` (None: everywhere) and
        return where they moved. None (and nothing changed) if ``check_finite`` and a new value there is NaN/Inf."""
        if idx is None:
            where = self.changed(rep_t, rep_c, new_t, new_c)
            nt, nc = new_t[where], new_c[where]
            ot, oc = rep_t[where], rep_c[where]
        else:
            ot, oc = rep_t[idx], rep_c[idx]
            moved = (ot.view(np.uint32) != new_t.view(np.uint32)) | (oc != new_c)
            where, ot, oc, nt, nc = idx[moved], ot[moved], oc[moved], new_t[moved], new_c[moved]
        if check_finite and not np.isfinite(nt).all():
            return None
        rep_t[where], rep_c[where] = nt, nc
        return Delta(where, ot, oc, nt, nc)

    def commit_onto(
        self, rep_t: np.ndarray, rep_c: np.ndarray, base_t: np.ndarray, base_c: np.ndarray, idx: np.ndarray,
        new_t: np.ndarray, new_c: np.ndarray,
    ) -> Delta:
        """:meth:`commit` for the version that is the full maps ``base_t``/``base_c`` everywhere but at ``idx``
        (sorted), where it is ``new_t``/``new_c`` [K]."""
        mask = self._mask if self._mask is not None and self._mask.size == rep_t.size else np.zeros(rep_t.size, bool)
        self._mask = mask
        mask[self.changed(rep_t, rep_c, base_t, base_c)] = True
        mask[idx] = True
        where = np.flatnonzero(mask)  # [M]: idx and everything where the base differs from the replica
        mask[where] = False
        t, c, pos = base_t[where], base_c[where], np.searchsorted(where, idx)
        t[pos], c[pos] = new_t, new_c
        return self.commit(rep_t, rep_c, where, t, c)  # type: ignore[return-value]

    def advance_lattice(
        self, cur_t: np.ndarray, cur_c: np.ndarray, cur_codes: np.ndarray, t: np.ndarray, c: np.ndarray,
        t0: np.ndarray, step: np.float32, counter_step: int, *, step_codes: bool,
    ) -> Delta | None:
        """A sender's new version ``t``/``c`` [N] on the lattice (counters rounded to ``counter_step`` when > 1),
        against its current one (``cur_*``, moved in place where a code or counter changed). None (nothing
        changed) when some code is beyond MAX_LATTICE_CODE or NaN: that version goes as exact float32."""
        if counter_step > 1:
            c = counter_values(counter_codes(c, counter_step), counter_step)
        codes = lattice_codes(t0, t, step)
        if codes is None:
            return None
        moved = self.changed(codes, c, cur_codes, cur_c)
        new_codes = codes[moved]
        new_t, new_c = lattice_values(t0[moved], new_codes, step), c[moved]
        sc = (cur_codes[moved] - new_codes).astype(np.int32) if step_codes else None
        cur_codes[moved] = new_codes
        old_t, old_c = cur_t[moved], cur_c[moved]
        cur_t[moved], cur_c[moved] = new_t, new_c
        return Delta(moved, old_t, old_c, new_t, new_c, sc)

    def advance_fp16(
        self, cur_t: np.ndarray, cur_c: np.ndarray, cur_h: np.ndarray, tin: np.ndarray, t: np.ndarray, c: np.ndarray,
        t0: np.ndarray,
    ) -> tuple[Delta, np.ndarray] | None:
        """A sender's new version ``t``/``c`` [N] in fp16 mode, where the input moved against the previous input
        ``tin``: h = float16(t - t0), theta = t0 + h (t0 where h is 0). Moves ``cur_t``/``cur_c``/``cur_h``
        (float16) and ``tin`` in place there; (the step, h there). None (nothing changed) when some h is not
        finite: that version goes another way."""
        moved = self.changed(t, c, tin, cur_c)
        with np.errstate(over="ignore", invalid="ignore"):
            h = (t[moved] - t0[moved]).astype(np.float16)
        if not np.isfinite(h).all():
            return None
        new_t, new_c = dequantize_fp16(t0[moved], h), c[moved]
        old_t, old_c = cur_t[moved], cur_c[moved]
        cur_t[moved], cur_c[moved], cur_h[moved], tin[moved] = new_t, new_c, h, t[moved]
        return Delta(moved, old_t, old_c, new_t, new_c), h

    def pack(
        self, idx: np.ndarray, values: np.ndarray, c_new: np.ndarray, c_base: np.ndarray, *, features: int,
        counter_step: int = 1, rows: bool = True, values_base: np.ndarray | None = None,
        zigzag_values: bool = False, gather: bool = False, positions: np.ndarray | None = None,
    ) -> bytes | np.ndarray:
        """Sections gaps ‖ values ‖ counters of elements ``idx`` (int64 [K], sorted), byte planes each
        (docs/wire-format.md, "Map payload").

        ``values``: float32 / uint32 / float16 bits as they are; with ``values_base`` (int32) zigzag(values -
        values_base), wrapping (lattice-code differences); with ``zigzag_values`` zigzag(values) (int32).
        Counters: d = counter codes of ``c_new`` - those of ``c_base`` (``counter_step`` > 1), else c_new - c_base
        (int32, wrapping); their row residuals when ``rows`` (map payloads), else d itself (undo steps).
        ``gather``: the value and counter arrays are full maps [N], read at ``idx``; else they are [K], and with
        ``positions`` (int64 [K']) only the elements at those positions are listed."""
        if positions is not None:
            idx, values, c_new, c_base = idx[positions], values[positions], c_new[positions], c_base[positions]
            values_base = None if values_base is None else values_base[positions]
        if gather:
            values, c_new, c_base = values[idx], c_new[idx], c_base[idx]
            values_base = None if values_base is None else values_base[idx]
        if values_base is not None:
            values = zigzag_encode(values.astype(np.int64) - values_base)
        elif zigzag_values:
            values = zigzag_encode(values)
        if counter_step > 1:
            d = (counter_codes(c_new, counter_step) - counter_codes(c_base, counter_step)).astype(np.int32)
        else:
            d = c_new - c_base  # int32, wrapping
        residuals = rows_predict(idx, d, features) if rows else d
        gaps = np.diff(idx, prepend=-1).astype(np.uint32)  # >= 1; idx = cumsum(gaps) - 1
        return b"".join((planes_encode(gaps), planes_encode(values), planes_encode(zigzag_encode(residuals))))

    def unpack(
        self, raw: np.ndarray, k: int, value_dtype: str, *, features: int, rows: bool = True, size: int = 2**62,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Inverse of :meth:`pack`: (indices int64 [K], values [K] of ``value_dtype`` as written, d int32 [K]).
        Raises ``Rejected`` "index_order" for a gap of 0, "index_range" for an index >= ``size``."""
        n_val = k * np.dtype(value_dtype).itemsize
        gaps = planes_decode(raw[: 4 * k], "<u4", k)
        if k and int(gaps.min()) == 0:
            raise Rejected("index_order", "changed-element indices repeat or go backwards")
        idx = np.cumsum(gaps, dtype=np.int64) - 1
        if k and int(idx[-1]) >= size:
            raise Rejected("index_range", f"index {int(idx[-1])} >= {size} elements")
        values = planes_decode(raw[4 * k : 4 * k + n_val], value_dtype, k)
        residuals = zigzag_decode(planes_decode(raw[4 * k + n_val :], "<u4", k))
        return idx, values, rows_unpredict(idx, residuals, features) if rows else residuals

    def reconstruct(
        self, t0: np.ndarray, idx: np.ndarray, base_t: np.ndarray, base_c: np.ndarray, base_idx: np.ndarray,
        coded: np.ndarray, d: np.ndarray, *, step: np.float32 | None, counter_step: int | None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """A receiver's new theta and counters at ``idx`` [K] (the base's at ``base_idx`` of ``base_t``/``base_c``):
        ``step`` (lattice values): L(R(base) + unzigzag(coded)), else ``coded`` (float32) as they are;
        ``counter_step`` (counter lattice): S * (code(base) + d), else base + d (int32, wrapping).
        Raises ``Rejected`` "bad_payload" for a code beyond the lattice's range (theta first)."""
        b_t, b_c = base_t[base_idx], base_c[base_idx]
        if step is not None:
            t0k = t0[idx]
            codes = lattice_recover(t0k, b_t, step) + zigzag_decode(coded.view(np.uint32)).astype(np.int64)
            if idx.size and int(np.abs(codes).max()) > MAX_LATTICE_CODE:
                raise Rejected("bad_payload", f"a lattice code beyond +-{MAX_LATTICE_CODE}")
            values = lattice_values(t0k, codes, step)
        else:
            values = coded.view(np.float32)
        if counter_step is not None:
            ccodes = counter_codes(b_c, counter_step) + d
            if idx.size and int(np.abs(ccodes).max()) > (2**31 - 1) // counter_step:
                raise Rejected("bad_payload", "a counter-lattice code beyond the int32 range")
            return values, counter_values(ccodes, counter_step)
        return values, b_c + d  # int32, wrapping like the sender's difference

    def step_codes(
        self, t0: np.ndarray, idx: np.ndarray, old_t: np.ndarray, new_t: np.ndarray, step: np.float32
    ) -> np.ndarray | None:
        """Lattice codes (int32 [K], old minus new) of an undo step if both versions are on the lattice at
        ``idx`` (L(R(x)) == x bit for bit), else None."""
        t0k = t0[idx]
        old, new = lattice_recover(t0k, old_t, step), lattice_recover(t0k, new_t, step)
        for c, v in ((old, old_t), (new, new_t)):
            if not np.array_equal(lattice_values(t0k, c, step).view(np.uint32), v.view(np.uint32)):
                return None
        return (old - new).astype(np.int32)

    def recover(self, t0: np.ndarray, q: np.ndarray, step: np.float32) -> np.ndarray:
        """R(q), int64 [N] (quantize.lattice_recover)."""
        return lattice_recover(t0, q, step)


class CompiledKernels(NumpyKernels):
    """The same passes, fused in ``codec_cpu.cpp``."""

    name = "cpp"

    def __init__(self, size: int, native: ModuleType):
        super().__init__(0)  # no work buffers: the compiled passes need none
        self._n = native

    def changed(self, ta, ca, tb, cb):
        return self._n.changed(ta, ca, tb, cb)

    def commit(self, rep_t, rep_c, idx, new_t, new_c, *, check_finite=False):
        status, *arrays = self._n.commit(rep_t, rep_c, idx, new_t, new_c, check_finite)
        return None if status else Delta(*arrays)

    def commit_onto(self, rep_t, rep_c, base_t, base_c, idx, new_t, new_c):
        return Delta(*self._n.commit_onto(rep_t, rep_c, base_t, base_c, idx, new_t, new_c)[1:])

    def advance_lattice(self, cur_t, cur_c, cur_codes, t, c, t0, step, counter_step, *, step_codes):
        inv = np.float32(1.0 / float(step))  # as quantize.lattice_codes
        status, *arrays = self._n.advance_lattice(
            cur_t, cur_c, cur_codes, t, c, t0, float(inv), float(step), counter_step, step_codes
        )
        return None if status else Delta(*arrays)

    def advance_fp16(self, cur_t, cur_c, cur_h, tin, t, c, t0):
        status, *arrays, h = self._n.advance_fp16(cur_t, cur_c, cur_h.view(np.uint16), tin, t, c, t0)
        return None if status else (Delta(*arrays), h.view(np.float16))

    def pack(self, idx, values, c_new, c_base, *, features, counter_step=1, rows=True, values_base=None,
             zigzag_values=False, gather=False, positions=None):
        if values.dtype == np.float16:
            values = values.view(np.uint16)
        return self._n.pack(idx, values, values_base, zigzag_values, c_new, c_base, counter_step, features, rows,
                            gather, positions)

    def unpack(self, raw, k, value_dtype, *, features, rows=True, size=2**62):
        dt = np.dtype(value_dtype)
        status, idx, values, d = self._n.unpack(raw, k, dt.itemsize, features, rows, size)
        if status == 1:
            raise Rejected("index_order", "changed-element indices repeat or go backwards")
        if status == 2:
            raise Rejected("index_range", f"index {int(idx[-1])} >= {size} elements")
        return idx, values.view(dt), d

    def reconstruct(self, t0, idx, base_t, base_c, base_idx, coded, d, *, step, counter_step):
        status, values, counts = self._n.reconstruct(
            t0, idx, base_t, base_c, base_idx, coded.view(np.uint32), d, step is not None,
            0.0 if step is None else float(step), counter_step is not None, counter_step or 1,
        )
        if status == 1:
            raise Rejected("bad_payload", f"a lattice code beyond +-{MAX_LATTICE_CODE}")
        if status == 2:
            raise Rejected("bad_payload", "a counter-lattice code beyond the int32 range")
        return values, counts

    def step_codes(self, t0, idx, old_t, new_t, step):
        return self._n.step_codes(t0, idx, old_t, new_t, float(step))

    def recover(self, t0, q, step):
        return self._n.recover(t0, q, float(step))


def kernels_for(backend: str, size: int) -> NumpyKernels:
    """The kernels ``backend`` names ("auto": compiled when it builds, else numpy after one warning); ``size``:
    elements of the map. "cpp" raises ``KernelBuildError`` (udon_common.jit) when the kernel cannot be built."""
    if backend not in CODEC_BACKENDS:
        raise ValueError(f"unknown codec backend {backend!r}; choose one of {', '.join(CODEC_BACKENDS)}")
    if backend == "numpy":
        return NumpyKernels(size)
    native = _EXTENSION.load() if backend == "cpp" else _EXTENSION.load_or_none("the map codec uses numpy")
    return NumpyKernels(size) if native is None else CompiledKernels(size, native)
