"""The compiled codec kernels (transport/codec/codec_cpu.cpp) against the numpy reference (kernels.NumpyKernels):
the same arrays bit for bit, the same rejections, and the same message bytes through MapSender / MapReceiver, on
random maps and on the edge cases (empty deltas, every element changed, NaN, codes at and beyond the lattice's
range, ties of the rounding, extreme counters)."""

import hashlib
import hmac
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch
import zstandard

from transport.codec import Codec, CodecConfig, MapReceiver, MapSender, NeedSnapshot, Rejected
from transport.codec.kernels import Delta, NumpyKernels, kernels_for
from transport.codec.quantize import lattice_values
from transport.messages import MapMessage

HAS_CXX = shutil.which(os.environ.get("CXX", "c++")) is not None
REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(240)

KEY = b"team-key-0123456789abcdef-0123456789"
I32 = np.iinfo(np.int32)


@pytest.fixture(scope="module")
def cpp():
    if not HAS_CXX:
        pytest.skip("no C++ compiler")
    k = kernels_for("cpp", 0)
    assert k.name == "cpp"
    return k


REF = NumpyKernels(0)


def same(a, b) -> None:
    """Equal results: arrays of the same dtype and bytes, bytes-like alike, tuples / Deltas field by field."""
    if isinstance(a, Delta) or isinstance(b, Delta):
        assert isinstance(a, Delta) and isinstance(b, Delta)
        for name in ("idx", "old_t", "old_c", "new_t", "new_c", "step_codes"):
            same(getattr(a, name), getattr(b, name))
    elif isinstance(a, tuple):
        assert isinstance(b, tuple) and len(a) == len(b)
        for x, y in zip(a, b):
            same(x, y)
    elif a is None or b is None:
        assert a is None and b is None
    elif isinstance(a, (bytes, bytearray)) or isinstance(b, (bytes, bytearray)):
        assert bytes(memoryview(a)) == bytes(memoryview(b))
    else:
        assert a.dtype == b.dtype and a.shape == b.shape, (a.dtype, b.dtype, a.shape, b.shape)
        assert a.tobytes() == b.tobytes()


def both(fn):
    """fn(kernels) with the reference and the compiled kernels; the results must agree (or both raise the same
    rejection)."""

    def run(k):
        try:
            return "ok", fn(k)
        except Rejected as err:
            return "rejected", err.reason_code

    return run


def agree(cpp, fn):
    (sa, ra), (sb, rb) = both(fn)(REF), both(fn)(cpp)
    assert sa == sb, (sa, ra, sb, rb)
    if sa == "rejected":
        assert ra == rb
    else:
        same(ra, rb)
    return ra


def thetas(rng, n: int, t0: np.ndarray, step: float = 0.2) -> np.ndarray:
    """float32 [n]: a mix of lattice points, ties, near-ties, signed zeros, large and tiny values."""
    kind = rng.integers(0, 6, n)
    code = rng.integers(-2**21, 2**21 + 1, n).astype(np.float64)
    t = np.where(kind == 0, t0 + code.astype(np.float32) * np.float32(step),  # on the lattice
        np.where(kind == 1, t0 + (rng.integers(-50, 50, n) + 0.5) * step,  # ties
        np.where(kind == 2, rng.normal(0, 1, n),
        np.where(kind == 3, rng.choice([0.0, -0.0, 1e-30, -1e-30], n),
        np.where(kind == 4, t0 + rng.normal(0, 1e-3, n), rng.normal(0, 1e5, n))))))
    return t.astype(np.float32)


def counters(rng, n: int) -> np.ndarray:
    c = rng.integers(-1000, 100000, n).astype(np.int32)
    edge = rng.random(n) < 0.05
    c[edge] = rng.choice([I32.min, I32.max, I32.min + 1, I32.max - 1, 0, -1], edge.sum())
    return c


SIZES = [0, 1, 2, 7, 3001]


