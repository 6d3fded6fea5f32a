"""The compiled map kernels (transport/codec/sections_cpu.cpp, entries_cpu.cpp) against numpy, bit for bit.

The numpy path is the reference (tests/test_map_codec.py checks the codec's bytes against docs/wire-format.md);
here both backends pack the same entries and must write the same bytes, read them back to the same arrays and
refuse the same malformed payloads with the same reason, and code a map version to the same lattice codes.
"""

from __future__ import annotations

import os
import shutil

import numpy as np
import pytest
import torch
from codec_cases import KEY, initial, message, rejected, theta0_of

from transport.codec import Codec, CodecConfig, MapReceiver, MapSender, Screened
from transport.codec.arrays import item_width
from transport.codec.config import MAX_LATTICE_CODE
from transport.codec.maps import (
    EntryCoding,
    entries_of,
    gather_rows,
    load_cpu_kernel,
    load_sections_kernel,
    pack,
    payload_bytes,
    rows_of,
    unpack,
)

pytestmark = pytest.mark.skipif(shutil.which(os.environ.get("CXX", "c++")) is None, reason="no C++ compiler")
CODINGS = ("lat", "f16d", "f32")


def entries(rng: np.random.Generator, n_rows: int, r: int, features: int, coding: str) -> tuple[np.ndarray, ...]:
    """r sorted unique rows of a map of ``n_rows``, value codes of ``coding`` for their entries and counter codes
    that span the int32 range (row residuals wrap)."""
    rows = np.sort(rng.choice(n_rows, r, replace=False)).astype(np.int64)
    k = r * features
    if coding == "lat":
        values = rng.integers(-MAX_LATTICE_CODE, MAX_LATTICE_CODE + 1, k).astype(np.int32).view(np.uint32)
    elif coding == "f16d":
        values = rng.integers(0, 2**16, k).astype(np.uint32)
    else:
        values = rng.integers(0, 2**32, k, dtype=np.uint64).astype(np.uint32)
    counts = rng.integers(-(2**31), 2**31, k, dtype=np.int64).astype(np.int32)
    return rows, values, counts


def items(rows, values, counts, features, coding) -> list[np.ndarray]:
    """The four sections' items as docs/wire-format.md defines them (uint32 each)."""
    gaps = np.diff(rows.astype(np.int64), prepend=-1).astype(np.uint32)
    u = counts.astype(np.int64).reshape(rows.size, features)
    zig = lambda a: ((a << 1) ^ (a >> 63)).astype(np.uint32)  # noqa: E731 (int64 in int32 range -> zigzag)
    wrap = lambda a: (a + 2**31) % 2**32 - 2**31  # noqa: E731
    values = zig(values.view(np.int32).astype(np.int64)) if coding == "lat" else values
    return [gaps, values, zig(u[:, 0]), zig(wrap(u[:, 1:] - u[:, :1]).reshape(-1))]


