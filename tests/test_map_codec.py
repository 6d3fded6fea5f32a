"""The map payload (schema 5): whole rows with absolute values, the receiver's checks, shadows under loss.

Messages are forged here from docs/wire-format.md ("Map payload": body keys, section widths, row residuals, zstd,
the initial map's BLAKE2b, the value rules), never with the codec's helpers, and what the codec writes is read back
the same way, so these tests also check the documentation. Maps are small ([64, 2]) and every run is seeded.
"""

from __future__ import annotations

import resource
import time

import numpy as np
import pytest
import torch
import zstandard
from codec_cases import (
    EPOCH,
    INIT,
    KEY,
    OTHER,
    F,
    N,
    P,
    body,
    change,
    frame,
    initial,
    message,
    receiver,
    rejected,
    same_bits,
    state,
    theta0_of,
)
from wire_doc import (
    counter_view,
    fingerprint,
    fp16_view,
    lattice_codes,
    lattice_view,
    packed,
    peek,
    read_map,
    rle,
    unpacked,
    unzigzag,
    zstd,
)

from transport.codec import REASONS, Codec, CodecConfig, MapSender, Rejected
from transport.codec.quantize import counter_codes
from transport.messages import MapMessage

pytestmark = pytest.mark.timeout(60)

# ---- the format ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "quantize,cstep,shape",
    [
        ("none", 32, (P, F)),
        ("fp16", 32, (P, F)),
        ("lattice", 1, (P, F)),
        ("lattice", 32, (P, F)),
        ("lattice", 5, (40, 3)),
        ("none", 32, (100, 1)),
    ],
)
def test_round_trips_follow_the_documented_reconstruction(quantize, cstep, shape):
    rng = np.random.default_rng(7)
    cfg = CodecConfig(quantize=quantize, counter_step=cstep)
    t0 = theta0_of(*shape)
    sender, r = MapSender(Codec(cfg, KEY, 1), initial(t0)), receiver(cfg, initial(t0))
    t0 = t0.reshape(-1)
    theta, counters = t0.copy(), np.zeros(t0.size, np.int64)
    for v in range(1, 6):
        moved = rng.random(t0.size) < 0.3
        theta[moved] += rng.normal(0, [1e-3, 0.3, 30.0][v % 3], moved.sum()).astype(np.float32)
        counters[moved] += rng.integers(1, 3000, moved.sum())
        counters[:2] = [2**31 - 1, -(2**31)] if v == 5 else counters[:2]  # row residuals wrap in int32
        sender.advance(message(v, theta, counters, shape))
        data = sender.encode(2)
        env, idx, bits, u = read_map(data)
        b = env["body"]
        coding = {"none": "f32", "fp16": "f16d", "lattice": "lat"}[quantize]
        lat_counters = quantize == "lattice" and cstep > 1
        assert (b["values"], b["counters"]) == (coding, "lat" if lat_counters else "i32z")
        assert ("step" in b, b.get("step"), b.get("counter_step")) == (
            coding == "lat",
            float(np.float32(0.2)) if coding == "lat" else None,
            cstep if lat_counters else None,
        )
        want = {"none": theta, "fp16": fp16_view(theta, t0), "lattice": lattice_view(theta, t0, 0.2)}[quantize]
        want_c = counter_view(counters, cstep if lat_counters else 1)
        out = r.decode(data, sender=1)
        assert same_bits(out.theta, want) and np.array_equal(out.counters.numpy().reshape(-1), want_c)
        assert same_bits(sender.theta, want)
        if coding == "f32":  # the sections hold what the doc says
            assert np.array_equal(bits.view(np.float32), theta[idx]) and np.array_equal(u, want_c[idx])
        elif coding == "lat":
            assert np.array_equal(unzigzag(bits), lattice_codes(theta[idx], t0[idx], 0.2))
        d, t = np.abs(theta.astype(np.float64) - t0), np.abs(t0.astype(np.float64))
        err = np.abs(out.theta.numpy().reshape(-1).astype(np.float64) - theta)
        if quantize == "fp16":
            assert (err <= (2**-11 + 2**-23) * d + 2**-23 * np.abs(theta) + 2**-24).all()
        if quantize == "lattice":
            s = float(np.float32(0.2))
            assert (err <= s / 2 + 2**-22 * (d + t + s)).all() and err.max() > 0.05
        assert np.abs(want_c[2:] - counters[2:]).max() <= (cstep // 2 if lat_counters else 0)
        assert sender.on_ack(Codec(cfg, KEY, 1).open(r.ack_for(1), sender=2)) and sender.owed(2).idx.size == 0
    snap = sender.encode_snapshot()  # every entry that differs from the initial map, for any fresh receiver
    assert peek(snap)["kind"] == "snapshot"
    fresh = receiver(cfg, initial(theta0_of(*shape)), agent=3).decode(snap, sender=1)
    assert same_bits(fresh.theta, r.replica(1).theta) and torch.equal(fresh.counters, r.replica(1).counters)


def test_lattice_codes_at_the_documented_limits():
    step, lim = 2.0**-8, 2**21
    cfg = CodecConfig(lattice_step=step, counter_step=32)
    t0 = theta0_of().reshape(-1)
    sender, r = MapSender(Codec(cfg, KEY, 1), initial()), receiver(cfg)
    theta = t0.copy()
    theta[:4] = t0[:4] + np.float32([lim * step, -lim * step, (lim - 0.4) * step, 3 * step])
    sender.advance(message(1, theta, np.zeros(N)))
    data = sender.encode(2)
    _, idx, bits, _ = read_map(data)
    assert idx[:4].tolist() == [0, 1, 2, 3] and unzigzag(bits)[:4].tolist() == [lim, -lim, lim, 3]
    out = r.decode(data, sender=1).theta.numpy().reshape(-1)
    assert same_bits(out, lattice_view(theta, t0, step))
    counters = np.zeros(N, np.int64)
    lim32 = 32 * ((2**31 - 1) // 32)  # the largest counter on the lattice of S = 32
    counters[[0, 1, 2]] = [2**31 - 1, lim32 + 15, lim32 - 16]
    sender.advance(message(2, theta, counters))
    got = r.decode(sender.encode(2), sender=1).counters.numpy().reshape(-1).astype(np.int64)
    assert got[:3].tolist() == [lim32] * 3 and (got - counters)[:3].tolist() == [-31, -15, 16]  # the clip: > S/2
    forged = [body(idx=[0, 5], values=[c, -c], counters=[0, 0], coding="lat", step=step) for c in (lim, lim + 1)]
    out = r.decode(frame(forged[0], version=3), sender=1).theta.numpy().reshape(-1)
    assert same_bits(out[[0, 5]], t0[[0, 5]] + np.float32([lim * step, -lim * step]))  # L(c), float32
    rejected("bad_payload", r.decode, frame(forged[1], version=4), sender=1)
    for v, step in ((5, 2.0**-60), (6, 1.0)):  # the ends of the step range
        out = r.decode(frame(body(idx=[9], values=[1], counters=[0], coding="lat", step=step), version=v), sender=1)
        assert same_bits(out.theta.reshape(-1)[9], t0[9] + np.float32(step))


def test_counter_codes_are_the_documented_ones_at_every_int32():
    u = np.random.default_rng(8).integers(-(2**31), 2**31, 100_000).astype(np.int32)
    u[:8] = [2**31 - 1, -(2**31), -17, -16, -15, 15, 16, 0]
    for step in (32, 2, 3, 1000):  # powers of two shift in int32; the others divide in int64
        assert (step * counter_codes(u, step)).tolist() == counter_view(u, step).tolist(), step


def test_the_sender_refuses_what_it_cannot_code_and_changes_nothing():
    t0 = theta0_of().reshape(-1)
    for cfg, bad, fine, match in [
        (CodecConfig(quantize="none"), np.nan, 3.0e38, "NaN"),
        (CodecConfig(quantize="none"), -np.inf, -3.0e38, "NaN"),
        (CodecConfig(quantize="fp16"), 65520.0, 65519.0, "quantize"),
        (CodecConfig(quantize="fp16"), np.inf, -65519.0, "NaN"),
        (CodecConfig(lattice_step=0.25), 0.25 * (2**21 + 1), 0.25 * 2**21, "lattice_step"),
        (CodecConfig(lattice_step=0.25), np.nan, -0.25 * 2**21, "NaN"),
    ]:
        sender = MapSender(Codec(cfg, KEY, 1), initial())
        theta = t0.copy()
        theta[3] = t0[3] + np.float32(fine)
        sender.advance(message(1, theta, np.ones(N)))
        before = (sender.version, sender.theta.copy(), sender.owed(2).idx.copy())
        theta[5] = t0[5] + np.float32(bad)
        with pytest.raises(ValueError, match=match):
            sender.advance(message(2, theta, np.ones(N)))
        assert sender.version == before[0] and same_bits(sender.theta, before[1])
        assert np.array_equal(sender.owed(2).idx, before[2])
    sender = MapSender(Codec(CodecConfig(), KEY, 1), initial())
    with pytest.raises(ValueError, match="nothing to send"):
        sender.encode(2)
    sender.advance(message(2, t0, np.zeros(N)))
    with pytest.raises(ValueError, match="versions must increase"):
        sender.advance(message(1, t0, np.zeros(N)))
    with pytest.raises(ValueError, match="agent"):
        sender.advance(MapMessage(5, 3, torch.zeros(P, F), torch.zeros(P, F, dtype=torch.int32)))
    with pytest.raises(ValueError, match="float32"):
        sender.advance(MapMessage(1, 3, torch.zeros(P, F, dtype=torch.float64), torch.zeros(P, F, dtype=torch.int32)))


def test_owed_distances_are_those_of_the_coded_values_for_few_and_many_entries():
    # |theta - theta_peer| of what each side holds (wire-format.md's lattice rule), whether a few entries are
    # owed (gathered) or most of the map (whole-map passes): the same numbers either way
    step = np.float32(CodecConfig().lattice_step)
    t0 = theta0_of().reshape(-1)
    rng = np.random.default_rng(7)
    for owed_share in (0.1, 0.9):
        sender = MapSender(Codec(CodecConfig(), KEY, 1), initial())
        theta = t0.copy()
        moved = rng.random(N) < owed_share
        theta[moved] += rng.uniform(-50, 50, int(moved.sum())).astype(np.float32) * step
        sender.advance(message(1, theta, np.zeros(N)))
        owed = sender.owed(2)
        assert np.array_equal(owed.idx, np.flatnonzero(lattice_codes(theta, t0, step) != 0))
        ours = lattice_view(theta, t0, step)
        assert same_bits(owed.distance, np.abs(ours - t0)[owed.idx])  # the peer holds the initial map
        bare = sender.owed(2, distance=False)
        assert bare.distance is None and np.array_equal(bare.idx, owed.idx)


def test_empty_message_bytes_is_the_length_of_a_message_without_entries():
    for cfg in (CodecConfig(), CodecConfig(quantize="none"), CodecConfig(quantize="fp16")):
        sender = MapSender(Codec(cfg, KEY, 1), initial())
        sender.advance(message(1, theta0_of() + 1, np.ones(N)))
        b = peek(sender.encode(2, np.empty(0, np.int64)))["body"]
        empty = {**b, "rows": 0, "widths": [0] * 4, "zstd": [b""] * 4}
        largest = frame(empty, version=2**40, to=10**9 - 2)  # the largest version and recipient
        assert sender.empty_message_bytes() == len(largest) < 300  # wire-format.md: about 250-290 bytes
        assert len(sender.encode(2, [])) <= sender.empty_message_bytes() and sender.version == 1
        assert receiver(cfg).decode(frame(empty, version=2**40), sender=1).version == 2**40  # an empty one applies
        rejected("implausible", receiver(cfg).decode, frame(empty, version=2**40 + 1), sender=1)


def test_a_message_lists_whole_rows_and_refuses_rows_outside_the_map():
    sender = MapSender(Codec(CodecConfig(), KEY, 1), initial())
    theta = theta0_of().reshape(-1).copy()
    theta[[3, 10]] += 1  # one entry of rows 1 and 5
    sender.advance(message(1, theta, np.zeros(N)))
    env, idx, _, _ = read_map(sender.encode(2))
    assert env["body"]["rows"] == 2 and idx.tolist() == [2, 3, 10, 11]  # both rows, whole
    for bad in ([P], [-1, 0], [[0, 1]]):
        with pytest.raises(ValueError, match="rows must be"):
            sender.encode(2, np.array(bad))


def test_peers_owed_the_same_rows_get_the_same_payload_and_each_their_own_envelope():
    sender = MapSender(Codec(CodecConfig(), KEY, 1), initial())
    rng = np.random.default_rng(2)
    theta = theta0_of().reshape(-1) + rng.normal(0, 0.5, N).astype(np.float32)
    sender.advance(message(1, theta, rng.integers(0, 100, N)))
    rows, entries = sender.owed_rows(2)
    assert rows.size == P and entries == sender.owed(2).idx.size > N - 8  # nothing acked: (almost) all
    to2, to3 = peek(sender.encode(2, rows)), peek(sender.encode(3, rows.copy()))
    assert to2["body"] == to3["body"] and (to2["to"], to3["to"]) == (2, 3)
    fewer = peek(sender.encode(3, rows[:5]))["body"]  # another set of rows: its own payload
    assert fewer["rows"] == 5 and fewer["zstd"] != to2["body"]["zstd"]
    sender.advance(message(2, theta + 1, rng.integers(100, 200, N)))  # a new version: coded afresh
    assert peek(sender.encode(2, rows))["body"]["zstd"] != to2["body"]["zstd"]
    r = receiver()  # and each peer's copy decodes to the same map
    assert same_bits(
        r.decode(sender.encode(2, rows), sender=1).theta,
        receiver(agent=3).decode(sender.encode(3, rows), sender=1).theta,
    )


# ---- the receiver's checks ---------------------------------------------------------------------------------------


def held():
    """A receiver holding version 3 of agent 1's map (epoch EPOCH), and what it held then."""
    r = receiver()
    r.decode(frame(body(), version=3), sender=1)
    return r, state(r)


RAW3 = zstandard.ZstdDecompressor().decompress(body()["zstd"][1])  # rows 0, 1, 3: their six f32 values, 24 bytes
ZEROS = rle(1, 1)  # the gaps section of rows 0, 1, 3 (width 2, one byte) all zero: every row gap 0


def sized(rows: int, widths=(32, 32, 32, 32)) -> list[bytes]:
    """Sound frames (of zeros) of the sizes ``rows`` rows of F in ``widths`` state."""
    sizes = [-(-n * w // 8) for n, w in zip((rows, rows * F, rows, rows * (F - 1)), widths, strict=True)]
    return [rle(n, n) if n else b"" for n in sizes]


OVER = change(rows=P + 1, widths=[32] * 4, zstd=sized(P + 1))  # one row more than the map holds
CASES = {  # docs/wire-format.md "Receiver checks", in order; each a body for version 4 (newer than held)
    "bad_payload": [{k: v for k, v in body().items() if k != key} for key in body()]
    + [
        change(extra=1),
        body(epoch=-1),
        body(epoch=2**63),
        body(epoch=True),
        body(epoch=1.5),
        change(rows=True),
        change(rows=-1),
        body(init="x" * 16),
        body(blob="zstd"),
        change(zstd=body()["zstd"][:3]),
        change(zstd=b"".join(body()["zstd"])),
        change(widths=[32] * 3),
        change(widths=[3, 32, 32, 32]),
        change(widths=[32, 64, 32, 32]),
        change(widths=[32.0] * 4),
        change(widths=[True, 32, 32, 32]),
        change(widths="x"),
        {**body(coding="f16d", values=[1, 2, 3]), "widths": [2, 24, 2, 2]},  # float16 bits fit 16
        change(step=0.25),
        change(counter_step=4),
        {k: v for k, v in body(coding="lat", values=[1, 2, 3]).items() if k != "step"},
        {k: v for k, v in body(ccoding="lat").items() if k != "counter_step"},
    ],
    "bad_shape": [
        change(shape=s) for s in ([P, F + 1], [F, P], [P], "x", None, [P, F, 1], [P * 2, F], [float(P), float(F)])
    ],
    "wrong_initial": [body(init=bytes(16)), body(init=fingerprint(theta0_of() + 1)), body(init=INIT[:15])],
    "bad_dtype": [
        change(values="f64"),
        change(values=7),
        change(values=None),
        change(counters="i64"),
        change(counters=["i32z"]),
    ],
    "bad_payload ": [
        body(coding="lat", values=[1, 2, 3], step=s)
        for s in (0.1, 2.0, 2.0**-61, float("nan"), float("inf"), -0.25, 1, None, "0.25")
    ]
    + [body(ccoding="lat", cstep=c) for c in (0, 2**20 + 1, True, 1.5, None, -4)],
    "oversize_decompressed": [change(rows=10**9), change(rows=2**62)],
    "bad_payload  ": [OVER],
    "bad_compression": [
        body(blob=b""),
        body(blob=zstd(RAW3)[:-5]),
        body(blob=zstd(RAW3 + b"\0")),
        body(blob=zstd(RAW3, write_content_size=False)),
        body(blob=zstd(RAW3) + b"\0"),
        body(blob=zstd(RAW3)[:-1] + bytes([zstd(RAW3)[-1] ^ 1])),  # the checksum
        body(blob=rle(len(RAW3), len(RAW3), window_log=26)),  # a window beyond 32 MiB
        body(blob=rle(2**20, len(RAW3))),
        body(blob=rle(2**30, 2**30)),
        body(blob=rle(2**30, None)),
        body(blob=rle(len(RAW3), len(RAW3), checksum=False)),  # a frame without a checksum
        body(blob=zstd(RAW3, write_checksum=False)),
        {**body(counters=(0, 0, 0)), "zstd": body(counters=(0, 0, 0))["zstd"][:3] + [zstd(b"")]},  # w 0: b""
        change(widths=[2, 32, 32, 32]),  # sound frames, of the widths the sender chose, not of these
    ],
    "index_order": [
        body(rows=[0, 0, 3], values=[0] * 6, counters=[0] * 6),
        body(rows=[-1, 1, 3], values=[0] * 6, counters=[0] * 6),
        body(gaps_blob=ZEROS),
    ],  # a gap of 0
    "index_range": [
        body(idx=[1, 2, N]),
        body(idx=[0, N + 2**20], values=[0, 0], counters=[0, 0]),
        body(idx=[1, 2, 2**32 - 2]),
        body(rows=[2, 1, 3], values=[0] * 6, counters=[0] * 6),
    ],  # a gap "below 0" wraps past P
    "bad_payload   ": [body(coding="lat", values=[0, 2**21 + 1, 0]), body(coding="lat", values=[-(2**21) - 1, 1, 1])],
    "non_finite": [
        body(values=[0.0, np.nan, 1.0]),
        body(values=[np.inf, 0, 0]),
        body(values=[0, 0, -np.inf]),
        body(coding="f16d", values=[np.inf, 0, 0]),
        body(coding="f16d", values=[0, np.nan, 0]),
    ],
}


def test_each_receiver_check_has_its_reason_and_changes_nothing():
    r, before = held()
    for reason, bodies in CASES.items():
        for b in bodies:
            for epoch in (EPOCH, OTHER):  # a new epoch must not restart the replica of a refused message
                bad = {**b, "epoch": epoch} if b.get("epoch") == EPOCH else b
                rejected(reason.strip(), r.decode, frame(bad, version=4), sender=1)
                assert state(r) == before
    rejected("replay", r.decode, frame(body(values=[9, 9, 9]), version=3), sender=1)
    rejected("stale", r.decode, frame(body(), version=2), sender=1)
    rejected("wrong_kind", r.decode, frame({"round": 1}, version=0, kind="status"), sender=1)
    rejected("bad_signature", r.decode, frame(body(), version=4), sender=5)  # agent 1's signature, key names 5
    rejected("wrong_sender", r.decode, frame(body(), version=4, signer=5), sender=5)  # 5 signs "I am 1"
    rejected("wrong_sender", r.decode, frame(change(shape=None), version=4, signer=5), sender=5)  # envelope first
    rejected("wrong_recipient", r.decode, frame(body(), version=4, to=3), sender=1)  # a map for agent 3
    rejected("wrong_recipient", r.decode, frame(body(), version=4, to=None), sender=1)
    rejected("self_sender", r.decode, frame(body(), version=4, sender=2), sender=2)  # claims to be the receiver
    assert state(r) == before
    assert r.decode(frame(body(values=[7, 8, 9]), version=4), sender=1).theta.reshape(-1)[[1, 2, 6]].tolist() == [
        7,
        8,
        9,
    ]


def test_the_checks_come_in_the_documented_order():
    r, before = held()
    pairs = [  # a message failing two checks is refused for the earlier one
        ("bad_payload", change(extra=1, shape=[1, 1]), 4),
        ("bad_shape", change(shape=[1, 1], init=bytes(16)), 4),
        ("wrong_initial", change(init=bytes(16), values="f64"), 4),
        ("bad_dtype", {**body(coding="lat", values=[1, 2, 3], step=2.0), "counters": "i64"}, 4),
        ("bad_payload", {**body(coding="lat", values=[1, 2, 3], step=2.0), "rows": 10**9}, 4),
        ("oversize_decompressed", change(rows=10**9), 2),
        ("bad_payload", OVER, 2),
        ("replay", body(blob=b"junk"), 3),
        ("stale", body(rows=[0, 0, P], values=[0] * 6, counters=[0] * 6), 2),
        (
            "bad_compression",
            body(rows=[0, 0, P], values=[0] * 6, counters=[0] * 6, gaps_blob=zstd(b"\1\0\x40")[:-1]),
            4,
        ),
        ("index_order", body(rows=[0, 0, P], values=[0, np.nan] + [0] * 4, counters=[0] * 6), 4),
        ("index_range", body(idx=[1, 2, N], coding="lat", values=[0, 2**22, 0]), 4),
        ("index_range", body(idx=[1, 2, N], values=[np.nan, 0, 0]), 4),
    ]
    for reason, b, version in pairs:
        rejected(reason, r.decode, frame(b, version=version), sender=1)
    assert state(r) == before


def test_a_zstd_bomb_is_refused_quickly_without_allocating():
    r, before = held()
    bomb = rle(2**30, 2**30)
    assert len(bomb) < 40_000 and zstandard.get_frame_parameters(bomb).content_size == 2**30
    with zstandard.ZstdDecompressor().stream_reader(bomb) as reader:  # it really is a 1 GiB frame of zeros
        assert reader.read(1 << 20) == bytes(1 << 20)
    frames = [frame(body(blob=blob), version=4) for blob in (bomb, rle(2**30, None), rle(2**30, 36))]
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    start = time.perf_counter()
    for data in frames:
        rejected("bad_compression", r.decode, data, sender=1)
    assert time.perf_counter() - start < 1.0
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - peak < 200_000  # KiB: nowhere near 1 GiB
    assert state(r) == before


def test_fuzzed_messages_raise_only_rejected():
    cfg = CodecConfig(lattice_step=1e-3, counter_step=4)
    sender, r = MapSender(Codec(cfg, KEY, 1), initial()), receiver(cfg)
    rng = np.random.default_rng(11)
    theta = theta0_of().reshape(-1) + rng.normal(0, 0.1, N).astype(np.float32)
    sender.advance(message(1, theta, rng.integers(0, 100, N)))
    genuine = [
        sender.encode(2),
        frame(body(), 1),
        frame(body(coding="f16d", values=[1, 2, 3]), 1),
        frame(body(coding="lat", ccoding="lat", values=[1, -2, 3], counters=[1, 2, 3]), 1),
    ]
    junk = [None, -1, 0, 2**62, 2**64 - 1, "x", b"\0" * 16, [P, F], [1], {"a": 1}, 1.5, True, "f16d", "lat", 0.25]
    outcomes: dict[str, int] = {}
    for i in range(2000):
        data, how = genuine[i % len(genuine)], i % 5
        env = peek(data)
        env["version"], b = 1000 + i, env["body"]  # newer than what was applied
        if how == 0:  # flip bytes of the frame
            out = bytearray(frame(b, env["version"]))
            for j in rng.integers(0, len(out), int(rng.integers(1, 4))):
                out[j] ^= int(rng.integers(1, 256))
            data = bytes(out)
        else:
            if how == 1:  # one field := junk
                b[list(b)[int(rng.integers(len(b)))]] = junk[int(rng.integers(len(junk)))]
            elif how == 2:  # flip or cut one section's zstd frame
                s = int(rng.choice([j for j, z in enumerate(b["zstd"]) if z]))
                z = bytearray(b["zstd"][s])
                z[int(rng.integers(len(z)))] ^= int(rng.integers(1, 256))
                b["zstd"][s] = bytes(z[: len(z) - int(rng.integers(0, 2))])
            else:  # change a decompressed section (random, zero or 0xFF bytes); a sound frame of the right size
                s = int(rng.choice([j for j, z in enumerate(b["zstd"]) if z]))
                raw = bytearray(zstandard.ZstdDecompressor().decompress(b["zstd"][s]))
                if s == 0 and b["widths"][0] < 8 and rng.random() < 0.5:  # room for gaps beyond the map
                    raw = bytearray(packed(unpacked(bytes(raw), b["widths"][0], b["rows"]), 8))
                    b["widths"][0] = 8
                for j in rng.integers(0, len(raw), int(rng.integers(1, 4))):
                    if how == 3:
                        raw[j] = int(rng.integers(0, 256))
                    else:  # a run of zero or 0xFF bytes: gaps of 0, huge gaps, NaN exponents
                        run = raw[j : j + int(rng.integers(1, 9))]
                        raw[j : j + len(run)] = bytes([(0, 0xFF)[i // 5 % 2]]) * len(run)
                b["zstd"][s] = zstd(bytes(raw))
            data = frame(b, env["version"])
        try:
            out = r.decode(data, sender=1)
            assert out.theta.shape == (P, F) and torch.isfinite(out.theta).all()
            outcomes["applied"] = outcomes.get("applied", 0) + 1
        except Rejected as err:
            assert err.reason_code in REASONS
            outcomes[err.reason_code] = outcomes.get(err.reason_code, 0) + 1
    assert outcomes.get("bad_signature", 0) > 300 and outcomes.get("applied", 0) > 50, outcomes
    assert {"bad_payload", "bad_compression", "index_order", "index_range", "non_finite", "bad_dtype"} <= set(outcomes)
