"""Map messages as sparse sets of entries: what :class:`MapSender` (sender.py) and :class:`MapReceiver`
(receiver.py) share — the entry coding, the payload sections, the initial map (version 0).

A map message lists R whole rows of the [P, F] map: their K = R * F entries e (flat index row * F + feature) with
their *absolute* value code and counter, never a difference: applying it overwrites those entries of the
receiver's replica, whatever else the replica holds. A receiver applies a sender's messages in increasing
version order, so its replica is the last value each entry was sent with, and a message that got lost costs
nothing but the entries it carried. The sender keeps, per peer, the state that peer holds as far as its acks tell
(the *shadow*), and owes it every entry where its map differs from that shadow, and so every row holding one;
which of those rows fill the next message's byte budget is the caller's choice (``udon_mesh.exchange``). Whole
rows: the F entries of a row share one index gap and, as row residuals, one counter. Layout: docs/wire-format.md,
"Map payload".

Backends (``BACKENDS``) of the whole-map and whole-message passes (:func:`pack`, :func:`unpack`,
:meth:`EntryCoding.code`, :func:`rows_of`, :func:`gather_rows`): ``"numpy"`` is the reference, ``"cpp"`` the same
arithmetic in one pass each (sections_cpu.cpp: the payload's sections; entries_cpu.cpp: the rest; compiled on
first use, the GIL released), ``"auto"`` the kernels where they build. Same bits.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from types import ModuleType

import numpy as np
import torch

from transport.codec.arrays import (
    Zstd,
    item_width,
    items_decode,
    items_encode,
    width_bytes,
    zigzag_decode,
    zigzag_encode,
)
from transport.codec.config import MAX_LATTICE_CODE
from transport.codec.envelope import Codec
from transport.codec.errors import Rejected
from transport.codec.quantize import counter_codes, counter_values, dequantize_fp16, lattice_codes, lattice_values
from transport.messages import MapMessage
from udon_common.jit import PYBIND_KERNEL_HEADER, JitExtension

PAYLOAD_KEYS = {"epoch", "init", "shape", "values", "counters", "rows", "widths", "zstd"}
SECTIONS = ("gaps", "values", "heads", "residuals")  # of a map payload, in body order (docs/wire-format.md)
# value codings: exact float32 | float16 of (theta - theta0) | zigzag of the absolute lattice code
VALUE_DTYPES = {"f32": "<f4", "f16d": "<f2", "lat": "<u4"}
COUNTER_CODINGS = ("i32z", "lat")  # zigzag of the absolute counter | of its counter-lattice code (row residuals)
LATTICE_FIELDS = {"step": "values", "counter_step": "counters"}  # body key present iff that section is "lat"
CODINGS = {"none": "f32", "fp16": "f16d", "lattice": "lat"}  # CodecConfig.quantize -> value coding
_NOT_FINITE = "theta holds NaN or Inf; refusing to send it"
_BEYOND_LATTICE = f"theta lies beyond {MAX_LATTICE_CODE} lattice steps of theta0; raise lattice_step"
BACKENDS = ("auto", "cpp", "numpy")  # of the passes below: "cpp" = the compiled kernels, "auto" = them where they build
_FLAGS = ["-O3", "-ffp-contract=off", "-fno-trapping-math"]  # no FMA contraction: the lattice rounds as numpy does;
# no FP traps assumed (lets loops vectorise)
_KERNEL = JitExtension(
    "udon_codec_cpu",
    Path(__file__).with_name("entries_cpu.cpp"),
    _FLAGS,
    [],
    what="map entries kernel",
    hint="check the compiler; map messages are coded with numpy meanwhile (slower, same bytes)",
    compile_seconds=15,
    headers=(PYBIND_KERNEL_HEADER,),
)
_SECTIONS = JitExtension(
    "udon_sections_cpu",
    Path(__file__).with_name("sections_cpu.cpp"),
    _FLAGS,
    [],
    what="map payload sections kernel",
    hint="check the compiler; map payloads are packed with numpy meanwhile (slower, same bytes)",
    compile_seconds=10,
    headers=(PYBIND_KERNEL_HEADER,),
)


def load_cpu_kernel() -> ModuleType:
    """The compiled whole-map kernel, with the sections kernel built too (on first call per machine); raises
    KernelBuildError."""
    _SECTIONS.load()
    return _KERNEL.load()


def load_sections_kernel() -> ModuleType:
    """The compiled pack / unpack kernel (built on first call per machine); raises KernelBuildError."""
    return _SECTIONS.load()


def entries_kernel(backend: str) -> ModuleType | None:
    """The compiled kernel for ``backend`` (BACKENDS), None for the numpy path; "cpp" raises KernelBuildError
    where it cannot be built, "auto" warns once and gives None."""
    return _KERNEL.for_backend(backend, BACKENDS, "map messages are coded with numpy")


def sections_kernel(backend: str) -> ModuleType | None:
    """:func:`entries_kernel` for the payload sections (pack, unpack)."""
    return _SECTIONS.for_backend(backend, BACKENDS, "map payloads are packed with numpy")


def flat(msg: MapMessage, what: str, shape: tuple[int, int] | None) -> tuple[np.ndarray, np.ndarray]:
    """``msg``'s theta (float32 [P * F]) and counters (int32 [P * F]) as numpy views; ValueError if unusable."""
    theta, counters = msg.theta.detach().cpu(), msg.counters.detach().cpu()
    if theta.dtype != torch.float32 or counters.dtype != torch.int32:
        raise ValueError(f"{what}: theta must be float32 and counters int32, got {theta.dtype}, {counters.dtype}")
    if theta.dim() != 2 or theta.shape != counters.shape or (shape and tuple(theta.shape) != shape):
        raise ValueError(f"{what}: theta {list(theta.shape)} / counters {list(counters.shape)} must both be {shape}")
    t, c = theta.contiguous().numpy().reshape(-1), counters.contiguous().numpy().reshape(-1)
    if t.size >= 2**32:
        raise ValueError(f"{what}: {t.size} parameters; the wire format indexes at most 2**32 - 1")
    return t, c