@pytest.mark.parametrize("small", [False, True])
@pytest.mark.parametrize("coding", CODINGS)
@pytest.mark.parametrize("features", [1, 2, 3, 4, 7])
def test_both_backends_write_and_read_the_same_bytes(coding, features, small):
    """``small``: codes of a few bits, so the sections take every width (packed items and byte planes)."""
    rng = np.random.default_rng(features)
    for n_rows in (1, 5, 300, 20_000):  # blocks of 256: short, one, several with a partial last block
        for r in {0, 1, n_rows // 3, n_rows}:  # none, one, sparse, every row
            rows, values, counts = entries(rng, n_rows, r, features, coding)
            if small:
                bits = int(rng.integers(0, 9))
                values, counts = values >> np.uint32(32 - bits) if bits else values * 0, counts >> (31 - bits)
            widths, sections = pack(rows, values, counts, coding, features, backend="numpy")
            assert sum(s.size for s in sections) == payload_bytes(widths, features, r)
            assert widths == [item_width(a) for a in items(rows, values, counts, features, coding)]
            same_widths, same = pack(rows, values, counts, coding, features, backend="cpp")
            assert same_widths == widths and all(np.array_equal(a, b) for a, b in zip(same, sections, strict=True))
            for backend in ("numpy", "cpp"):
                got = unpack(sections, widths, r, coding, features, n_rows, backend=backend)
                assert [a.dtype for a in got] == [np.int64, np.uint32, np.int32]
                want = (entries_of(rows, features), values, counts)
                assert all(np.array_equal(a, b) for a, b in zip(got, want, strict=True))


def test_the_largest_gap_and_the_last_row_of_a_2_pow_32_map():
    rows = np.array([0, 2**31 - 1], np.int64)  # F = 2: the last row of a map of 2**32 - 2 entries
    values, counts = np.array([1, 2, 3, 4], np.uint32), np.array([2**31 - 1, -(2**31), 5, -6], np.int32)
    widths, sections = pack(rows, values, counts, "f32", 2, backend="numpy")
    assert widths == [32, 4, 32, 8]  # residuals -(2**31) - (2**31 - 1) = 1 (wrapping) and -11
    assert all(np.array_equal(a, b) for a, b in zip(pack(rows, values, counts, "f32", 2, backend="cpp")[1], sections))
    got = unpack(sections, widths, 2, "f32", 2, 2**31, backend="cpp")
    want = (entries_of(rows, 2), values, counts)
    assert all(np.array_equal(a, b) for a, b in zip(got, want, strict=True))


@pytest.mark.parametrize("features", [1, 2, 3, 4, 7])
def test_both_backends_find_the_same_rows_sums_and_gathered_entries(features):
    rng = np.random.default_rng(10 + features)
    n_rows = 3000
    size = n_rows * features
    vcodes = rng.integers(0, 2**32, size, dtype=np.uint64).astype(np.uint32)
    ccodes = rng.integers(-(2**31), 2**31, size, dtype=np.int64).astype(np.int32)
    for k in (0, 1, 700, size):
        idx = np.sort(rng.choice(size, k, replace=False)).astype(np.int64)
        weights = rng.random(k).astype(np.float32)
        got = {b: (rows_of(idx, features, None, b), rows_of(idx, features, weights, b)) for b in ("numpy", "cpp")}
        (rows, none), (same, sums) = got["numpy"]
        assert none is None and np.array_equal(rows, same) and np.array_equal(rows, np.unique(idx // features))
        assert got["cpp"][0][1] is None and np.array_equal(got["cpp"][0][0], rows)
        assert np.array_equal(got["cpp"][1][0], rows) and np.array_equal(got["cpp"][1][1], sums)  # bit for bit
        assert np.allclose(sums, [weights[idx // features == r].sum() for r in rows[:50]] + list(sums[50:]))
        gathered = {b: gather_rows(rows, features, vcodes, ccodes, b) for b in ("numpy", "cpp")}
        want = entries_of(rows, features)
        for b, (i, v, c) in gathered.items():
            assert i.dtype == np.uint32 and np.array_equal(i, want), b
            assert np.array_equal(v, vcodes[want]) and np.array_equal(c, ccodes[want]), b
    with pytest.raises(IndexError):
        gather_rows(np.array([n_rows]), features, vcodes, ccodes, "cpp")


def forged(gaps, values, heads, residuals) -> tuple[list[np.ndarray], list[int]]:
    """A lattice payload written section by section as 32-bit byte planes (uint32 items each)."""
    planes = [
        np.asarray(a, "<u4").view(np.uint8).reshape(len(a), 4).T.ravel() for a in (gaps, values, heads, residuals)
    ]
    return planes, [32] * 4


@pytest.mark.parametrize(
    ("gaps", "values", "reason"),
    [
        ([1, 0, 1], [0] * 6, "index_order"),  # a gap of 0: a row listed twice
        ([1, 1, 200], [0] * 6, "index_range"),  # row 201 of a map of 128 rows
        ([1, 0, 200], [0] * 6, "index_order"),  # both: the order check comes first, as in the numpy path
        ([1, 1, 1], [0, 0, 2 * MAX_LATTICE_CODE + 1, 0, 0, 0], "bad_payload"),  # zigzag of -(MAX + 1)
        ([1, 1, 1], [0, 0, 0, 2 * MAX_LATTICE_CODE + 2, 0, 0], "bad_payload"),  # zigzag of MAX + 1
        ([1, 1, 300], [0, 2**32 - 1, 0, 0, 0, 0], "index_range"),  # range before the lattice check
    ],
)
def test_both_backends_refuse_a_malformed_payload_for_the_same_reason(gaps, values, reason):
    sections, widths = forged(gaps, values, [0] * 3, [0] * 3)  # three rows of two entries
    for backend in ("numpy", "cpp"):
        rejected(reason, unpack, sections, widths, 3, "lat", 2, 128, backend=backend)


def test_the_largest_lattice_codes_are_accepted_by_both_backends():
    sections, widths = forged([1], [2 * MAX_LATTICE_CODE, 2 * MAX_LATTICE_CODE - 1], [0], [0])  # +MAX, -MAX
    for backend in ("numpy", "cpp"):
        codes = unpack(sections, widths, 1, "lat", 2, 128, backend=backend)[1].view(np.int32)
        assert codes.tolist() == [MAX_LATTICE_CODE, -MAX_LATTICE_CODE]


def test_the_kernel_is_built_once_and_a_wrong_buffer_is_a_clear_error():
    kernel = load_sections_kernel()
    assert load_sections_kernel() is kernel and load_cpu_kernel() is load_cpu_kernel()
    rows, values, counts = np.arange(2, dtype=np.uint32), np.zeros(4, np.uint32), np.zeros(4, np.int32)
    with pytest.raises(ValueError, match="wrong length"):
        kernel.pack(rows, values, counts, 2, True, [2, 0, 0, 0], np.empty(5, np.uint8), *[np.empty(0, np.uint8)] * 3)
    with pytest.raises(ValueError, match="width"):
        kernel.pack(rows, values, counts, 2, True, [3, 0, 0, 0], *[np.empty(0, np.uint8)] * 4)
    with pytest.raises(ValueError, match="codes"):
        pack(rows, values[:3], counts, "lat", 2)  # a row short of its entries
    with pytest.raises(ValueError, match="backend"):
        pack(rows, values, counts, "lat", 2, backend="fortran")


@pytest.mark.parametrize("counter_step", [1, 3, 32, 2**20])
def test_both_backends_code_a_version_to_the_same_bits(counter_step):
    rng = np.random.default_rng(counter_step)
    n, step = 50_000, np.float32(0.2)
    theta0 = rng.uniform(-1e-4, 1e-4, n).astype(np.float32)
    theta0[:3] = -0.0  # code 0 keeps theta0's bits (here -0.0, which theta0 + 0.0 would not)
    theta = theta0 + rng.normal(0, [1e-3, 1.0, 3e4][counter_step % 3], n).astype(np.float32)
    theta[3:8] = theta0[3:8] + step * np.float32([0.5, 1.5, -0.5, -2.5, 4.5])  # half-way: rounds to even
    theta[8:10] = theta0[8:10] + step * np.float32(MAX_LATTICE_CODE)  # the largest code (or one short)
    counters = rng.integers(-(2**31), 2**31, n, dtype=np.int64).astype(np.int32)
    counters[:4] = [2**31 - 1, -(2**31), 0, -1]
    coding = EntryCoding("lat", "lat" if counter_step > 1 else "i32z", float(step), counter_step, theta0)
    numpy_out, cpp_out = coding.code(theta, counters, "numpy"), coding.code(theta, counters, "cpp")
    for a, b in zip(numpy_out, cpp_out, strict=True):
        assert a.dtype == b.dtype and np.array_equal(a.view(np.uint32), b.view(np.uint32))


def test_both_backends_give_a_receiver_the_same_values_of_lattice_codes():
    rng = np.random.default_rng(4)
    n, step = 30_000, np.float32(0.2)
    theta0 = rng.uniform(-1e-4, 1e-4, n).astype(np.float32)
    theta0[:3] = -0.0  # code 0 keeps theta0's bits
    idx = np.sort(rng.choice(n, n // 2, replace=False)).astype(np.int64)
    codes = rng.integers(-MAX_LATTICE_CODE, MAX_LATTICE_CODE + 1, idx.size).astype(np.int32)
    codes[rng.random(idx.size) < 0.5] = 0
    coding = EntryCoding("lat", "lat", float(step), 32, theta0)
    got = [coding.values(codes.view(np.uint32), idx, b) for b in ("numpy", "cpp")]
    assert got[0].dtype == got[1].dtype == np.float32 and np.array_equal(got[0].view(np.uint32), got[1].view(np.uint32))
    with pytest.raises(IndexError):
        coding.values(codes[:1].view(np.uint32), np.array([n]), "cpp")


def test_both_backends_refuse_a_version_off_the_lattice_or_not_finite():
    theta0 = np.zeros(600, np.float32)
    coding = EntryCoding("lat", "lat", 0.2, 32, theta0)
    counters = np.zeros(600, np.int32)
    beyond, nan = np.zeros(600, np.float32), np.zeros(600, np.float32)
    beyond[300] = 0.2 * (MAX_LATTICE_CODE + 2)
    nan[[10, 300]] = [np.nan, 0.2 * (MAX_LATTICE_CODE + 2)]  # NaN is named even where a code is also too large
    for backend in ("numpy", "cpp"):
        with pytest.raises(ValueError, match="lattice steps"):
            coding.code(beyond, counters, backend)
        with pytest.raises(ValueError, match="NaN or Inf"):
            coding.code(nan, counters, backend)


@pytest.mark.parametrize("quantize", ["lattice", "none"])
def test_senders_and_receivers_of_both_backends_owe_send_and_hold_the_same(quantize):
    """A sender and a receiver per backend take the same versions over a lossy link with a short window of
    unacknowledged messages (forgotten ones are marked by the kernel): same owed entries and distances, same
    entries sent, same replicas."""
    rng = np.random.default_rng(3)
    rows, features = 700, 2
    cfg = CodecConfig(quantize=quantize, pending_versions=2)
    t0 = theta0_of(rows, features)
    ends = {
        b: (MapSender(Codec(cfg, KEY, 1), initial(t0), b), MapReceiver(Codec(cfg, KEY, 2), initial(t0), b))
        for b in ("numpy", "cpp")
    }
    acks = Codec(cfg, KEY, 1)
    theta, counters = t0.reshape(-1).copy(), np.zeros(t0.size, np.int64)
    for v in range(1, 16):
        moved = rng.random(theta.size) < 0.2
        theta[moved] += rng.normal(0, 0.5, moved.sum()).astype(np.float32)
        counters[moved] += rng.integers(1, 100, moved.sum())
        got = {}
        for b, (sender, r) in ends.items():
            sender.advance(message(v, theta, counters, (rows, features)))
            owed = sender.owed(2)
            owed_rows = rows_of(owed.idx, features)[0]
            fast_rows, entries = sender.owed_rows(2)  # one pass, the same rows
            assert np.array_equal(fast_rows, owed_rows) and entries == owed.idx.size
            data = sender.encode(2, owed_rows[: max(1, owed_rows.size // 2)])  # half: the rest stays owed
            if v % 3 == 0:  # delivered (through a screen that passes all: the replica keeps who wrote what)
                r.receive(Codec(cfg, KEY, 2).open(data, sender=1), lambda p: Screened(p.theta, p.counters, True))
                if v % 6 == 0:
                    sender.on_ack(acks.open(r.ack_for(1), sender=2))
            replica = r.replica(1)
            got[b] = (
                owed.idx,
                owed.distance,
                owed.held,
                sender.last_entries,
                None if replica is None else replica.theta,
                None if replica is None else replica.counters,
                r._replicas[1].written if replica is not None else None,
            )
        (idx, dist, was, sent, held, *rest), (idx2, dist2, was2, sent2, held2, *rest2) = got["numpy"], got["cpp"]
        assert all(
            (a is None and b is None) or np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(rest, rest2)
        )
        assert np.array_equal(idx, idx2) and sent == sent2
        assert np.array_equal(dist.view(np.uint32), dist2.view(np.uint32))
        assert np.array_equal(was.view(np.uint32), was2.view(np.uint32))
        assert (held is None and held2 is None) or torch.equal(held, held2)


@pytest.mark.parametrize("features", [1, 2, 3])
def test_the_kernel_marks_and_settles_the_entries_numpy_would(features):
    kernel, rng = load_cpu_kernel(), np.random.default_rng(11)
    n = 30_000 * features
    rows = np.sort(rng.choice(30_000, 20_000, replace=False)).astype(np.int64)
    whole = entries_of(rows, features).astype(np.uint32)  # a message's entries: whole rows
    loose = np.sort(rng.choice(n, 5_001, replace=False)).astype(np.uint32)  # any sorted entries, an odd count
    for idx in (whole, loose, whole[:1], whole[:0]):
        a, b = rng.random(n) < 0.3, rng.random(n) < 0.3
        want_a, want_b = a.copy(), b.copy()
        want_a[idx], want_b[idx] = True, True
        kernel.mark(idx, a, b)
        assert np.array_equal(a, want_a) and np.array_equal(b, want_b)
        for held in (False, True):
            values, counts = rng.integers(0, 2**32, idx.size).astype(np.uint32), rng.integers(-9, 9, idx.size)
            shadow, shadow_c = rng.integers(0, 2**32, n).astype(np.uint32), rng.integers(-9, 9, n).astype(np.int32)
            unsure, settled = rng.random(n) < 0.5, rng.random(n) < 0.5
            want = [x.copy() for x in (shadow, shadow_c, unsure, settled)]
            want[3][idx] = True
            if held:
                want[0][idx], want[1][idx], want[2][idx] = values, counts, False
            kernel.settle(idx, values, counts.astype(np.int32), held, shadow, shadow_c, unsure, settled)
            assert all(np.array_equal(x, w) for x, w in zip((shadow, shadow_c, unsure, settled), want, strict=True))


def test_the_kernel_reads_and_writes_a_replica_at_entries_as_numpy_would():
    kernel, rng = load_cpu_kernel(), np.random.default_rng(12)
    n = 40_000
    for idx in (np.sort(rng.choice(n, 9_001, replace=False)), np.arange(n), np.empty(0, np.int64)):
        idx = idx.astype(np.int64)
        theta, counters = rng.random(n).astype(np.float32), rng.integers(-9, 9, n).astype(np.int32)
        written = rng.integers(0, 2**40, n)
        for kept in (written, np.empty(0, np.int64)):
            out = np.empty(idx.size, np.float32), np.empty(idx.size, np.int32), np.empty(idx.size, np.int64)
            kernel.held_at(idx, theta, counters, kept, *out)
            want_w = written[idx] if kept.size else np.zeros(idx.size, np.int64)
            assert all(np.array_equal(a, b) for a, b in zip(out, (theta[idx], counters[idx], want_w), strict=True))
            t, c = rng.random(idx.size).astype(np.float32), rng.integers(0, 99, idx.size).astype(np.int32)
            want = [a.copy() for a in (theta, counters, kept)]
            want[0][idx], want[1][idx] = t, c
            if kept.size:
                want[2][idx] = 7
            kernel.commit(idx, t, c, 7, theta, counters, kept)
            assert all(np.array_equal(a, b) for a, b in zip((theta, counters, kept), want, strict=True))
    for beyond in (np.array([0, n], np.int64), np.array([-1, 3], np.int64)):
        with pytest.raises(IndexError, match="beyond the replica"):
            kernel.commit(beyond, np.zeros(2, np.float32), np.zeros(2, np.int32), 1, theta, counters, written)
        out = np.empty(2, np.float32), np.empty(2, np.int32), np.empty(2, np.int64)
        with pytest.raises(IndexError, match="beyond the replica"):
            kernel.held_at(beyond, theta, counters, written, *out)
