"""The codec: envelopes, signatures, limits, sparse deltas and the base protocol under loss (small, seeded maps).

Forged messages are built here from docs/wire-format.md (msgpack envelope + HMAC-SHA256 tag, byte planes, zstd),
not with the codec's own helpers, so the tests also check the documentation.
"""

import hashlib
import hmac
import resource
import struct
import time

import msgpack
import numpy as np
import pytest
import torch
import zstandard

from transport.codec import (
    CONTROL_SCHEMAS,
    REASONS,
    Codec,
    CodecConfig,
    MapReceiver,
    MapSender,
    NeedSnapshot,
    Rejected,
    RejectionLog,
    load_team_key,
)
from transport.messages import MapMessage
from udon_mesh.errors import CheckpointError, ConfigError

pytestmark = pytest.mark.timeout(60)

KEY = b"team-key-0123456789abcdef-0123456789"
P, F = 400, 2  # rows x features of the test maps (the real grid has ~1.9M rows)


# ---- helpers ---------------------------------------------------------------------------------------------------


def initial(sender: int, rows: int = P) -> MapMessage:
    gen = np.random.default_rng(1234)
    theta = gen.uniform(-1e-4, 1e-4, (rows, F)).astype(np.float32)  # the grid's init range
    return MapMessage(sender, 0, torch.from_numpy(theta), torch.zeros(rows, F, dtype=torch.int32))


class Truth:
    """The sender's map evolving over rounds: ~10% of rows move by N(0, 1e-2), their counters grow."""

    def __init__(self, sender: int, seed: int, rows: int = P):
        self.sender, self.rng = sender, np.random.default_rng(seed)
        init = initial(sender, rows)
        self.theta0 = init.theta.numpy().copy()
        self.theta, self.counters = self.theta0.copy(), np.zeros((rows, F), np.int32)

        self.past: list[np.ndarray] = []

    def step(self, version: int, frac: float = 0.1, revert: float = 0.0) -> MapMessage:
        """Move a fraction ``frac`` of rows; put a fraction ``revert`` back to their values two steps ago."""
        self.past = [*self.past[-1:], self.theta.copy()]
        rows = self.rng.random(self.theta.shape[0]) < frac
        self.theta[rows] += self.rng.normal(0, 1e-2, (int(rows.sum()), F)).astype(np.float32)
        self.counters[rows] += self.rng.integers(1, 4, (int(rows.sum()), 1), dtype=np.int32)
        back = self.rng.random(self.theta.shape[0]) < revert
        self.theta[back] = self.past[0][back]  # exact reverts: a base rebuilt wrongly would show there
        return self.message(version)

    def message(self, version: int) -> MapMessage:
        theta, counters = torch.from_numpy(self.theta.copy()), torch.from_numpy(self.counters.copy())
        return MapMessage(self.sender, version, theta, counters)


def fp16_view(theta: np.ndarray, theta0: np.ndarray) -> np.ndarray:
    """What a receiver must hold in fp16 mode (docs/wire-format.md): theta0 + f16(theta - theta0), theta0 where 0."""
    h = (theta - theta0).astype(np.float16)
    q = theta0 + h.astype(np.float32)
    return np.where(h == 0, theta0, q)


def lattice_view(theta: np.ndarray, theta0: np.ndarray, step: float) -> np.ndarray:
    """The lattice reconstruction of docs/wire-format.md: L(c), c = rint(float32(theta - theta0) * float32(1 / step)),
    theta0 where c == 0."""
    s = np.float32(step)
    code = np.rint((theta - theta0).astype(np.float32) * np.float32(1.0 / float(s)))
    q = (theta0 + (code.astype(np.float32) * s)).astype(np.float32)
    return np.where(code == 0, theta0, q)