def read_only(a: np.ndarray) -> np.ndarray:
    """A view of ``a`` that cannot be written through (the initial map, replicas and the coded map we lend out)."""
    v = a.view()
    v.flags.writeable = False
    return v


def fingerprint(theta: np.ndarray, counters: np.ndarray, shape: tuple[int, int]) -> bytes:
    """16-byte BLAKE2b of the initial map, so agents built from different seeds or grids notice."""
    h = hashlib.blake2b(digest_size=16)
    h.update(np.asarray(shape, "<i8").tobytes())
    h.update(theta.astype("<f4", copy=False).tobytes())
    h.update(counters.astype("<i4", copy=False).tobytes())
    return h.digest()


class EntryCoding:
    """How an entry is coded: its value as a 32-bit code and its counter as an int32 code.

    ``value_codes``/``counter_codes`` quantise a whole map once per version; ``values``/``counts`` turn codes back
    into what a receiver holds (both ends apply exactly these functions, so replicas are bit for bit what the
    sender computed). Codes are compared to find what a peer is owed: equal codes, equal entries."""

    def __init__(self, values: str, counters: str, step: float, counter_step: int, theta0: np.ndarray):
        self.coding, self.counter_coding = values, counters  # VALUE_DTYPES, COUNTER_CODINGS keys
        self.step = np.float32(step) if values == "lat" else None
        self.cstep = int(counter_step) if counters == "lat" else 1
        self.t0 = theta0

    @classmethod
    def from_config(cls, quantize: str, lattice_step: float, counter_step: int, theta0: np.ndarray) -> EntryCoding:
        """The coding a sender of CodecConfig ``quantize`` writes (lattice: counters on their lattice too)."""
        lattice = quantize == "lattice" and counter_step > 1
        return cls(CODINGS[quantize], "lat" if lattice else "i32z", lattice_step, counter_step, theta0)

    @classmethod
    def from_body(cls, body: dict, theta0: np.ndarray) -> EntryCoding:
        """The coding a (checked) map body declares."""
        return cls(body["values"], body["counters"], body.get("step", 1.0), body.get("counter_step", 1), theta0)

    def code(self, theta: np.ndarray, counters: np.ndarray, backend: str = "auto") -> tuple[np.ndarray, ...]:
        """A whole map version, theta float32 [P * F] and counters int32 [P * F], as (value codes uint32, counter
        codes int32, the theta receivers rebuild float32): ``value_codes``, ``counter_codes`` and ``values`` in
        one pass of the kernel for the lattice coding (``backend``: BACKENDS). ValueError as ``value_codes``."""
        kernel = entries_kernel(backend) if self.coding == "lat" else None
        if kernel is None:
            codes = self.value_codes(theta)
            return codes, self.counter_codes(counters), self.values(codes)
        codes, theta_q, ccodes = (
            np.empty(theta.size, np.int32),
            np.empty(theta.size, np.float32),
            np.empty(theta.size, np.int32),
        )
        inverse = float(np.float32(1.0 / float(self.step)))  # the numpy path's float32 factor
        failed = kernel.code_version(
            theta, self.t0, float(self.step), inverse, MAX_LATTICE_CODE, counters, self.cstep, codes, theta_q, ccodes
        )
        if failed:
            raise ValueError(_NOT_FINITE if failed == 1 else _BEYOND_LATTICE)
        return codes.view(np.uint32), ccodes, theta_q

    def value_codes(self, theta: np.ndarray, idx: np.ndarray | None = None) -> np.ndarray:
        """uint32 [K] codes of ``theta`` (at ``idx`` of the map; None: all). ValueError for NaN/Inf or a value the
        coding cannot hold (beyond 2^21 lattice steps, or a float16 overflow)."""
        t0 = self.t0 if idx is None else self.t0[idx]
        if not np.isfinite(theta).all():
            raise ValueError(_NOT_FINITE)
        if self.coding == "f32":
            return theta.astype(np.float32, copy=True).view(np.uint32)
        if self.coding == "f16d":
            with np.errstate(over="ignore"):
                h = (theta - t0).astype(np.float16)
            if not np.isfinite(h).all():
                raise ValueError("theta - theta0 overflows float16; use quantize = 'none' or 'lattice'")
            return h.view(np.uint16).astype(np.uint32)
        codes = lattice_codes(t0, theta, self.step)
        if codes is None:
            raise ValueError(_BEYOND_LATTICE)
        return codes.view(np.uint32)

    def counter_codes(self, counters: np.ndarray) -> np.ndarray:
        """int32 [K] counter codes (the counters, or their counter-lattice codes)."""
        if self.cstep == 1:
            return counters.astype(np.int32, copy=True)
        return counter_codes(counters, self.cstep)

    def values(self, codes: np.ndarray, idx: np.ndarray | None = None, backend: str = "numpy") -> np.ndarray:
        """float32 [K] theta a receiver holds for uint32 ``codes`` (at ``idx``, int64; None: all); ``backend``:
        BACKENDS (the lattice at ``idx`` in one pass of the kernel)."""
        kernel = entries_kernel(backend) if self.coding == "lat" and idx is not None else None
        if kernel is not None:
            out = np.empty(codes.size, np.float32)
            kernel.lattice_at(codes, np.asarray(idx, np.int64), self.t0, float(self.step), out)
            return out
        t0 = self.t0 if idx is None else self.t0[idx]
        if self.coding == "f32":
            return codes.view(np.float32).copy()
        if self.coding == "f16d":
            return dequantize_fp16(t0, codes.astype(np.uint16).view(np.float16))
        return lattice_values(t0, codes.view(np.int32), self.step)

    def counts(self, ccodes: np.ndarray) -> np.ndarray:
        """int32 [K] counters for counter codes."""
        return ccodes.astype(np.int32, copy=True) if self.cstep == 1 else counter_values(ccodes, self.cstep)

    def body_fields(self) -> dict:
        """The coding's fields of a map body (docs/wire-format.md)."""
        out: dict = {"values": self.coding, "counters": self.counter_coding}
        if self.coding == "lat":
            out["step"] = float(self.step)
        if self.counter_coding == "lat":
            out["counter_step"] = self.cstep
        return out