@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("frac", [0.0, 0.3, 1.0])
def test_changed_and_commit(cpp, n, frac):
    rng = np.random.default_rng(n * 10 + int(frac * 10))
    t0 = rng.uniform(-1e-4, 1e-4, n).astype(np.float32)
    ta, ca = thetas(rng, n, t0), counters(rng, n)
    moved = rng.random(n) < frac
    tb, cb = ta.copy(), ca.copy()
    tb[moved] = thetas(rng, int(moved.sum()), t0[moved])
    cb[moved & (rng.random(n) < 0.5)] += 1
    tb[moved & (rng.random(n) < 0.1)] = -0.0  # -0.0 differs from 0.0 bit for bit
    agree(cpp, lambda k: k.changed(ta, ca, tb, cb))
    for check in (False, True):
        for idx in (None, np.flatnonzero(rng.random(n) < 0.5)):
            new_t, new_c = (tb, cb) if idx is None else (tb[idx], cb[idx])
            reps = {}
            for k in (REF, cpp):
                rep_t, rep_c = ta.copy(), ca.copy()
                reps[k.name] = (k.commit(rep_t, rep_c, idx, new_t, new_c, check_finite=check), rep_t, rep_c)
            same(reps["numpy"], reps["cpp"])
    if n:  # a NaN among the new values: refused with check_finite, nothing changed
        bad = tb.copy()
        bad[rng.integers(0, n)] = np.nan
        for k in (REF, cpp):
            rep_t, rep_c = ta.copy(), ca.copy()
            assert k.commit(rep_t, rep_c, None, bad, cb, check_finite=True) is None
            same(rep_t, ta), same(rep_c, ca)


