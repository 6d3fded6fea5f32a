"""Map messages between a sender and its peers: versions, epochs, acks, receiver states, shadows under loss.

Every message a replica takes must leave it exactly what the doc's rules give (docs/wire-format.md, "Shadows, acks
and budgets"); whatever is lost, duplicated, reordered or restarted, a link that then delivers brings each replica
to the sender's coded map. Messages are read back with tests/wire_doc.py; maps are small and runs seeded.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from codec_cases import (
    EPOCH,
    KEY,
    OTHER,
    F,
    N,
    body,
    frame,
    initial,
    message,
    receiver,
    rejected,
    same_bits,
    state,
    theta0_of,
)
from wire_doc import counter_view, peek, read_map

from transport.codec import Codec, CodecConfig, MapReceiver, MapSender, Rejected
from transport.codec.arrays import Zstd
from transport.codec.maps import entries_of, rows_of
from transport.codec.quantize import lattice_values
from transport.codec.stored import (
    restore_counters,
    restore_values,
    restore_written,
    store_counters,
    store_values,
    store_written,
)
from transport.messages import MapMessage
from udon_common.errors import CheckpointError

pytestmark = pytest.mark.timeout(60)


def test_replays_stale_versions_and_a_new_epoch_that_restarts_from_the_initial_map():
    r = receiver()
    t0 = theta0_of().reshape(-1)
    r.decode(frame(body(idx=[0, 1, 2], values=[1, 2, 3]), version=5), sender=1)
    r.decode(frame(body(idx=[2, 3], values=[4, 5], counters=[1, 1]), version=8), sender=1)
    rejected("replay", r.decode, frame(body(idx=[9], values=[1], counters=[1]), version=8), sender=1)
    rejected("stale", r.decode, frame(body(idx=[9], values=[1], counters=[1]), version=6), sender=1)
    ack = peek(r.ack_for(1))
    assert ack["kind"] == "ack" and ack["version"] == 8
    assert ack["body"] == {"target": 1, "epoch": EPOCH, "life": r.life, "version": 8, "held": [5, 8]}
    out = r.decode(frame(body(idx=[3], values=[6], counters=[2], epoch=OTHER), version=2), sender=1)  # older, new life
    want = t0.copy()
    want[3] = 6
    assert same_bits(out.theta, want) and out.counters.reshape(-1).tolist() == [0, 0, 0, 2] + [0] * (N - 4)
    assert peek(r.ack_for(1))["body"]["held"] == [2] and r.version(1) == 2
    assert r.ack_for(4) is None and r.replica(4) is None and r.senders() == [1]
    for v in range(3, 71):
        r.decode(frame(body(idx=[v], values=[1], counters=[1], epoch=OTHER), version=v), sender=1)
    assert peek(r.ack_for(1))["body"]["held"] == list(range(6, 71))  # the last 65 applied, oldest first


def test_receiver_state_round_trip_with_and_without_the_same_life():
    cfg = CodecConfig(quantize="none")
    sender, r = MapSender(Codec(cfg, KEY, 1), initial()), receiver(cfg)
    cs = Codec(cfg, KEY, 1)
    theta = theta0_of().reshape(-1) + 1
    for v in (1, 2):
        theta[v * 10 : v * 10 + 20] += v
        sender.advance(message(v, theta, np.ones(N)))
        r.decode(sender.encode(2), sender=1)
        sender.on_ack(cs.open(r.ack_for(1), sender=2))
    saved = r.state_dict()
    kept = receiver(cfg)
    kept.load_state_dict(saved, same_life=True)
    assert state(kept) == state(r) and kept.life == r.life
    theta[:5] = 9
    sender.advance(message(3, theta, np.ones(N)))
    data = sender.encode(2)
    # rows 0-2 only (entries 0-4 changed, row 2 goes whole): what the acks said it holds is not sent again...
    assert read_map(data)[1].tolist() == [0, 1, 2, 3, 4, 5]
    assert same_bits(kept.decode(data, sender=1).theta, theta)  # ... and the restored replica has it
    rejected("replay", kept.decode, data, sender=1)
    killed = receiver(cfg)
    killed.load_state_dict(saved, same_life=False)  # it may lack what it acked: a new life, no replica
    assert killed.life != saved["life"] and killed.senders() == [] and killed.version(1) == 0
    r.load_state_dict(saved, same_life=False)  # also on an object that was used: a new life
    assert r.life != saved["life"] and r.senders() == []
    killed.decode(sender.encode(2, np.array([0])), sender=1)  # it holds row 0 only; its ack names its life
    sender.on_ack(cs.open(killed.ack_for(1), sender=2))
    assert sender.owed(2).idx.size == N - F  # every entry but row 0's differs from the initial map
    sender.advance(message(4, theta, np.ones(N)))
    killed.decode(sender.encode(2), sender=1)
    assert same_bits(killed.replica(1).theta, theta)
    bad = {**saved, "replicas": {1: {**saved["replicas"][1], "values": {"raw": bytes(4 * (N + 1))}}}}
    with pytest.raises(CheckpointError):
        receiver(cfg).load_state_dict(bad)


@pytest.mark.parametrize("quantize", ["lattice", "fp16", "none"])
def test_a_stored_replica_is_exact_and_small_on_the_lattice(quantize):
    """A checkpoint keeps replicas as lattice codes (transport/codec/stored.py): bit for bit, whatever the coding
    that wrote them, and a lattice replica of a large map in a fraction of its float32 bytes."""
    rows = 4096
    t0 = np.random.default_rng(5).normal(0, 1e-2, (rows, F)).astype(np.float32)
    init = MapMessage(1, 0, torch.from_numpy(t0.copy()), torch.zeros((rows, F), dtype=torch.int32))
    cfg = CodecConfig(quantize=quantize)
    cs = Codec(cfg, KEY, 1)
    sender, r = MapSender(cs, init), receiver(cfg, init)
    theta, counts = t0.copy(), np.zeros((rows, F), np.int32)
    rng = np.random.default_rng(6)
    for v in (1, 2, 3):
        hit = rng.choice(rows, rows // 3, replace=False)
        theta[hit] += rng.normal(0, 0.5, (hit.size, F)).astype(np.float32)
        counts[hit] += rng.integers(1, 200, (hit.size, F), dtype=np.int32)
        sender.advance(message(v, theta, counts, shape=(rows, F)))
        r.decode(sender.encode(2), sender=1)
        sender.on_ack(cs.open(r.ack_for(1), sender=2))
    saved = r.state_dict()
    restored = receiver(cfg, init)
    restored.load_state_dict(saved)
    assert state(restored) == state(r)
    assert same_bits(restored.stored_replica(saved, 1).theta, r.replica(1).theta)
    stored = saved["replicas"][1]
    size = len(stored["counters"]) + sum(len(v) for v in stored["values"].values() if isinstance(v, bytes))
    if quantize == "lattice":
        assert stored["values"]["n_off"] == 0 and size < 0.15 * 8 * rows * F  # float32 theta + int32 counters
    damaged = {**stored, "values": {**stored["values"], "codes" if quantize == "lattice" else "raw": b"\0" * 9}}
    if quantize != "lattice" and "raw" not in stored["values"]:
        damaged = {**stored, "values": {**stored["values"], "off_values": b"\0" * 9}}
    with pytest.raises(CheckpointError):
        receiver(cfg, init).load_state_dict({**saved, "replicas": {1: damaged}})
    legacy = {
        **saved,
        "replicas": {
            1: {k: v for k, v in stored.items() if k not in ("values", "counters")}
            | {"theta": r.replica(1).theta, "counters": r.replica(1).counters}
        },
    }
    old = receiver(cfg, init)
    old.load_state_dict(legacy)  # checkpoint version 1 kept float32 tensors
    assert state(old) == state(r)


def pair(cfg: CodecConfig) -> tuple[Codec, MapSender, MapReceiver]:
    cs = Codec(cfg, KEY, 1)
    return cs, MapSender(cs, initial()), receiver(cfg)


def exchange(sender: MapSender, cs: Codec, r: MapReceiver, version: int, theta, *, ack: bool = True) -> bytes:
    """Version ``version`` of ``theta`` (counters 0) to ``r``, which applies it, and (``ack``) its ack back."""
    sender.advance(message(version, theta, np.zeros(N)))
    data = sender.encode(2)
    r.decode(data, sender=1)
    if ack:
        assert sender.on_ack(cs.open(r.ack_for(1), sender=2))
    return data


def test_an_applied_message_that_the_sender_forgot_is_sent_again():
    cs, sender, r = pair(CodecConfig(quantize="none", pending_versions=2))
    x, y = theta0_of().reshape(-1), theta0_of().reshape(-1)
    x[0], y[0] = 1.0, 2.0
    exchange(sender, cs, r, 1, x)  # the peer holds x[0], and the sender knows it
    exchange(sender, cs, r, 2, y, ack=False)  # the peer holds y[0]; the ack is lost
    x[9] = y[9] = 3.0
    sender.advance(message(3, y, np.zeros(N)))
    sender.encode(2)  # lost
    exchange(sender, cs, r, 4, x)  # x[0] again: not owed; version 2 falls out of the window of 2
    assert r.replica(1).theta.reshape(-1)[0] == 2.0 and 0 in sender.owed(2).idx  # so entry 0 is owed
    exchange(sender, cs, r, 5, x)
    assert same_bits(r.replica(1).theta, sender.theta) and sender.owed(2).idx.size == 0


def test_shadow_changes_count_only_the_acks_that_change_what_a_peer_holds():
    cs, sender, r = pair(CodecConfig())
    x = theta0_of().reshape(-1)
    x[0] = 1.0
    assert sender.shadow_changes(2) == 0  # a peer never heard
    exchange(sender, cs, r, 1, x)  # its first ack: the peer's life adopted, version 1 taken
    first = sender.shadow_changes(2)
    assert first == 1  # one change (version 1), not a new life as well
    sender.on_ack(cs.open(r.ack_for(1), sender=2))  # the same ack again: nothing left to take
    assert sender.shadow_changes(2) == first
    x[1] = 2.0
    exchange(sender, cs, r, 2, x)
    assert sender.shadow_changes(2) == first + 1


def test_a_late_copy_that_reaches_a_restarted_receiver_first_is_corrected():
    cfg = CodecConfig(quantize="none")
    cs, sender, r = pair(cfg)
    t0, y = theta0_of().reshape(-1), theta0_of().reshape(-1)
    y[0] = 2.0
    late = exchange(sender, cs, r, 1, y)
    exchange(sender, cs, r, 2, t0)  # entry 0 back at the initial map; acked
    assert sender.owed(2).idx.size == 0
    fresh = receiver(cfg)  # the peer restarts without its replica, and a late copy of version 1 comes first
    fresh.decode(late, sender=1)
    assert sender.on_ack(cs.open(fresh.ack_for(1), sender=2))  # a new life: its shadow is the initial map ...
    assert sender.owed(2).idx.tolist() == [0, 1]  # ... our map there, but the late copy (row 0) may have reached it
    exchange(sender, cs, fresh, 3, t0)
    assert same_bits(fresh.replica(1).theta, t0) and sender.owed(2).idx.size == 0


SCHEDULES = {  # quantize, lattice step, counter step, pending versions, budget (share of the owed entries sent)
    "exact": ("none", 0.2, 32, 64, None),
    "fp16-budget": ("fp16", 0.2, 32, 64, 0.3),
    "lattice": ("lattice", 0.2, 32, 64, None),
    "lattice-budget-short-window": ("lattice", 0.05, 4, 3, 0.4),
    "exact-short-window": ("none", 0.2, 32, 2, None),
}


@pytest.mark.parametrize("backend", ["numpy", "cpp"])  # the sender's passes: numpy, or entries_cpu.cpp's
@pytest.mark.parametrize("name", SCHEDULES)
def test_any_loss_reordering_or_duplication_never_corrupts_a_replica(name, backend):
    quantize, step, cstep, pending, share = SCHEDULES[name]
    cfg = CodecConfig(quantize=quantize, lattice_step=step, counter_step=cstep, pending_versions=pending)
    rng = np.random.default_rng(sorted(SCHEDULES).index(name))
    tick = [1.7e9]
    clock = lambda: tick[0]  # noqa: E731 - a shared simulated clock: restarted codecs keep seq increasing
    t0 = theta0_of().reshape(-1)
    cs = Codec(cfg, KEY, 1, clock=clock)
    sender = MapSender(cs, initial(), backend=backend)
    peers = {p: MapReceiver(Codec(cfg, KEY, p, clock=clock), initial()) for p in (2, 3)}
    model: dict[int, list | None] = dict.fromkeys(peers)  # what each replica must be: [epoch, version, theta, u]
    sent, flight, history = {}, [], [t0.copy(), t0.copy()]
    theta, counters = t0.copy(), np.zeros(N, np.int64)
    s = cstep if quantize == "lattice" else 1

    def post(data: bytes, dst: int, now: int) -> None:
        for _ in range(1 + (rng.random() < 0.25)):  # duplicated
            if rng.random() < 0.5:  # lost otherwise
                flight.append((now + int(rng.integers(0, 4)), rng.random(), dst, data))  # delayed: reordered

    def apply(p: int, data: bytes) -> None:
        epoch, v, idx, vals, cnts = sent[data]
        seq, m = peek(data)["seq"], model[p]
        older = m is not None and (v <= m[1] if m[0] == epoch else seq <= m[4])  # another epoch: by seq
        try:
            out = peers[p].decode(data, sender=1)
        except Rejected as err:
            assert older, str(err)
            assert err.reason_code == ("replay" if m[0] == epoch and v == m[1] else "stale")
            return
        assert not older
        if m is None or m[0] != epoch:  # a new epoch: from the initial map
            m = model[p] = [epoch, v, t0.copy(), np.zeros(N, np.int32), seq]
        m[1], m[2][idx], m[3][idx], m[4] = v, vals, cnts, seq
        assert same_bits(out.theta, m[2]) and np.array_equal(out.counters.numpy().reshape(-1), m[3])

    def send(p: int, owed: np.ndarray) -> bytes:  # the rows holding ``owed``, whole
        rows = rows_of(owed, F)[0]
        data = sender.encode(p, rows)
        idx = entries_of(rows, F)
        assert np.array_equal(read_map(data)[1], idx)
        sent[data] = (sender.epoch, sender.version, idx, sender.theta[idx].copy(), counter_view(counters, s)[idx])
        return data

    version, sender_of = 0, {}  # ack bytes -> the receiver that wrote them
    for now in range(1, 61):
        tick[0] += 1.0
        version += 1
        moved = rng.random(N) < 0.2
        theta[moved] += rng.normal(0, 0.1, moved.sum()).astype(np.float32)
        back = rng.random(N) < 0.1
        theta[back] = history[-2][back]  # exact reverts: an entry back at a value the peer held before
        counters[moved] += rng.integers(1, 40, moved.sum())
        history.append(theta.copy())
        sender.advance(message(version, theta, counters))
        for p in peers:
            owed = sender.owed(p).idx
            idx = owed if share is None else np.sort(rng.choice(owed, int(share * owed.size), replace=False))
            post(send(p, idx), p, now)
        if now == 30:  # the sender restarts: a new epoch; its versions go on
            cs = Codec(cfg, KEY, 1, clock=clock)
            sender = MapSender(cs, initial(), backend=backend)
        if rng.random() < 0.05:  # a receiver restarts without its replicas: a new life
            p = int(rng.choice(list(peers)))
            peers[p], model[p] = MapReceiver(Codec(cfg, KEY, p, clock=clock), initial()), None
        due = sorted(f for f in flight if f[0] <= now)
        flight[:] = [f for f in flight if f[0] > now]
        for _, _, dst, data in due:
            if dst != 1:
                apply(dst, data)
                continue
            try:  # an ack reaches the sender: only duplicates and older ones are refused
                sender.on_ack(cs.open(data, sender=sender_of[data]))
            except Rejected as err:
                assert err.reason_code in ("replay", "stale"), str(err)
        for p, r in peers.items():  # every round, each receiver acks what it holds
            if (a := r.ack_for(1)) is not None:
                sender_of[a] = p
                post(a, 1, now)
    # then a link that delivers: each peer's copy reaches the sender's coded map, and then nothing is owed
    for p, r in peers.items():
        for _ in range(3 if share is None else 40):
            tick[0] += 1.0
            version += 1
            sender.advance(message(version, theta, counters))
            owed = sender.owed(p).idx
            if owed.size == 0:
                break
            apply(p, send(p, owed if share is None else owed[: max(1, int(share * owed.size))]))
            sender.on_ack(cs.open(r.ack_for(1), sender=p))
        assert owed.size == 0, (p, owed.size)
        rep = r.replica(1)
        assert rep is not None and same_bits(rep.theta, sender.theta), (
            p,
            np.flatnonzero(rep.theta.numpy().reshape(-1) != sender.theta),
        )
        assert np.array_equal(rep.counters.numpy().reshape(-1), counter_view(counters, s))


def test_stored_values_keep_the_few_entries_off_the_lattice_as_float32():
    zstd = Zstd(3)
    t0 = np.random.default_rng(7).normal(0, 1e-2, 10_000).astype(np.float32)
    step = np.float32(0.2)
    codes = np.random.default_rng(8).integers(-3, 4, t0.size).astype(np.int32)
    theta = lattice_values(t0, codes, step)
    theta[[3, 500, 9_999]] = [0.123, -7.5, 1e-30]  # a bound clipped them, or an fp16 sender wrote them
    record = store_values(t0, theta, step, zstd)
    assert record["n_off"] == 3 and same_bits(restore_values(record, t0, zstd), theta)
    theta[:4000] += 0.01  # mostly off the lattice: the float32 array as it is
    assert "raw" in store_values(t0, theta, step, zstd) and same_bits(
        restore_values(store_values(t0, theta, step, zstd), t0, zstd), theta
    )
    counts = np.random.default_rng(9).integers(0, 5000, t0.size).astype(np.int32)
    assert np.array_equal(restore_counters(store_counters(counts, zstd), t0.size, zstd), counts)
    with pytest.raises(CheckpointError):
        restore_values({**record, "off_idx": zstd.compress(np.full(3, 10_000, "<u4").tobytes())}, t0, zstd)
    with pytest.raises(CheckpointError):
        restore_counters(store_counters(counts, zstd), t0.size + 1, zstd)
    written = np.random.default_rng(10).integers(0, 2**40, t0.size)  # write versions up to the largest allowed
    assert np.array_equal(restore_written(store_written(written, zstd), t0.size, 2**40, zstd), written)
    with pytest.raises(CheckpointError, match="written after its version"):
        restore_written(store_written(written, zstd), t0.size, 2**39, zstd)


def test_a_map_of_a_previous_epoch_is_stale():
    """A captured map of a sender's previous process (another epoch, sealed before the newest map applied) must not
    restart the replica from it; a new epoch sealed later does (wire-format.md, receiver check 3)."""
    r = receiver()
    old = frame(body(idx=[0], values=[1.0], counters=[1]), version=9)  # epoch EPOCH, sealed first
    r.decode(old, sender=1)
    r.decode(frame(body(idx=[1], values=[2.0], counters=[1], epoch=OTHER), version=1), sender=1)  # it restarted
    rejected("stale", r.decode, old, sender=1)
    restored = receiver()
    restored.load_state_dict(r.state_dict())  # the order survives a checkpoint
    rejected("stale", restored.decode, old, sender=1)
    assert restored.version(1) == 1 and restored.replica(1).theta.reshape(-1)[1] == 2.0
    r.decode(frame(body(idx=[2], values=[3.0], counters=[1], epoch=EPOCH + 1), version=1), sender=1)  # restarted again
    assert r.version(1) == 1 and r.replica(1).theta.reshape(-1).tolist()[:3][2] == 3.0