def rows_of(
    idx: np.ndarray, features: int, weights: np.ndarray | None = None, backend: str = "auto"
) -> tuple[np.ndarray, np.ndarray | None]:
    """The rows (int64 [R], sorted, unique) holding the entries ``idx`` (sorted flat indices of a [P, F] map) and,
    with ``weights`` (float32 [K]), each row's sum of its entries' weights (float32 [R], added in index order;
    else None). ``backend``: BACKENDS."""
    idx = np.asarray(idx, np.int64)
    kernel = entries_kernel(backend)
    if kernel is not None:
        rows, sums = np.empty(idx.size, np.int64), np.empty(0 if weights is None else idx.size, np.float32)
        w = np.empty(0, np.float32) if weights is None else np.ascontiguousarray(weights, np.float32)
        n = kernel.rows_of(idx, features, w, rows, sums)
        return rows[:n], None if weights is None else sums[:n]
    rows = idx // features
    if features == 1:
        return rows, weights
    starts = np.flatnonzero(np.diff(rows, prepend=-1))
    if weights is None:
        return rows[starts], None
    w = np.asarray(weights, np.float32)
    sums, ends = w[starts], np.append(starts[1:], idx.size)
    for j in range(1, features):  # in index order, as the kernel adds them
        more = np.flatnonzero(starts + j < ends)
        sums[more] += w[starts[more] + j]
    return rows[starts], sums