@pytest.mark.parametrize("n", SIZES)
def test_commit_onto(cpp, n):
    rng = np.random.default_rng(n)
    t0 = rng.uniform(-1e-4, 1e-4, n).astype(np.float32)
    c0 = np.zeros(n, np.int32)
    rep_t, rep_c = thetas(rng, n, t0), counters(rng, n)
    keep = rng.random(n) < 0.3  # the replica equals the base there
    rep_t[keep], rep_c[keep] = t0[keep], c0[keep]
    for frac in (0.0, 0.5, 1.0):
        idx = np.flatnonzero(rng.random(n) < frac)
        new_t, new_c = thetas(rng, idx.size, t0[idx]), counters(rng, idx.size)
        new_t[: idx.size // 3] = rep_t[idx[: idx.size // 3]]  # some listed elements do not move
        new_c[: idx.size // 3] = rep_c[idx[: idx.size // 3]]
        out = {}
        for k in (REF, cpp):
            a, b = rep_t.copy(), rep_c.copy()
            out[k.name] = (k.commit_onto(a, b, t0, c0, idx, new_t, new_c), a, b)
        same(out["numpy"], out["cpp"])


def zigzag(d: np.ndarray) -> np.ndarray:
    d = d.astype(np.int32)
    return ((d << 1) ^ (d >> 31)).view(np.uint32)


@pytest.mark.parametrize("counter_step", [1, 2, 3, 32, 1000, 2**20])
@pytest.mark.parametrize("step", [0.2, 0.25, 2.0**-60, 1.0])
def test_advance_lattice(cpp, counter_step, step):
    rng = np.random.default_rng(counter_step)
    n = 2000
    step = np.float32(step)
    t0 = rng.uniform(-1e-4, 1e-4, n).astype(np.float32)
    cur_codes = rng.integers(-2**20, 2**20, n).astype(np.int32)
    cur_t, cur_c = lattice_values(t0, cur_codes, step), counters(rng, n)
    codes = cur_codes + rng.integers(-3, 4, n).astype(np.int32)  # some stay
    frac = rng.choice([0.0, 0.5, -0.5, 0.3, -0.49], n) * float(step)  # on the lattice, ties, in between
    t = (lattice_values(t0, codes, step) + frac).astype(np.float32)
    c = np.where(rng.random(n) < 0.3, cur_c, counters(rng, n)).astype(np.int32)
    nan = np.where(rng.random(n) < 0.001, np.float32(np.nan), t).astype(np.float32)
    nan[-1] = np.nan
    big = t.copy()
    big[n // 2] = 1e30  # a code beyond 2^21: this version cannot go on the lattice
    for theta in (t, nan, big):
        for codes_too in (True, False):
            out = {}
            for k in (REF, cpp):
                a, b, cc = cur_t.copy(), cur_c.copy(), cur_codes.copy()
                out[k.name] = (k.advance_lattice(a, b, cc, theta, c, t0, step, counter_step, step_codes=codes_too),
                               a, b, cc)
            same(out["numpy"], out["cpp"])
            if out["cpp"][0] is None:  # refused: nothing changed
                same(out["cpp"][1], cur_t), same(out["cpp"][3], cur_codes)
    assert out["cpp"][0] is None  # (`big`, and `nan` above, are refused)


def float16_edges() -> np.ndarray:
    """float32 values around every rounding boundary of float16: subnormals, ties, the largest values, overflow."""
    h = np.arange(0, 0x7C00, dtype=np.uint16)  # every finite non-negative half
    lo = h.view(np.float16).astype(np.float32)
    hi = np.append(h[1:], np.uint16(0x7C00)).view(np.float16).astype(np.float32)
    mid = ((lo.astype(np.float64) + hi) / 2).astype(np.float32)  # ties (exact in float32)
    near = np.concatenate([np.nextafter(mid, np.float32(0)), np.nextafter(mid, np.float32(np.inf))])
    pos = np.concatenate([lo, mid, near, np.float32([1e-30, 2.0**-25, 65519.0, 65504.0])])
    return np.concatenate([pos, -pos]).astype(np.float32)


def test_advance_fp16(cpp):
    rng = np.random.default_rng(8)
    d = float16_edges()
    n = d.size
    t0 = np.where(rng.random(n) < 0.5, 0.0, rng.uniform(-1e-4, 1e-4, n)).astype(np.float32)
    t = (t0 + d).astype(np.float32)
    tin = np.where(rng.random(n) < 0.3, t, thetas(rng, n, t0)).astype(np.float32)  # some inputs stay
    c = counters(rng, n)
    cur_c = np.where(rng.random(n) < 0.5, c, counters(rng, n)).astype(np.int32)
    cur_h = rng.normal(0, 1, n).astype(np.float16)
    cur_t = dequantize(t0, cur_h)
    for theta in (np.clip(t, -65000, 65000).astype(np.float32), t):  # t itself holds values that overflow
        out = {}
        for k in (REF, cpp):
            a, b, hh, ti = cur_t.copy(), cur_c.copy(), cur_h.copy(), tin.copy()
            out[k.name] = (k.advance_fp16(a, b, hh, ti, theta, c, t0), a, b, hh, ti)
        same(out["numpy"], out["cpp"])
    assert out["cpp"][0] is None and out["cpp"][4].tobytes() == tin.tobytes()  # overflow: refused, untouched


def dequantize(t0: np.ndarray, h: np.ndarray) -> np.ndarray:
    return np.where(h == 0, t0, t0 + h.astype(np.float32)).astype(np.float32)


VALUE_CASES = ["f32", "f16", "zigzag", "zigzag_diff"]


def values_for(rng, case: str, n: int) -> dict:
    if case == "f32":
        return dict(values=thetas(rng, n, np.zeros(n, np.float32)))
    if case == "f16":
        return dict(values=rng.normal(0, 10, n).astype(np.float16))
    codes = rng.integers(-2**21, 2**21 + 1, n).astype(np.int32)
    if case == "zigzag":
        return dict(values=codes, zigzag_values=True)
    return dict(values=codes, values_base=rng.integers(-2**21, 2**21 + 1, n).astype(np.int32), zigzag_values=True)


@pytest.mark.parametrize("features", [1, 2, 3, 4])
@pytest.mark.parametrize("case", VALUE_CASES)
def test_pack_and_unpack(cpp, features, case):
    rng = np.random.default_rng(features * 7 + VALUE_CASES.index(case))
    n = 2500 * features
    for frac in (0.0, 1 / n, 0.05, 0.6, 1.0):
        idx = np.flatnonzero(rng.random(n) < frac)
        if frac == 1 / n:
            idx = np.array([n - 1], np.int64)
        full = values_for(rng, case, n)
        c_new, c_base = counters(rng, n), counters(rng, n)
        rows_same = rng.random(n) < 0.5  # rows whose features move together, as on real maps
        c_new[rows_same] = c_base[rows_same] + 3
        for gather in (False, True):
            if gather:
                args = dict(full, c_new=c_new, c_base=c_base, gather=True)
            else:
                args = {key: v[idx] if isinstance(v, np.ndarray) else v for key, v in full.items()}
                args.update(c_new=c_new[idx], c_base=c_base[idx])
            for counter_step in (1, 3, 32):
                for rows in (True, False):
                    raw = agree(cpp, lambda k: k.pack(idx, **args, features=features, counter_step=counter_step,
                                                      rows=rows))
                    if not gather:  # only the elements at some positions
                        pos = np.flatnonzero(rng.random(idx.size) < 0.5)
                        agree(cpp, lambda k: k.pack(idx, **args, features=features, counter_step=counter_step,
                                                    rows=rows, positions=pos))
                    buf = np.frombuffer(bytes(memoryview(raw)), np.uint8)
                    dtype = "<f2" if case == "f16" else "<f4" if case == "f32" else "<u4"
                    got = agree(cpp, lambda k: k.unpack(buf, idx.size, dtype, features=features, rows=rows, size=n))
                    same(got[0], idx)


def test_unpack_refuses_bad_indices_alike(cpp):
    rng = np.random.default_rng(3)
    idx = np.sort(rng.choice(1000, 50, replace=False)).astype(np.int64)
    vals, c = rng.normal(size=50).astype(np.float32), counters(rng, 50)
    raw = np.frombuffer(REF.pack(idx, vals, c, c * 0, features=2), np.uint8).copy()
    zero_gap = raw.copy()
    zero_gap[[7, 50 + 7, 100 + 7, 150 + 7]] = 0  # gap 7 = 0
    for buf, reason in ((zero_gap, "index_order"), (raw, "index_range")):
        assert agree(cpp, lambda k: k.unpack(buf, 50, "<f4", features=2, size=int(idx[-1]))) == reason
    assert agree(cpp, lambda k: k.unpack(raw, 50, "<f4", features=2, size=int(idx[-1]) + 1))[0].size == 50


@pytest.mark.parametrize("counter_step", [None, 1, 32, 3])
@pytest.mark.parametrize("lattice", [True, False])
def test_reconstruct(cpp, lattice, counter_step):
    rng = np.random.default_rng(11 + (counter_step or 0))
    n, step = 3000, np.float32(0.2)
    t0 = rng.uniform(-1e-4, 1e-4, n).astype(np.float32)
    base_t, base_c = thetas(rng, n, t0), counters(rng, n)
    idx = np.flatnonzero(rng.random(n) < 0.4)
    if lattice:
        coded = zigzag(rng.integers(-1000, 1000, idx.size))
    else:
        coded = thetas(rng, idx.size, t0[idx])
    d = rng.integers(-100, 100, idx.size).astype(np.int32)
    s = step if lattice else None
    for base_idx, bt, bc in ((idx, base_t, base_c), (np.arange(idx.size), base_t[idx], base_c[idx])):
        agree(cpp, lambda k: k.reconstruct(t0, idx, bt, bc, base_idx, coded, d, step=s, counter_step=counter_step))
    if lattice:  # a code beyond 2^21 from a large base value: bad_payload on both, theta checked first
        far = base_t.copy()
        far[idx[0]] = t0[idx[0]] + np.float32(2**21) * step
        big = coded.copy()
        big[0] = 2 * 5  # zigzag(+5)
        assert agree(cpp, lambda k: k.reconstruct(t0, idx, far, base_c, idx, big, d, step=s,
                                                   counter_step=counter_step)) == "bad_payload"
    if counter_step:
        huge = d.copy()
        huge[-1] = I32.max
        assert agree(cpp, lambda k: k.reconstruct(t0, idx, base_t, base_c, idx, coded, huge, step=s,
                                                   counter_step=counter_step)) == "bad_payload"


def test_step_codes_and_recover(cpp):
    rng = np.random.default_rng(5)
    n = 4000
    for step in (np.float32(0.2), np.float32(2.0**-60), np.float32(1.0), np.float32(0.1)):
        t0 = rng.uniform(-1e-4, 1e-4, n).astype(np.float32)
        q = thetas(rng, n, t0, float(step))
        agree(cpp, lambda k: k.recover(t0, q, step))
        idx = np.flatnonzero(rng.random(n) < 0.5)
        on_old = lattice_values(t0[idx], rng.integers(-2**21, 2**21 + 1, idx.size), step)
        on_new = lattice_values(t0[idx], rng.integers(-2**21, 2**21 + 1, idx.size), step)
        assert agree(cpp, lambda k: k.step_codes(t0, idx, on_old, on_new, step)) is not None
        off = on_new.copy()
        if idx.size:
            off[-1] = np.nextafter(off[-1], np.float32(np.inf))  # one value off the lattice
            assert agree(cpp, lambda k: k.step_codes(t0, idx, on_old, off, step)) is None


# ---- whole messages ----------------------------------------------------------------------------------------------


def sequence(seed: int, rows: int, features: int):
    """(initial theta, [(theta, counters)] for versions 1..): small and large moves, empty deltas, every element
    changed, values beyond the lattice and fp16, NaN (the sender must refuse it)."""
    rng = np.random.default_rng(seed)
    t0 = rng.uniform(-1e-4, 1e-4, (rows, features)).astype(np.float32)
    t, c = t0.copy(), np.zeros((rows, features), np.int32)
    out = []
    for v in range(1, 31):
        t, c = t.copy(), c.copy()
        kind = v % 10
        if kind == 3:  # an empty delta: the same map again
            pass
        else:
            moved = rng.random(t.shape) < (1.0 if kind == 5 else rng.choice([0.02, 0.3]))
            t[moved] += rng.normal(0, rng.choice([1e-3, 0.3]), int(moved.sum())).astype(np.float32)
            c[moved] += rng.integers(0, 40, int(moved.sum())).astype(np.int32)
        if kind == 7:
            t[0, 0] = 1e6  # beyond the lattice (step 0.2: 2^21 codes) and beyond float16
        if kind == 8:
            t[0, 0] = 0.1
        out.append((t.copy(), c.copy(), kind == 9))  # kind 9: also offer a NaN version first
    return t0, out


def resign(data: bytes, mutate) -> bytes:
    env = msgpack.unpackb(data[:-32], raw=False)
    mutate(env)
    packed = msgpack.packb(env, use_bin_type=True)
    return packed + hmac.new(KEY, packed, hashlib.sha256).digest()


def corrupt(data: bytes, what: str) -> bytes:
    """The frame with its sections changed: a gap of 0, an index beyond the map, or a NaN value."""
    env = msgpack.unpackb(data[:-32], raw=False)
    b = env["body"]
    k = b["nnz"]
    if k == 0:
        return data
    raw = bytearray(zstandard.ZstdDecompressor().decompress(b["zstd"]))
    if what == "index_order":
        raw[k - 1], raw[2 * k - 1], raw[3 * k - 1], raw[4 * k - 1] = 0, 0, 0, 0
    elif what == "index_range":
        raw[4 * k - 1] = 255
    else:  # a NaN value (f32 frames)
        for j, byte in enumerate((0x00, 0x00, 0xC0, 0x7F)):
            raw[4 * k + j * k] = byte
    blob = zstandard.ZstdCompressor().compress(bytes(raw))
    return resign(data, lambda e: e["body"].update(zstd=blob))


def run_team(backend: str, cfg_kw: dict, seed: int, rows: int, features: int) -> list:
    cfg = CodecConfig(backend=backend, **cfg_kw)
    t0, seq = sequence(seed, rows, features)
    init = MapMessage(0, 0, torch.from_numpy(t0.copy()), torch.zeros(t0.shape, dtype=torch.int32))
    cs = Codec(cfg, KEY, 0, clock=lambda: 0.0)
    sender = MapSender(cs, init)
    sender.epoch = 99
    peers = {j: MapReceiver(Codec(cfg, KEY, j, clock=lambda: 0.0), init) for j in (1, 2, 3)}
    rng = np.random.default_rng(seed)
    loss = {1: 0.0, 2: 0.5, 3: 0.85}
    log = []
    for v, (t, c, nan_first) in enumerate(seq, start=1):
        if nan_first:
            bad = t.copy()
            bad[-1, -1] = np.nan
            with pytest.raises(ValueError, match="NaN"):
                sender.encode(1, MapMessage(0, v, torch.from_numpy(bad), torch.from_numpy(c.copy())))
        msg = MapMessage(0, v, torch.from_numpy(t.copy()), torch.from_numpy(c.copy()))
        for j, r in peers.items():
            data = sender.encode_snapshot(msg) if rng.random() < 0.05 else sender.encode(j, msg)
            log.append(hashlib.sha256(data).hexdigest())
            if v % 6 == 0 and j == 1:
                for what in ("index_order", "index_range", "non_finite"):
                    try:
                        r.decode(corrupt(data, what), sender=0)
                        log.append("accepted")
                    except Rejected as err:
                        log.append(err.reason_code)
                    except NeedSnapshot:
                        log.append("need")
            if rng.random() >= loss[j]:
                try:
                    rep = r.decode(data, sender=0)
                    log.append(hashlib.sha256(rep.theta.numpy().tobytes() + rep.counters.numpy().tobytes()).hexdigest())
                except (Rejected, NeedSnapshot) as err:
                    log.append(type(err).__name__)
            a = r.ack_for(0)
            if a is not None and rng.random() >= loss[j] / 2:
                sender.on_ack(cs.open(a, sender=j))
                log.append(hashlib.sha256(a).hexdigest())
    return log


@pytest.mark.parametrize("cfg_kw", [
    dict(),
    dict(quantize="fp16"),
    dict(quantize="lattice"),
    dict(quantize="lattice", counter_step=1, history_versions=5),
    dict(quantize="lattice", lattice_step=0.25, counter_step=3, history_bytes=20_000),
], ids=["none", "fp16", "lattice", "lattice-exact-counters", "lattice-odd-steps"])
@pytest.mark.parametrize("rows, features", [(1, 1), (300, 2), (257, 3)])
def test_messages_are_byte_identical_across_backends(cpp, cfg_kw, rows, features):
    ref = run_team("numpy", cfg_kw, rows + features, rows, features)
    assert run_team("cpp", cfg_kw, rows + features, rows, features) == ref
    assert "index_order" in ref and "index_range" in ref


def test_config_names_the_backend():
    with pytest.raises(ValueError, match="backend"):
        CodecConfig(backend="cuda")
    assert kernels_for("numpy", 10).name == "numpy"


def test_without_compiler_auto_falls_back_to_numpy_with_one_warning(tmp_path):
    script = textwrap.dedent(
        """
        import warnings, numpy as np, torch
        from transport.codec import Codec, CodecConfig, MapReceiver, MapSender
        from transport.codec.kernels import kernels_for
        from transport.messages import MapMessage
        from udon_common.jit import KernelBuildError
        init = MapMessage(0, 0, torch.zeros(8, 2), torch.zeros(8, 2, dtype=torch.int32))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            codec = Codec(CodecConfig(), b"k" * 32, 0)
            msg = MapMessage(0, 1, torch.ones(8, 2), torch.ones(8, 2, dtype=torch.int32))
            data = MapSender(codec, init).encode(1, msg)
            MapReceiver(Codec(CodecConfig(), b"k" * 32, 1), init).decode(data, sender=0)
        assert kernels_for("auto", 8).name == "numpy"
        assert len(caught) == 1 and "no C++ compiler" in str(caught[0].message), [str(w.message) for w in caught]
        try:
            kernels_for("cpp", 8)
        except KernelBuildError as err:
            print("raised:", err)
        """
    )
    env = dict(os.environ, CXX=str(tmp_path / "no-such-c++"), TORCH_EXTENSIONS_DIR=str(tmp_path / "ext"))
    run = subprocess.run([sys.executable, "-c", script], env=env, cwd=REPO, capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 0, run.stderr
    assert "raised: no C++ compiler" in run.stdout