def counter_view(counters: np.ndarray, step: int) -> np.ndarray:
    """Counters on the counter lattice: step * floor((u + step // 2) / step)."""
    return (step * ((counters.astype(np.int64) + step // 2) // step)).astype(np.int32)


def same_bits(a: torch.Tensor | np.ndarray, b: np.ndarray) -> bool:
    a = a.numpy() if isinstance(a, torch.Tensor) else a
    return a.shape == b.shape and np.array_equal(a.view(np.uint32), b.astype(np.float32).view(np.uint32))


def peek(data: bytes) -> dict:
    """The envelope of a frame, unverified (for inspecting what was sent)."""
    return msgpack.unpackb(data[:-32], raw=False)


def resign(data: bytes, mutate, key: bytes = KEY) -> bytes:
    """Change the envelope of a frame and sign it again, as a team member could."""
    env = msgpack.unpackb(data[:-32], raw=False)
    mutate(env)
    packed = msgpack.packb(env, use_bin_type=True)
    return packed + hmac.new(key, packed, hashlib.sha256).digest()


def planes(a: np.ndarray) -> bytes:
    return a.view(np.uint8).reshape(a.size, a.itemsize).T.tobytes()


def zigzag(d) -> np.ndarray:
    d = np.asarray(d, np.int64)
    return ((d << 1) ^ (d >> 63)).astype("<u4")


def forge(data: bytes, idx, values, dcounts, coding: str = "f32", zstd_blob: bytes | None = None, **fields) -> bytes:
    """Replace a map frame's payload with the given changed elements, encoded as the docs say: counter residuals
    in two blocks (feature 0, then the others minus their row's feature-0 difference when it is listed)."""
    idx, d = np.asarray(idx, np.int64), np.asarray(dcounts, np.int64)
    dtype = {"f32": "<f4", "f16d": "<f2"}.get(coding)
    value_bytes = planes(zigzag(values)) if coding == "lat" else planes(np.asarray(values, dtype))
    first = idx % F == 0
    head = {int(e): int(x) for e, x in zip(idx[first], d[first])}
    rest = [int(x) - head.get(int(e) - int(e) % F, 0) for e, x in zip(idx[~first], d[~first])]
    raw = planes(np.diff(idx, prepend=-1).astype("<u4")) + value_bytes + planes(zigzag([*d[first], *rest]))
    blob = zstd_blob if zstd_blob is not None else zstandard.ZstdCompressor().compress(raw)

    def mutate(env):
        env["body"].update(nnz=int(idx.size), values=coding, zstd=blob, **fields)

    return resign(data, mutate)


def pair(cfg: CodecConfig = CodecConfig(), rows: int = P):
    cs, cr = Codec(cfg, KEY, 1), Codec(cfg, KEY, 2)
    return cs, cr, MapSender(cs, initial(1, rows)), MapReceiver(cr, initial(1, rows))


def ack(sender: MapSender, cs: Codec, receiver: MapReceiver) -> None:
    assert sender.on_ack(cs.open(receiver.ack_for(1), sender=2))


def rejected(reason: str, fn, *args, **kwargs) -> None:
    with pytest.raises(Rejected) as info:
        fn(*args, **kwargs)
    assert info.value.reason_code == reason, str(info.value)


# ---- envelopes and control messages ----------------------------------------------------------------------------

CONTROL_BODIES = {
    "ack": {"target": 3, "epoch": 77, "version": 9, "held": [4, 8, 9]},
    "snapshot_request": {"target": 3, "epoch": 0, "version": 0, "held": []},
    "status": {
        "round": 12,
        "frames": 340,
        "losses": {"rgb": 0.01, "depth": 0.2},
        "last_contact": {"2": 1.7e9},
        "bytes_in": 10,
        "bytes_out": 20,
        "rejections": {"2": {"replay": 1}},
        "method": "udon",
    },
    "link_ctl": {"src": 1, "dst": None, "success": 0.1, "rate_bytes_per_s": 2e5, "latency_s": 0.05, "up": True},
    "link_query": {"src": 1},
    "link_table": {"edges": [{"src": 1, "dst": 2, "success": 1.0, "rate_bytes_per_s": None}]},
}


def test_every_control_kind_round_trips():
    assert set(CONTROL_BODIES) == set(CONTROL_SCHEMAS)
    a, b = Codec(CodecConfig(), KEY, 1), Codec(CodecConfig(), KEY, 2)
    for kind, body in CONTROL_BODIES.items():
        data = a.encode_control(kind, body, version=5)
        env = b.decode_control(data, sender=1, kind=kind)
        assert (env.kind, env.sender, env.version, env.body, env.nbytes) == (kind, 1, 5, body, len(data))


def test_bad_control_bodies_are_refused_on_both_ends():
    a, b = Codec(CodecConfig(), KEY, 1), Codec(CodecConfig(), KEY, 2)
    bad = [
        ("ack", {"target": 3, "epoch": 1, "version": 1}),  # missing held
        ("ack", {**CONTROL_BODIES["ack"], "extra": 1}),
        ("link_ctl", {"src": 1, "dst": 2, "success": 1.5}),
        ("link_ctl", {"src": 1, "dst": 2, "latency_s": float("nan")}),
        ("status", {"round": True}),
        ("status", {"round": 1, "x": float("inf")}),
    ]
    good = a.encode_control("status", {"round": 1})
    for kind, body in bad:
        with pytest.raises(ValueError):
            a.encode_control(kind, body)
        forged = resign(good, lambda env: env.update(kind=kind, body=body))
        rejected("bad_body", b.open, forged, sender=1)
    with pytest.raises(ValueError):
        a.encode_control("map", {})


def test_control_replays_and_older_sequence_numbers_are_refused():
    a, b = Codec(CodecConfig(), KEY, 1), Codec(CodecConfig(), KEY, 2)
    first, second = (a.encode_control("status", {"round": r}) for r in (1, 2))
    b.open(second, sender=1)
    rejected("replay", b.open, second, sender=1)
    rejected("stale", b.open, first, sender=1)
    state = b.state_dict()
    b2 = Codec(CodecConfig(), KEY, 2)
    b2.load_state_dict(state)
    rejected("replay", b2.open, second, sender=1)


def test_envelope_field_rejections():
    a, b = Codec(CodecConfig(), KEY, 1), Codec(CodecConfig(), KEY, 2)
    data = a.encode_control("status", {"round": 1})
    cases = {
        "wrong_team": Codec(CodecConfig(team="other"), KEY, 1).encode_control("status", {"round": 1}),
        "unknown_schema": resign(data, lambda e: e.update(schema=2)),
        "unknown_kind": resign(data, lambda e: e.update(kind="teleport")),
        "bad_envelope": resign(data, lambda e: e.pop("ts")),
        "bad_signature": Codec(CodecConfig(), b"another-key-0123456789", 1).encode_control("status", {"round": 1}),
        "truncated": data[:20],
    }
    for reason, frame in cases.items():
        rejected(reason, b.open, frame, sender=1)
    rejected("wrong_sender", b.open, data, sender=4)
    rejected("wrong_kind", b.decode_control, data, sender=1, kind="ack")
    not_msgpack = b"\xc1" * 10
    rejected("bad_envelope", b.open, not_msgpack + hmac.new(KEY, not_msgpack, hashlib.sha256).digest(), sender=1)
    b.open(data, sender=1)  # none of the rejections above consumed its sequence number


def test_flipping_any_byte_breaks_the_signature():
    a, b = Codec(CodecConfig(), KEY, 1), Codec(CodecConfig(), KEY, 2)
    data = a.encode_control("ack", CONTROL_BODIES["ack"])
    for i in range(len(data)):
        for bit in (0x01, 0x80):
            flipped = bytearray(data)
            flipped[i] ^= bit
            rejected("bad_signature", b.open, bytes(flipped), sender=1)
    b.open(data, sender=1)


# ---- maps: exact deltas against each base ------------------------------------------------------------------------


def test_deltas_against_initial_and_acked_bases_reconstruct_exactly():
    cs, cr, sender, receiver = pair()
    truth = Truth(1, seed=0)
    m1 = truth.step(1)
    d1 = sender.encode(2, m1)
    assert peek(d1)["body"]["base"] == 0 and peek(d1)["kind"] == "map"
    assert sender.encode(3, m1) == d1  # peers with the same base get the same message
    out = receiver.decode(d1, sender=1)
    assert out.version == 1 and same_bits(out.theta, truth.theta) and torch.equal(out.counters, m1.counters)
    ack(sender, cs, receiver)
    assert sender.acked_version(2) == 1
    t1, c1 = truth.theta.copy(), truth.counters.copy()
    d2 = sender.encode(2, truth.step(2))  # v1 acked: delta against it, of exactly what changed since
    assert peek(d2)["body"]["base"] == 1
    assert peek(d2)["body"]["nnz"] == int(((truth.theta != t1) | (truth.counters != c1)).sum())
    out = receiver.decode(d2, sender=1)
    assert same_bits(out.theta, truth.theta) and np.array_equal(out.counters.numpy(), truth.counters)
    # v2's ack is lost: v3 is still a delta against v1, which the receiver rebuilds from its undo log
    d3 = sender.encode(2, truth.step(3))
    assert peek(d3)["body"]["base"] == 1
    out = receiver.decode(d3, sender=1)
    assert same_bits(out.theta, truth.theta) and np.array_equal(out.counters.numpy(), truth.counters)
    # the returned tensors are the caller's: changing them leaves the replica alone
    out.theta.fill_(7.0)
    assert same_bits(receiver.replica(1).theta, truth.theta)


def test_a_rebuilt_base_restores_elements_that_changed_and_came_back():
    cs, cr, sender, receiver = pair()
    truth = Truth(1, seed=12)
    receiver.decode(sender.encode(2, truth.step(1)), sender=1)
    ack(sender, cs, receiver)
    v1, c1 = truth.theta.copy(), truth.counters.copy()
    receiver.decode(sender.encode(2, truth.step(2, frac=0.3)), sender=1)  # its ack is lost
    moved = np.flatnonzero((truth.theta != v1).any(axis=1))
    truth.theta[moved[:20]], truth.counters[moved[:20]] = v1[moved[:20]], c1[moved[:20]]  # back to version 1
    data = sender.encode(2, truth.message(3))
    assert peek(data)["body"]["base"] == 1  # so those rows are not in the delta: the receiver must rebuild them
    out = receiver.decode(data, sender=1)
    assert same_bits(out.theta, truth.theta) and np.array_equal(out.counters.numpy(), truth.counters)


def test_base_zero_outside_the_history_window_and_snapshots():
    cfg = CodecConfig(history_versions=2)
    cs, cr, sender, receiver = pair(cfg)
    truth = Truth(1, seed=1)
    receiver.decode(sender.encode(2, truth.step(1)), sender=1)
    ack(sender, cs, receiver)
    for v in range(2, 6):  # v1 falls out of the sender's 2-version window: back to base 0
        data = sender.encode(2, truth.step(v))
    assert peek(data)["body"]["base"] == 0 and peek(data)["body"]["window"] > 1
    out = receiver.decode(data, sender=1)
    assert same_bits(out.theta, truth.theta) and np.array_equal(out.counters.numpy(), truth.counters)
    snap = sender.encode_snapshot(truth.step(6))
    assert peek(snap)["kind"] == "snapshot" and peek(snap)["body"]["base"] == 0
    out = MapReceiver(Codec(cfg, KEY, 3), initial(1)).decode(snap, sender=1)
    assert out.version == 6 and same_bits(out.theta, truth.theta)


def test_fp16_stays_within_its_bound_and_does_not_accumulate():
    cs, cr, sender, receiver = pair(CodecConfig(quantize="fp16"))
    truth = Truth(1, seed=2)
    for v in range(1, 51):
        data = sender.encode(2, truth.step(v))
        assert peek(data)["body"]["values"] == "f16d"
        out = receiver.decode(data, sender=1).theta.numpy()
        assert same_bits(out, fp16_view(truth.theta, truth.theta0))  # exactly the documented reconstruction
        d = np.abs(truth.theta - truth.theta0)
        bound = (2**-11 + 2**-23) * d + 2**-23 * np.abs(truth.theta) + 2**-24  # docs/wire-format.md
        assert (np.abs(out - truth.theta) <= bound).all(), v
        if v % 3:
            ack(sender, cs, receiver)
    exact = pair()[2].encode(2, truth.message(1))
    half = pair(CodecConfig(quantize="fp16"))[2].encode(2, truth.message(1))
    assert len(half) < 0.75 * len(exact)


def test_fp16_overflow_sends_that_version_exactly():
    cs, cr, sender, receiver = pair(CodecConfig(quantize="fp16"))
    truth = Truth(1, seed=3)
    truth.theta[0, 0] = 1e6  # |theta - theta0| > 65504: no float16 for it
    data = sender.encode(2, truth.message(1))
    assert peek(data)["body"]["values"] == "f32"
    assert same_bits(receiver.decode(data, sender=1).theta, truth.theta)
    ack(sender, cs, receiver)
    truth.theta[0, 0] = 0.5
    data = sender.encode(2, truth.message(2))
    assert peek(data)["body"]["values"] == "f16d"
    assert same_bits(receiver.decode(data, sender=1).theta, fp16_view(truth.theta, truth.theta0))


@pytest.mark.parametrize("counter_step", [1, 16])
def test_lattice_stays_within_its_bound_and_does_not_accumulate(counter_step):
    cfg = CodecConfig(quantize="lattice", lattice_step=1e-3, counter_step=counter_step)
    cs, cr, sender, receiver = pair(cfg)
    truth, step = Truth(1, seed=2), np.float32(1e-3)
    for v in range(1, 41):
        data = sender.encode(2, truth.step(v))
        body = peek(data)["body"]
        assert body["values"] == "lat" and body["step"] == float(step)
        assert body["counters"] == ("lat" if counter_step > 1 else "i32zd")
        assert body.get("counter_step", 1) == counter_step
        out = receiver.decode(data, sender=1)
        assert same_bits(out.theta, lattice_view(truth.theta, truth.theta0, step))  # the documented rule
        d, t0 = np.abs(truth.theta - truth.theta0).astype(np.float64), np.abs(truth.theta0).astype(np.float64)
        bound = step / 2 + 2.0**-22 * (d + t0 + step)  # docs/wire-format.md
        assert (np.abs(out.theta.numpy() - truth.theta) <= bound).all(), v
        assert np.array_equal(out.counters.numpy(), counter_view(truth.counters, counter_step))
        assert np.abs(out.counters.numpy() - truth.counters).max() <= counter_step // 2
        if v % 3:
            ack(sender, cs, receiver)
    exact = pair()[2].encode(2, truth.message(1))
    assert len(pair(cfg)[2].encode(2, truth.message(1))) < 0.6 * len(exact)


def test_lattice_sends_only_elements_whose_code_changed():
    cs, cr, sender, receiver = pair(CodecConfig(quantize="lattice", lattice_step=0.5, counter_step=1))
    truth = Truth(1, seed=13)
    receiver.decode(sender.encode(2, truth.step(1)), sender=1)
    ack(sender, cs, receiver)
    before = lattice_view(truth.theta, truth.theta0, 0.5)
    truth.theta += np.float32(1e-4)  # every value moves a little; almost no code changes
    data = sender.encode(2, truth.message(2))
    now = lattice_view(truth.theta, truth.theta0, 0.5)
    assert peek(data)["body"]["nnz"] == int((now != before).sum()) < 0.05 * truth.theta.size
    assert same_bits(receiver.decode(data, sender=1).theta, now)


def test_lattice_out_of_range_sends_that_version_exactly():
    cfg = CodecConfig(quantize="lattice", lattice_step=1e-3, counter_step=1)
    cs, cr, sender, receiver = pair(cfg)
    truth = Truth(1, seed=3)
    truth.theta[0, 0] = 2.0**21 * 1e-3 * 1.01  # beyond 2^21 steps
    data = sender.encode(2, truth.message(1))
    assert peek(data)["body"]["values"] == "f32" and "step" not in peek(data)["body"]
    assert same_bits(receiver.decode(data, sender=1).theta, truth.theta)
    ack(sender, cs, receiver)
    truth.theta[0, 0] = 0.5
    data = sender.encode(2, truth.message(2))  # back on the lattice, against an off-lattice base: still exact
    assert peek(data)["body"]["values"] == "lat" and peek(data)["body"]["base"] == 1
    assert same_bits(receiver.decode(data, sender=1).theta, lattice_view(truth.theta, truth.theta0, 1e-3))


def test_forged_lattice_deltas_follow_the_docs_and_bad_ones_are_refused():
    cfg = CodecConfig(quantize="lattice", lattice_step=0.25, counter_step=4)
    cs, cr, sender, receiver = pair(cfg)
    truth = Truth(1, seed=14)
    receiver.decode(sender.encode(2, truth.step(1)), sender=1)
    ack(sender, cs, receiver)
    v2 = sender.encode(2, truth.step(2))
    base = receiver.replica(1)
    t0 = initial(1).theta.numpy().reshape(-1)
    bt, bc = base.theta.numpy().reshape(-1), base.counters.numpy().reshape(-1).astype(np.int64)
    idx = [0, 1, 9]
    code_b = np.rint((bt[idx].astype(np.float64) - t0[idx]) / 0.25)
    ccode_b = (bc[idx] + 2) // 4
    frame = forge(v2, idx, [3, -2, 0], [1, 1, 7], coding="lat")  # code and counter-code differences
    out = receiver.decode(frame, sender=1)
    code = code_b + [3, -2, 0]
    want = np.where(code == 0, t0[idx], t0[idx] + code.astype(np.float32) * np.float32(0.25))
    assert same_bits(out.theta.numpy().reshape(-1)[idx], want.astype(np.float32))
    assert out.counters.numpy().reshape(-1)[idx].tolist() == (4 * (ccode_b + [1, 1, 7])).tolist()
    fresh = MapReceiver(Codec(cfg, KEY, 2), initial(1))
    fresh.decode(sender.encode_snapshot(truth.step(3)), sender=1)
    assert sender.on_ack(cs.open(fresh.ack_for(1), sender=2))
    v4 = sender.encode(2, truth.step(4))
    assert peek(v4)["body"]["base"] == 3
    bad = {
        "bad_payload": [
            resign(v4, lambda e: e["body"].update(step=float("nan"))),
            resign(v4, lambda e: e["body"].update(step=None)),
            resign(v4, lambda e: e["body"].update(counter_step=None)),
            resign(v4, lambda e: e["body"].update(step=0.1)),  # not a float32 value
            resign(v4, lambda e: e["body"].update(step=4.0)),
            resign(v4, lambda e: e["body"].pop("step")),
            resign(v4, lambda e: e["body"].update(counter_step=0)),
            resign(v4, lambda e: e["body"].pop("counter_step")),
            resign(v4, lambda e: e["body"].update(values="f32")),  # a step without lattice values
            forge(v4, [0], [2**22], [0], coding="lat"),  # a code beyond 2^21
        ],
        "bad_dtype": [resign(v4, lambda e: (e["body"].pop("counter_step"), e["body"].update(counters="i64")))],
    }
    before = fresh.replica(1)
    for reason, frames in bad.items():
        for f in frames:
            rejected(reason, fresh.decode, f, sender=1)
            assert_untouched(fresh, before)
    assert fresh.decode(v4, sender=1).version == 4


def test_packed_history_rebuilds_old_bases_exactly():
    for cfg in (CodecConfig(), CodecConfig(quantize="lattice", lattice_step=1e-3)):
        cs, cr, sender, receiver = pair(cfg)
        truth = Truth(1, seed=15)
        receiver.decode(sender.encode(2, truth.step(1, frac=0.5, revert=0.2)), sender=1)
        ack(sender, cs, receiver)  # the receiver holds version 1 and never hears of the next 40
        for v in range(2, 42):
            msg = truth.step(v, frac=0.5, revert=0.2)
        data = sender.encode(2, msg)
        assert peek(data)["body"]["base"] == 1
        view = truth.theta if cfg.quantize == "none" else lattice_view(truth.theta, truth.theta0, 1e-3)
        counters = counter_view(truth.counters, cfg.counter_step if cfg.quantize == "lattice" else 1)
        out = receiver.decode(data, sender=1)
        assert same_bits(out.theta, view) and np.array_equal(out.counters.numpy(), counters)


def test_history_of_a_small_map_is_capped_by_its_size():
    assert CodecConfig().history_cap(10**9) == 64 * 2**20  # a large map: history_bytes
    assert CodecConfig().history_cap(1000) == 5 * 1000 * 8  # a small map: five raw maps
    cfg = CodecConfig(history_maps=1.0)  # room for about one raw map: one packed step of an all-changed map
    cs, cr, sender, receiver = pair(cfg)
    truth = Truth(1, seed=15)
    receiver.decode(sender.encode(2, truth.step(1, frac=1.0, revert=0.0)), sender=1)
    ack(sender, cs, receiver)  # the receiver holds version 1
    for v in range(2, 6):  # every element changes each version: the log cannot keep version 1
        sender.encode(3, truth.step(v, frac=1.0, revert=0.0))
    assert peek(sender.encode(2, truth.step(6, frac=1.0, revert=0.0)))["body"]["base"] == 0


def test_sender_refuses_unusable_maps():
    cs, cr, sender, receiver = pair()
    truth = Truth(1, seed=4)
    sender.encode(2, truth.step(2))
    with pytest.raises(ValueError, match="versions must increase"):
        sender.encode(2, truth.message(1))
    truth.theta[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        sender.encode(2, truth.message(3))
    with pytest.raises(ValueError, match="agent"):
        sender.encode(2, MapMessage(5, 4, torch.zeros(P, F), torch.zeros(P, F, dtype=torch.int32)))
    with pytest.raises(ValueError, match="float32"):
        sender.encode(2, MapMessage(1, 4, torch.zeros(P, F, dtype=torch.float64), torch.zeros(P, F, dtype=torch.int32)))
    with pytest.raises(ConfigError, match="max_message_bytes"):
        MapSender(Codec(CodecConfig(max_message_bytes=1024), KEY, 1), initial(1)).encode(2, Truth(1, 5).step(1, 1.0))


# ---- maps: loss, reordering, duplication, restarts ---------------------------------------------------------------


@pytest.mark.parametrize(
    "quantize,loss,history",
    [("none", 0.0, 32), ("none", 0.8, 32), ("fp16", 0.9, 32), ("lattice", 0.9, 64), ("none", 0.95, 3),
     ("none", 0.5, 2)],
)
def test_any_loss_reorder_or_duplication_never_corrupts_a_replica(quantize, loss, history):
    cfg = CodecConfig(quantize=quantize, history_versions=history, lattice_step=1e-3)
    rng = np.random.default_rng(int(loss * 100) + history)
    cs = Codec(cfg, KEY, 1)
    sender, truth = MapSender(cs, initial(1)), Truth(1, seed=6)
    peers = {p: MapReceiver(Codec(cfg, KEY, p), initial(1)) for p in (2, 3)}
    views, flight, bases, delivered = {}, [], [], 0

    def send(data: bytes, dst: int, src: int, now: int) -> None:
        for _ in range(1 + (rng.random() < 0.3)):  # duplicates
            if rng.random() >= loss:
                flight.append((now + int(rng.integers(0, 4)), rng.random(), dst, src, data))  # reordered

    for now in range(1, 61):
        msg = truth.step(now, frac=0.05, revert=0.05)
        view = {"fp16": fp16_view, "lattice": lambda t, t0: lattice_view(t, t0, 1e-3)}.get(quantize)
        counters = counter_view(truth.counters, cfg.counter_step) if quantize == "lattice" else truth.counters.copy()
        views[now] = (truth.theta.copy() if view is None else view(truth.theta, truth.theta0), counters)
        for p in peers:
            if sender.acked_version(p) < now:
                data = sender.encode(p, msg)
                bases.append(peek(data)["body"]["base"])
                send(data, p, 1, now)
        due = sorted(f for f in flight if f[0] <= now)
        flight[:] = [f for f in flight if f[0] > now]
        for _, _, dst, src, data in due:
            if dst == 1:  # an ack or snapshot request reaches the sender
                try:
                    env = cs.open(data, sender=src)
                except Rejected as err:
                    assert err.reason_code in ("replay", "stale")
                    continue
                sender.on_ack(env)
                if env.kind == "snapshot_request":
                    send(sender.encode_snapshot(), src, 1, now)
                continue
            receiver = peers[dst]
            try:
                out = receiver.decode(data, sender=1)
            except Rejected as err:
                assert err.reason_code in ("replay", "stale"), str(err)
            else:
                delivered += 1
                theta, counters = views[out.version]
                assert same_bits(out.theta, theta) and np.array_equal(out.counters.numpy(), counters)
        for p, receiver in peers.items():  # every round, each receiver re-acks what it holds
            if (a := receiver.ack_for(1)) is not None:
                send(a, 1, p, now)
    for receiver in peers.values():
        rep = receiver.replica(1)
        if rep is not None:
            theta, counters = views[rep.version]
            assert same_bits(rep.theta, theta) and np.array_equal(rep.counters.numpy(), counters)
    assert delivered > 0
    if loss <= 0.8:
        assert any(b > 0 for b in bases)  # acks do let the sender send deltas against recent versions


def test_need_snapshot_after_a_receiver_restart_then_recovery():
    cs, cr, sender, receiver = pair()
    truth = Truth(1, seed=7)
    receiver.decode(sender.encode(2, truth.step(1)), sender=1)
    ack(sender, cs, receiver)
    delta = sender.encode(2, truth.step(2))
    restarted = MapReceiver(Codec(CodecConfig(), KEY, 2), initial(1))
    with pytest.raises(NeedSnapshot) as info:
        restarted.decode(delta, sender=1)
    assert (info.value.sender, info.value.version, info.value.base) == (1, 2, 1)
    assert restarted.replica(1) is None and restarted.version(1) == 0
    request = restarted.snapshot_request_for(1)
    assert sender.on_ack(cs.open(request, sender=2)) and sender.acked_version(2) == 0
    out = restarted.decode(sender.encode_snapshot(), sender=1)
    assert out.version == 2 and same_bits(out.theta, truth.theta)
    assert peek(sender.encode(2, truth.step(3)))["body"]["base"] == 0  # the request said: nothing held


def test_a_restarted_sender_starts_a_new_epoch():
    cs, cr, sender, receiver = pair()
    truth = Truth(1, seed=8)
    receiver.decode(sender.encode(2, truth.step(1)), sender=1)
    old_ack = receiver.ack_for(1)
    reborn_codec = Codec(CodecConfig(), KEY, 1)
    reborn = MapSender(reborn_codec, initial(1))
    assert reborn.on_ack(cs.open(old_ack, sender=2)) and reborn.acked_version(2) == 0  # not its epoch
    data = reborn.encode(2, truth.step(2))
    assert peek(data)["body"]["base"] == 0
    assert same_bits(receiver.decode(data, sender=1).theta, truth.theta)
    reborn.on_ack(reborn_codec.open(receiver.ack_for(1), sender=2))
    data = reborn.encode(2, truth.step(3))
    assert peek(data)["body"]["base"] == 2
    assert same_bits(receiver.decode(data, sender=1).theta, truth.theta)


def test_receiver_checkpoint_round_trip():
    cs, cr, sender, receiver = pair()
    truth = Truth(1, seed=9)
    for v in (1, 2):
        receiver.decode(sender.encode(2, truth.step(v)), sender=1)
        ack(sender, cs, receiver)
    restored = MapReceiver(Codec(CodecConfig(), KEY, 2), initial(1))
    restored.load_state_dict(receiver.state_dict())
    assert restored.version(1) == 2
    out = restored.decode(sender.encode(2, truth.step(3)), sender=1)  # delta against v2, the saved replica
    assert same_bits(out.theta, truth.theta)
    bad = receiver.state_dict()
    bad["replicas"][1]["theta"] = torch.zeros(P + 1, F)
    with pytest.raises(CheckpointError):
        restored.load_state_dict(bad)


# ---- maps: rejections leave the replica untouched -----------------------------------------------------------------


def holding(cfg: CodecConfig = CodecConfig()):
    """A receiver holding version 1 of agent 1's map, and the frame of version 2 (a delta against version 1)."""
    cs, cr, sender, receiver = pair(cfg)
    truth = Truth(1, seed=10)
    v1 = sender.encode(2, truth.step(1))
    receiver.decode(v1, sender=1)
    ack(sender, cs, receiver)
    v2 = sender.encode(2, truth.step(2))
    return receiver, v1, v2


@pytest.fixture()
def held():
    return holding()


def assert_untouched(receiver: MapReceiver, before: MapMessage) -> None:
    now = receiver.replica(1)
    assert now.version == before.version and torch.equal(now.theta, before.theta)
    assert torch.equal(now.counters, before.counters)


def test_map_rejections_have_their_reason_and_change_nothing(held):
    receiver, v1, v2 = held
    before = receiver.replica(1)
    n = P * F
    cases = {
        "replay": v1,
        "stale": resign(v1, lambda e: e.update(version=0)),
        "wrong_team": resign(v2, lambda e: e.update(team="rivals")),
        "unknown_schema": resign(v2, lambda e: e.update(schema=99)),
        "bad_payload": resign(v2, lambda e: e["body"].pop("window")),
        "wrong_initial": resign(v2, lambda e: e["body"].update(init=b"\0" * 16)),
        "bad_shape": resign(v2, lambda e: e["body"].update(shape=[P, F + 1])),
        "bad_dtype": resign(v2, lambda e: e["body"].update(values="f64")),
        "oversize_decompressed": resign(v2, lambda e: e["body"].update(nnz=10**9)),
        "bad_compression": resign(v2, lambda e: e["body"].update(zstd=e["body"]["zstd"][:-3])),
        "non_finite": forge(v2, [0, 5], [1.0, np.nan], [0, 0]),
        "index_range": forge(v2, [3, n], [1.0, 2.0], [1, 1]),
        "index_order": forge(v2, [3, 3], [1.0, 2.0], [1, 1]),
    }
    cases["non_finite_fp16"] = forge(v2, [0, 5], [1.0, np.inf], [0, 0], coding="f16d")
    cases["wrong_kind"] = Codec(CodecConfig(), KEY, 1).encode_control("status", {"round": 1})
    for reason, frame in cases.items():
        rejected(reason.removesuffix("_fp16"), receiver.decode, frame, sender=1)
        assert_untouched(receiver, before)
    rejected("wrong_sender", receiver.decode, v2, sender=3)
    padded = resign(v1, lambda e: e["body"].update(zstd=e["body"]["zstd"] + bytes(2000)))
    small = MapReceiver(Codec(CodecConfig(max_message_bytes=1024), KEY, 2), initial(1))
    rejected("oversize", small.decode, padded, sender=1)
    rejected("wrong_team", MapReceiver(Codec(CodecConfig(team="b"), KEY, 2), initial(1)).decode, v1, sender=1)
    rejected("bad_shape", MapReceiver(Codec(CodecConfig(), KEY, 2), initial(1, P * 2)).decode, v1, sender=1)
    assert receiver.decode(v2, sender=1).version == 2  # the genuine message still applies
    # a well-formed forged delta applies exactly what it says: the format is what the docs describe
    base_c = receiver.replica(1).counters.reshape(-1).clone()
    ok = forge(resign(v2, lambda e: e.update(version=3)), [1, 6, 7], [0.25, -0.5, 1.0], [2, -1, 5])
    out = receiver.decode(ok, sender=1)
    assert out.theta.reshape(-1)[[1, 6, 7]].tolist() == [0.25, -0.5, 1.0]
    assert (out.counters.reshape(-1)[[1, 6, 7]] - base_c[[1, 6, 7]]).tolist() == [2, -1, 5]


def rle_bomb(size: int, with_size: bool) -> bytes:
    """A valid zstd frame (RFC 8878) of `size` zero bytes in RLE blocks: 4 bytes per 128 KiB."""
    block = 1 << 17
    descriptor = 0xC0 if with_size else 0x00  # 8-byte content size, or none; not single-segment
    frame = bytearray(struct.pack("<I", 0xFD2FB528) + bytes([descriptor, 10 << 3]))  # window 2**20
    if with_size:
        frame += struct.pack("<Q", size)
    for i in range(size // block):
        last = int(i == size // block - 1)
        frame += struct.pack("<I", (block << 3) | (1 << 1) | last)[:3] + b"\0"
    return bytes(frame)


def test_zstd_bomb_is_refused_quickly_without_allocating(held):
    receiver, v1, v2 = held
    before = receiver.replica(1)
    bomb = rle_bomb(2**30, with_size=True)
    assert len(bomb) < 40_000 and zstandard.get_frame_parameters(bomb).content_size == 2**30
    with zstandard.ZstdDecompressor().stream_reader(bomb) as r:  # it really is a 1 GiB frame of zeros
        assert r.read(1 << 20) == bytes(1 << 20)
    small = 3 * (4 + 4 + 4)  # what 3 changed elements decompress to
    frames = [
        forge(v2, [0, 1, 2], [0.0] * 3, [0] * 3, zstd_blob=bomb),  # header says 1 GiB
        forge(v2, [0, 1, 2], [0.0] * 3, [0] * 3, zstd_blob=rle_bomb(2**30, with_size=False)),  # says nothing
        forge(v2, [0, 1, 2], [0.0] * 3, [0] * 3, zstd_blob=bomb[:6] + struct.pack("<Q", small) + bomb[14:]),  # lies
    ]
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    start = time.perf_counter()
    for frame in frames:
        rejected("bad_compression", receiver.decode, frame, sender=1)
    assert time.perf_counter() - start < 1.0
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - peak < 200_000  # KiB: nowhere near 1 GiB
    assert_untouched(receiver, before)


@pytest.mark.parametrize("quantize", ["none", "lattice"])
def test_fuzzed_messages_raise_only_rejected_or_need_snapshot(quantize):
    receiver, v1, v2 = holding(CodecConfig(quantize=quantize, lattice_step=1e-3, counter_step=4))
    rng = np.random.default_rng(11)
    control = Codec(CodecConfig(), KEY, 1).encode_control("status", CONTROL_BODIES["status"])
    junk = [None, -1, 0, 2**62, 2**63 + 5, "x", b"\0" * 16, [400, 2], [1], {"a": 1}, 1.5, True, "f16d"]
    outcomes: dict[str, int] = {}
    for i in range(3000):
        data = [v2, v1, control][i % 3]
        how = i % 5
        if how == 0:  # flip bytes
            flipped = bytearray(data)
            for j in rng.integers(0, len(data), int(rng.integers(1, 4))):
                flipped[j] ^= int(rng.integers(1, 256))
            data = bytes(flipped)
        elif how == 1:  # truncate or extend
            data = data[: int(rng.integers(0, len(data)))] if rng.random() < 0.7 else data + rng.bytes(8)
        else:  # a key holder's mutations of the signed envelope, always as a newer version

            def mutate(env):
                env["version"] = 1000 + i
                body = env["body"] if how < 4 else env
                name = list(body)[int(rng.integers(0, len(body)))]
                name = "seq" if name == "version" else name  # stay newer than what was applied
                if how == 3 and isinstance(body.get("zstd"), bytes):
                    blob = bytearray(body["zstd"])
                    blob[int(rng.integers(0, len(blob)))] ^= int(rng.integers(1, 256))
                    body["zstd"] = bytes(blob[: len(blob) - int(rng.integers(0, 2))])
                else:
                    body[name] = junk[int(rng.integers(0, len(junk)))]

            data = resign(data, mutate)
        try:
            out = receiver.decode(data, sender=1)
            assert out.theta.shape == (P, F) and torch.isfinite(out.theta).all()
            outcomes["applied"] = outcomes.get("applied", 0) + 1
        except Rejected as err:
            assert err.reason_code in REASONS
            outcomes[err.reason_code] = outcomes.get(err.reason_code, 0) + 1
        except NeedSnapshot:
            outcomes["need_snapshot"] = outcomes.get("need_snapshot", 0) + 1
    assert outcomes.get("bad_signature", 0) > 500 and outcomes.get("bad_compression", 0) > 50, outcomes
    assert len(outcomes) >= 12, outcomes  # the mutations reach deep into the payload checks


# ---- keys, rejection log, config ---------------------------------------------------------------------------------


def test_rejection_log_counts_and_says_first_time():
    log = RejectionLog()
    assert log.first_time(2, "replay") and not log.first_time(2, "replay")
    assert log.first_time(3, "replay") and log.first_time(2, "bad_signature")
    assert log.count() == 4 and log.count(peer=2) == 3 and log.count(reason="replay") == 3
    assert log.as_dict() == {"2": {"bad_signature": 1, "replay": 2}, "3": {"replay": 1}}


def test_rejection_log_stays_bounded_under_made_up_peer_ids():
    log = RejectionLog(max_peers=3)
    for peer in range(1000):  # anyone can publish on map/0/<any id>: the ids are not authenticated
        log.first_time(peer, "bad_signature")
    log.first_time(1, "replay")  # a peer counted one by one stays so
    assert log.count() == 1001 and log.count(peer=1) == 2
    assert log.as_dict() == {"0": {"bad_signature": 1}, "1": {"bad_signature": 1, "replay": 1},
                             "2": {"bad_signature": 1}, "other": {"bad_signature": 997}}


def test_load_team_key(tmp_path, monkeypatch):
    path = tmp_path / "team.key"
    path.write_text("s3cret-s3cret-s3cret\n")
    assert load_team_key(str(path), None) == b"s3cret-s3cret-s3cret"
    monkeypatch.setenv("UDON_TEST_KEY", "  env-key-0123456789 ")
    assert load_team_key(None, "UDON_TEST_KEY") == b"env-key-0123456789"
    for args, match in [
        ((None, None), "no team key"),
        ((str(path), "UDON_TEST_KEY"), "only one"),
        ((str(tmp_path / "missing"), None), "does not exist"),
        ((None, "UDON_TEST_UNSET_KEY"), "not set"),
    ]:
        with pytest.raises(ConfigError, match=match):
            load_team_key(*args)
    path.write_text("short")
    with pytest.raises(ConfigError, match="at least 16"):
        load_team_key(str(path), None)


def test_config_validation():
    for bad in (dict(quantize="int8"), dict(schema_version=7), dict(zstd_level=22), dict(team="a/b"),
                dict(history_versions=0), dict(max_message_bytes=10), dict(lattice_step=float("nan")),
                dict(lattice_step=0.0), dict(lattice_step=2.0), dict(counter_step=0)):
        with pytest.raises(ValueError):
            CodecConfig(**bad)
    with pytest.raises(ValueError):
        Codec(CodecConfig(), b"short", 1)


def test_lattice_codes_round_trip_at_the_documented_limits():
    from transport.codec.quantize import lattice_recover, lattice_values

    rng = np.random.default_rng(16)
    for step in (2.0**-20, 1e-3, 0.2, 1.0):
        s = np.float32(step)
        lim = 2**21
        codes = np.concatenate([rng.integers(-lim, lim + 1, 100_000), [-lim, lim, 0, 1, -1]])
        theta0 = (rng.uniform(-1, 1, codes.size) * lim * float(s)).astype(np.float32)
        theta0[:3] = np.float32(lim * float(s)) * np.float32(np.sign(rng.normal()))  # |theta0| at the limit
        assert np.array_equal(lattice_recover(theta0, lattice_values(theta0, codes, s), s), codes), step