def entries_of(rows: np.ndarray, features: int) -> np.ndarray:
    """Every entry of ``rows`` (sorted): int64 [R * F], sorted."""
    rows = np.asarray(rows, np.int64)
    return rows if features == 1 else (rows[:, None] * features + np.arange(features)).reshape(-1)


def gather_rows(
    rows: np.ndarray, features: int, vcodes: np.ndarray, ccodes: np.ndarray, backend: str = "auto"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The entries of ``rows`` (sorted int64 [R], within the map) as (idx uint32 [R * F], their value codes uint32,
    their counter codes int32) from a whole map's codes ([P * F] each)."""
    kernel = entries_kernel(backend)
    if kernel is not None:
        k = rows.size * features
        out = np.empty(k, np.uint32), np.empty(k, np.uint32), np.empty(k, np.int32)
        kernel.gather_rows(np.asarray(rows, np.int64), features, vcodes, ccodes, *out)
        return out
    idx = entries_of(rows, features)
    return idx.astype(np.uint32), vcodes[idx], ccodes[idx]


def section_items(rows: int, features: int) -> tuple[int, int, int, int]:
    """Items of each of the four sections (SECTIONS) of a payload of ``rows`` whole rows of ``features``."""
    return rows, rows * features, rows, rows * (features - 1)


def widest(coding: str) -> tuple[int, int, int, int]:
    """The largest width each section may have in ``coding`` (float16 bits fit 16)."""
    return 32, 8 * _value_bytes(coding), 32, 32


def pack(
    rows: np.ndarray, vcodes: np.ndarray, ccodes: np.ndarray, coding: str, features: int, backend: str = "auto"
) -> tuple[list[int], list[np.ndarray]]:
    """R whole rows (sorted row indices [R]; their entries' value and counter codes [R * F], entry order) as the
    payload's four sections: their widths (arrays.WIDTHS, the smallest that holds each) and bytes (uint8 each,
    ``width_bytes``). ``backend``: BACKENDS; both write the same bytes."""
    rows = rows.astype(np.uint32, copy=False)  # < 2**32 (``flat``); uint32 halves the passes' memory traffic
    k = rows.size * features
    if vcodes.size != k or ccodes.size != k:
        raise ValueError(f"{rows.size} rows of {features} need {k} codes, got {vcodes.size} and {ccodes.size}")
    kernel = sections_kernel(backend)
    if kernel is not None:
        values, counts = vcodes.astype(np.uint32, copy=False), ccodes.astype(np.int32, copy=False)
        zig = coding == "lat"
        widths = list(kernel.widths(rows, values, counts, features, zig))
        out = [np.empty(width_bytes(n, w), np.uint8) for n, w in zip(section_items(rows.size, features), widths)]
        kernel.pack(rows, values, counts, features, zig, widths, *out)
        return widths, out
    gaps = np.diff(rows, prepend=np.uint32(0xFFFFFFFF))  # all >= 1 (the first one wraps: rows[0] + 1)
    values = zigzag_encode(vcodes.view(np.int32)) if coding == "lat" else vcodes.astype(np.uint32)
    u = ccodes.astype(np.int32).reshape(rows.size, features)
    with np.errstate(over="ignore"):
        rest = (u[:, 1:] - u[:, :1]).reshape(-1)  # int32, wrapping
    items = [gaps, values, zigzag_encode(u[:, 0]), zigzag_encode(rest)]
    widths = [item_width(a) for a in items]
    return widths, [items_encode(a, w) for a, w in zip(items, widths)]


def unpack(
    sections: list[np.ndarray],
    widths: list[int],
    r: int,
    coding: str,
    features: int,
    n_rows: int,
    backend: str = "auto",
) -> tuple[np.ndarray, ...]:
    """Inverse of :func:`pack`, checked (rows of a map of ``n_rows``; ``sections`` of the sizes ``widths`` give):
    the entries of the R rows (idx int64 [R * F]), their value codes (uint32 [R * F]) and counter codes (int32
    [R * F])."""
    k = r * features
    kernel = sections_kernel(backend)
    if kernel is not None:
        out = np.empty(k, np.int64), np.empty(k, np.uint32), np.empty(k, np.int32)
        failed = kernel.unpack(*sections, list(widths), features, coding == "lat", n_rows, MAX_LATTICE_CODE, *out)
        if failed == 1:
            raise _zero_gap()
        if failed == 2:
            raise _beyond_map(int(out[0][-1]) // features, n_rows)
        if failed == 3:
            raise _beyond_lattice_code()
        return out
    gaps, values, heads, res = (
        items_decode(s, w, n) for s, w, n in zip(sections, widths, section_items(r, features), strict=True)
    )
    if r and int(gaps.min()) == 0:
        raise _zero_gap()
    rows = np.cumsum(gaps, dtype=np.int64) - 1
    if r and int(rows[-1]) >= n_rows:
        raise _beyond_map(int(rows[-1]), n_rows)
    u = np.empty((r, features), np.int32)
    u[:, 0] = zigzag_decode(heads)
    with np.errstate(over="ignore"):
        u[:, 1:] = zigzag_decode(res).reshape(r, features - 1) + u[:, :1]  # int32, wrapping
    idx, ccodes = entries_of(rows, features), u.reshape(-1)
    if coding == "lat":
        codes = zigzag_decode(values)
        if k and int(np.abs(codes.astype(np.int64)).max()) > MAX_LATTICE_CODE:
            raise _beyond_lattice_code()
        return idx, codes.view(np.uint32), ccodes
    return idx, values, ccodes


def _zero_gap() -> Rejected:  # unpack's checks, in the order both backends apply them
    return Rejected("index_order", "a row gap of 0: rows must be strictly increasing")


def _beyond_map(last: int, n_rows: int) -> Rejected:
    return Rejected("index_range", f"row {last} of a map of {n_rows} rows")


def _beyond_lattice_code() -> Rejected:
    return Rejected("bad_payload", f"a lattice code beyond +-{MAX_LATTICE_CODE}")


def _value_bytes(coding: str) -> int:
    return np.dtype(VALUE_DTYPES[coding]).itemsize


def payload_bytes(widths: list[int], features: int, rows: int) -> int:
    """Decompressed bytes of a payload of ``rows`` whole rows of ``features`` entries in sections of ``widths``."""
    return sum(width_bytes(n, w) for n, w in zip(section_items(rows, features), widths, strict=True))


class MapEnd:
    """What both ends of map messages share: the codec, the common initial map (version 0), the entry coding."""

    def __init__(self, codec: Codec, initial: MapMessage, backend: str = "auto"):
        if initial.version != 0:
            raise ValueError(f"the initial map must be version 0, got {initial.version}")
        entries_kernel(backend)  # a bad name fails here
        sections_kernel(backend)
        self._codec, self._backend = codec, backend  # backend: BACKENDS, of every whole-map or whole-message pass
        self._shape: tuple[int, int] = tuple(initial.theta.shape)  # type: ignore[assignment]
        t0, c0 = flat(initial, "initial map", None)
        self._t0, self._c0 = read_only(t0), read_only(c0)  # [P * F], views of ``initial``'s (one copy per agent)
        self._init = fingerprint(self._t0, self._c0, self._shape)
        self._zstd = Zstd(codec.cfg.zstd_level)
        cfg = codec.cfg
        self._coding = EntryCoding.from_config(cfg.quantize, cfg.lattice_step, cfg.counter_step, self._t0)

    @property
    def size(self) -> int:
        """Entries of the map (P * F)."""
        return self._t0.size

    @property
    def features(self) -> int:
        """Entries per row of the map (F): a message lists whole rows."""
        return self._shape[1]
