"""The peer protocol (udon_mesh.exchange) on its own: members over an in-memory wire, as both drivers use it."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from quadratic_problem import QuadraticProblem

from transport.codec import Codec, CodecConfig, MapSender, Owed
from transport.codec.maps import entries_of, rows_of
from transport.messages import MapMessage
from udon_mesh.consensus.config import ConsensusConfig
from udon_mesh.consensus.factory import make_agent
from udon_mesh.exchange import CONTROL, MAP, Outgoing, PeerProtocol, Weights
from udon_mesh.exchange import protocol as exchange_protocol
from udon_mesh.exchange.budget import (
    GROWTH,
    RANKED_MESSAGES,
    SAMPLES,
    MeasuredBudget,
    PeerView,
    best_rows,
    counter_span,
    edge_budget,
    entry_volumes,
    kth_largest,
    priority,
    row_priorities,
    top,
)
from udon_mesh.exchange.member import Arrival, TeamMember

BACKENDS = ["numpy", "cpp"]  # of the budget's passes (budget.BACKENDS): each must pick the same entries

KEY = b"exchange-test-key-0123456789abcdef"
SHAPE = (512, 2)


def initial() -> MapMessage:
    g = torch.Generator().manual_seed(0)
    return MapMessage(0, 0, torch.randn(*SHAPE, generator=g) * 0.1, torch.zeros(*SHAPE, dtype=torch.int32))


def protocol(agent: int, init: MapMessage, quantize: str = "lattice", budget=None, weights=None) -> PeerProtocol:
    codec = Codec(CodecConfig(quantize=quantize), KEY, agent)  # wall-clock sequence numbers, as the daemons'
    return PeerProtocol(codec, init, (lambda peer: budget), weights)


def version(init: MapMessage, sender: int, v: int) -> MapMessage:
    """Version ``v`` of ``sender``'s map: a random walk away from the initial map, counters growing."""
    g = torch.Generator().manual_seed(100 * sender + v)
    theta = init.theta + 0.3 * v * torch.randn(init.theta.shape, generator=g)
    return MapMessage(sender, v, theta, torch.full(init.theta.shape, 40 * v, dtype=torch.int32))


def deliver(dst: PeerProtocol, src: int, items: list[Outgoing], now: float = 0.0) -> list:
    return [dst.receive(src, out.channel, out.data, now) for out in items]


def coded(p: PeerProtocol) -> np.ndarray:
    """The sender's current map as receivers rebuild it."""
    return p.sender.theta.reshape(SHAPE)


@pytest.mark.parametrize("quantize", ["none", "fp16", "lattice"])
def test_unlimited_messages_bring_the_replica_to_the_senders_map(quantize):
    init = initial()
    a, b = protocol(0, init, quantize), protocol(1, init, quantize)
    for v in range(1, 5):
        sent = a.maps(version(init, 0, v), [1])
        assert [o.channel for o in sent] == [MAP] and a.peer(1).maps_sent == v
        [got] = deliver(b, 0, sent, now=float(v))
        assert np.array_equal(got.message.theta.numpy(), coded(a)) and got.message.version == v
        deliver(a, 1, b.acks([0]))
        assert a.sender.owed(1).idx.size == 0  # nothing owed once the ack arrived
    if quantize == "none":
        assert torch.equal(b.receiver.replica(0).theta, version(init, 0, 4).theta)  # exact
    stats = b.peer(0)
    assert (stats.maps_applied, stats.rejected, stats.last_applied) == (4, 0, 4.0)


def test_a_budget_is_respected_to_the_byte_and_what_is_left_out_comes_later():
    init = initial()
    budget = 400  # the whole map takes ~700 bytes, an empty message ~200
    a, b = protocol(0, init, budget=budget), protocol(1, init)
    target = version(init, 0, 1)
    sizes = []
    for v in range(1, 40):  # the map stays at version 1's values: every round sends more of what is owed
        msg = MapMessage(0, v, target.theta, target.counters)
        sent = a.maps(msg, [1])
        sizes.append(len(sent[0].data))
        deliver(b, 0, sent)
        deliver(a, 1, b.acks([0]))
        if a.sender.owed(1).idx.size == 0:
            break
    assert max(sizes) <= budget and len(sizes) > 3  # several messages, none over the budget
    assert np.array_equal(b.receiver.replica(0).theta.numpy(), coded(a))  # converged to the sender's map


def test_budgeted_messages_of_a_steady_map_take_about_one_encode_each_and_fill_their_budget():
    budget = 3000
    g = torch.Generator().manual_seed(1)
    shape = (16384, 2)  # a map far larger than the budget, so that every message is cut to it
    init = MapMessage(0, 0, torch.randn(*shape, generator=g) * 0.1, torch.zeros(*shape, dtype=torch.int32))
    a = protocol(0, init, budget=budget)
    encodes, encode = [0], a.sender.encode
    a.sender.encode = lambda peer, rows=None: encodes.__setitem__(-1, encodes[-1] + 1) or encode(peer, rows)
    sizes = []
    moved = torch.rand(shape, generator=g) < 0.1  # the same tenth of the entries moves in each version:
    for v in range(1, 7):  # under 0.5 bytes an entry, owed afresh (nothing is acked)
        theta = init.theta + 0.3 * torch.randn(shape, generator=g) * moved
        [out] = a.maps(MapMessage(0, v, theta, torch.full(shape, 40 * v, dtype=torch.int32)), [1])
        sizes.append(len(out.data))
        encodes.append(0)
    assert encodes[0] > 1 and sum(encodes[1:6]) <= 8  # sized by the message before: one encode, now and then two
    assert all(0.95 * budget <= size <= budget for size in sizes), (sizes, encodes)


def test_lost_messages_and_lost_acks_only_delay_convergence():
    init = initial()
    a, b = protocol(0, init, budget=400), protocol(1, init)
    rng = np.random.default_rng(1)
    target = version(init, 0, 3)
    for v in range(1, 400):
        sent = a.maps(MapMessage(0, v, target.theta, target.counters), [1])
        if rng.random() < 0.3:
            deliver(b, 0, sent)
        if rng.random() < 0.3:
            deliver(a, 1, b.acks([0]))
    assert np.array_equal(b.receiver.replica(0).theta.numpy(), coded(a))


def test_a_ranking_serves_a_few_messages_until_either_side_hears_the_other(monkeypatch):
    init = initial()
    weights = Weights(*ConsensusConfig().weight_bounds)
    a, b = protocol(0, init, budget=400, weights=weights), protocol(1, init)
    ranked = []
    monkeypatch.setattr(exchange_protocol, "row_priorities", lambda *args: ranked.append(1) or row_priorities(*args))
    v = 0

    def send() -> list[Outgoing]:
        nonlocal v
        v += 1
        return a.maps(version(init, 0, v), [1])

    for _ in range(RANKED_MESSAGES + 1):  # nothing heard: a ranking per RANKED_MESSAGES messages
        sent = send()
    assert len(ranked) == 2
    deliver(b, 0, sent)
    send()  # b's map is as before, and a has not heard b's ack yet: the same ranking
    assert len(ranked) == 2
    deliver(a, 1, b.acks([0]))  # what b holds changed: ranked afresh
    send()
    assert len(ranked) == 3
    deliver(a, 1, b.maps(version(init, 1, 1), [0]))  # a new map of b: its weights and target moved
    send()
    assert len(ranked) == 4


def test_a_kept_ranking_of_a_peer_owed_little_gives_way_when_it_is_owed_more():
    init = initial()
    a = protocol(0, init, budget=400)
    theta = init.theta.clone()
    theta[:3] += 0.6  # three rows owed: a message far below its budget
    a.maps(MapMessage(0, 1, theta, init.counters), [1])
    [out] = a.maps(version(init, 0, 2), [1])  # every row owed now: the kept three would leave it nearly empty
    assert a.sender.last_entries > 2 * 3 and 0.95 * 400 <= len(out.data) <= 400


def test_a_message_that_runs_out_of_kept_rows_is_ranked_again_at_once():
    g = torch.Generator().manual_seed(2)
    shape = (16384, 2)
    init = MapMessage(0, 0, torch.randn(*shape, generator=g) * 0.1, torch.zeros(*shape, dtype=torch.int32))
    a = protocol(0, init, budget=3000)
    counters = torch.full(shape, 40, dtype=torch.int32)
    kept = []
    for v in range(1, RANKED_MESSAGES + 2):  # random moves; the first ranking keeps every row, the next a cut
        a.maps(MapMessage(0, v, init.theta + 0.5 * torch.randn(shape, generator=g), counters), [1])
        kept.append(a._rankings[1].ranking.rows.size)
    assert kept[0] == shape[0] and kept[-1] < shape[0] / 4
    step = CodecConfig().lattice_step  # every entry one lattice step off: far more rows fit the budget now
    [out] = a.maps(MapMessage(0, RANKED_MESSAGES + 2, init.theta + step, counters), [1])
    assert a.sender.last_entries > 2 * 2 * kept[-1] and 0.95 * 3000 <= len(out.data) <= 3000  # not the kept rows


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_best_rows_of_a_ranking_hold_the_top_rows_of_all_whatever_the_ties(backend):
    rng = np.random.default_rng(3)
    rows = np.sort(rng.choice(10_000, 4_000, replace=False)).astype(np.int64)
    prio = rng.integers(0, 6, rows.size).astype(np.float32)  # few values: many ties at any cut
    for keep in (1, 50, 700, 3_999, 4_000):
        best = best_rows(rows, prio, 0, keep, backend)
        assert keep <= best.rows.size and np.isin(best.rows, rows).all()
        assert np.array_equal(best.prio, prio[np.isin(rows, best.rows)])  # each row's own priority, in order
        for k in {1, keep // 2, keep}:
            assert np.array_equal(top(best.rows, best.prio, max(k, 1)), top(rows, prio, max(k, 1)))


def test_the_kept_span_of_what_a_peer_holds_follows_its_acks_and_its_maps():
    """Eq. 5's span for our counters as the peer holds them is kept between messages (PeerProtocol._held_spans):
    after every lost or delivered map and ack, in either direction, it must be the span of the arrays now."""
    init, weights = initial(), Weights(1e-7, 1e-4)
    a, b = protocol(0, init, budget=600, weights=weights), protocol(1, init, budget=600, weights=weights)
    rng, spans = np.random.default_rng(3), set()
    for v in range(1, 60):
        mine, theirs = version(init, 0, v), version(init, 1, v)
        theirs.counters[: 8 * v] += 7 * v  # the peer's counters grow unevenly, so their span moves
        for src, dst, msg in ((a, b, mine), (b, a, theirs)):
            now = counter_span(a.sender.held_counters(1), a.receiver.counters(1))  # what a's next message must use
            sent = src.maps(MapMessage(msg.sender, v, msg.theta, msg.counters), [1 - msg.sender])
            if src is a:
                assert a._held_spans[1][2] == now, v
                spans.add(now)
            if rng.random() < 0.5:
                deliver(dst, msg.sender, sent)
            if rng.random() < 0.5:
                deliver(src, 1 - msg.sender, dst.acks([msg.sender]))
    assert len(spans) > 10  # acks and maps did move it


def test_the_budget_sends_first_where_the_receiver_is_uncertain_and_the_sender_is_not():
    init = initial()
    weights = Weights(1e-7, 1e-4)
    a, b = protocol(0, init, budget=400, weights=weights), protocol(1, init)
    b_map = MapMessage(1, 1, init.theta.clone(), torch.zeros(*SHAPE, dtype=torch.int32))
    b_map.counters[:256] = 3000  # the receiver observed the first half well (better than a: Eq. 5 is relative)
    deliver(a, 1, b.maps(b_map, [0]))  # a learns b's counters
    mine = version(init, 0, 1)
    sent = a.maps(MapMessage(0, 1, mine.theta, torch.full(SHAPE, 1000, dtype=torch.int32)), [1])
    [got] = deliver(b, 0, sent)
    changed = np.flatnonzero((got.message.theta != init.theta).any(dim=1).numpy())
    assert changed.size > 0 and (changed >= 256).mean() > 0.9  # rows b is uncertain about come first


def test_entries_that_cover_more_of_the_scene_go_first():
    """v_e = 1 / (rows of its level), 1 at the smallest level: an entry of a 64-row level covers 7x the scene of one
    of a 448-row level, so with equal changes and counters the budget sends the coarse level first."""
    assert entry_volumes([2, 4], 2).tolist() == [1, 1, 1, 1, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5]
    with pytest.raises(ValueError):
        entry_volumes([0, 4], 2)
    init = initial()
    codec = Codec(CodecConfig(), KEY, 0)
    a = PeerProtocol(codec, init, lambda peer: 400, volume=entry_volumes([64, 448], SHAPE[1]))
    b = protocol(1, init)
    signs = torch.randint(0, 2, SHAPE, generator=torch.Generator().manual_seed(3)) * 2 - 1
    theta = init.theta + 0.4 * signs  # every entry moves as far (two lattice steps), in random directions
    [got] = deliver(b, 0, a.maps(MapMessage(0, 1, theta, torch.full(SHAPE, 100, dtype=torch.int32)), [1]))
    changed = set(np.flatnonzero((got.message.theta != init.theta).any(dim=1).numpy()).tolist())
    assert 0 < len(changed) < SHAPE[0] and (max(changed) < 64 or set(range(64)) <= changed)  # the 64-row level first


def test_a_budget_sends_whole_rows_ranked_by_their_entries_summed_priorities():
    idx = np.array([0, 1, 2, 5, 6, 7], np.int64)  # rows 0 (both), 1 (feature 0), 2 (feature 1), 3 (both)
    rows, prio = rows_of(idx, 2, np.array([1, 2, 4, 3, 0.5, 0.5], np.float32))
    assert rows.tolist() == [0, 1, 2, 3] and prio.tolist() == [3, 4, 3, 1]
    assert rows_of(idx, 2)[1] is None and rows_of(idx, 1)[0].tolist() == idx.tolist()
    assert entries_of(top(rows, prio, 2), 2).tolist() == [0, 1, 2, 3]  # rows 1 and 0 (the tie to the lower row)
    init = initial()
    a, b = protocol(0, init, budget=400), protocol(1, init)
    theta = init.theta.clone()
    theta[:, 0] += 0.6 + torch.rand(SHAPE[0], generator=torch.Generator().manual_seed(0))  # only feature 0
    # moves (by amounts zstd cannot fold into a few bytes): a row goes whole all the same, its entries share a gap
    [got] = deliver(b, 0, a.maps(MapMessage(0, 1, theta, torch.full(SHAPE, 100, dtype=torch.int32)), [1]))
    deliver(a, 1, b.acks([0]))
    held = a.sender.owed(1, distance=False).idx  # still owed: every entry of the rows that did not fit
    sent = np.setdiff1d(np.arange(init.theta.numel()), held)
    assert 0 < sent.size < init.theta.numel() and np.array_equal(sent[0::2] + 1, sent[1::2])  # pairs of a row
    counters = got.message.counters.numpy().reshape(-1)
    assert (counters[sent] > 0).all() and not counters[held].any()  # the receiver holds exactly those rows


@pytest.mark.parametrize("backend", BACKENDS)
def test_top_takes_the_highest_priorities_and_breaks_ties_by_the_lower_index(backend):
    rng = np.random.default_rng(5)
    idx = np.sort(rng.choice(10_000, 3_000, replace=False)).astype(np.int64)
    prio = rng.integers(0, 7, idx.size).astype(np.float32) * np.float32(0.2)  # few distinct values: many ties
    ranked = np.lexsort((idx, -prio))  # the reference: priority descending, then index ascending
    for k in (0, 1, 2, 17, 431, 1_500, 2_999, 3_000, 4_000):
        assert top(idx, prio, k, backend).tolist() == np.sort(idx[ranked[:k]]).tolist(), k
    assert top(idx, None, 5, backend).tolist() == idx[:5].tolist()  # no priority: in index order


@pytest.mark.parametrize("heard", [True, False])
@pytest.mark.parametrize("weighs", [True, False])
@pytest.mark.parametrize("scaled", [True, False])
def test_both_backends_give_the_same_priorities(heard, weighs, scaled):
    rng = np.random.default_rng(7)
    n = 40_000
    idx = np.sort(rng.choice(n, n // 3, replace=False)).astype(np.int64)
    step = np.float32(0.2)
    theta = rng.integers(-30, 30, n).astype(np.float32) * step  # ours now
    held = theta[idx] - rng.integers(-3, 4, idx.size).astype(np.float32) * step  # what the peer holds of ours
    owed = Owed(idx, np.abs(theta[idx] - held), held)
    ours = rng.integers(0, 5_000, n).astype(np.int32)
    view = PeerView(
        ours,
        theta,
        np.maximum(ours - rng.integers(0, 500, n), 0).astype(np.int32),  # our counters as the peer holds them
        rng.integers(0, 300, n).astype(np.int32) if heard else None,
        rng.normal(0, 1, n).astype(np.float32),  # the peer's map
    )
    volume = entry_volumes([4920, 35000, 5085], 2)[:n] if scaled else None
    weights = Weights(0.1, 1.0) if weighs else None
    got = [priority(owed, weights, view, volume, backend) for backend in ("numpy", "cpp")]
    assert got[0].dtype == got[1].dtype == np.float32 and np.array_equal(got[0].view(np.uint32), got[1].view(np.uint32))
    assert (got[0] > 0).mean() > 0.5  # not a degenerate case


@pytest.mark.parametrize("heard", [True, False])
@pytest.mark.parametrize("weighs", [True, False])
@pytest.mark.parametrize("quantize", ["lattice", "none"])
def test_the_one_pass_row_priorities_are_the_owed_entries_priorities_summed(heard, weighs, quantize):
    """row_priorities (budget_cpu.cpp, one pass, lattice values) against owed -> priority -> rows_of (numpy), bit
    for bit, with part of the map acked, entries of forgotten messages unsure, and an fp32 sender (the reference)."""
    rng = np.random.default_rng(11)
    init = initial()
    sender = MapSender(Codec(CodecConfig(quantize=quantize, pending_versions=1), KEY, 0), init)
    peer = PeerProtocol(Codec(CodecConfig(quantize=quantize), KEY, 1), init)
    acks = Codec(CodecConfig(quantize=quantize), KEY, 0)
    targets = [version(init, 0, v) for v in (1, 2, 3)]
    for target in targets:
        target.counters[rng.random(SHAPE) < 0.3] = 0
    still = torch.from_numpy(rng.random(SHAPE[0]) < 0.7)  # a third of the rows move on from v2 to v3
    targets[2].theta[still], targets[2].counters[still] = targets[1].theta[still], targets[1].counters[still]
    for v, target in enumerate(targets, 1):  # v1 is forgotten unacked (window 1): its entries unsure; v2 acked
        sender.advance(target)
        if v < 3:
            data = sender.encode(1, np.sort(rng.choice(SHAPE[0], 200, replace=False)))
            if v == 2:
                peer.receive(0, MAP, data, 0.0)
                sender.on_ack(acks.open(peer.acks([0])[0].data, sender=1))
    ours = target.counters.numpy().reshape(-1)
    view = PeerView(
        ours,
        sender.theta,
        sender.held_counters(1),
        rng.integers(0, 300, ours.size).astype(np.int32) if heard else None,
        rng.normal(0, 0.1, ours.size).astype(np.float32),
    )
    weights, volume = (Weights(0.1, 1.0) if weighs else None), entry_volumes([128, 384], SHAPE[1])
    rows, prio, n = row_priorities(sender, 1, weights, view, volume, "cpp")
    owed = sender.owed(1)
    want_rows, want = rows_of(owed.idx, SHAPE[1], priority(owed, weights, view, volume, "numpy"), "numpy")
    assert n == owed.idx.size and 0 < rows.size < SHAPE[0] and np.array_equal(rows, want_rows)
    assert prio.dtype == np.float32 and np.array_equal(prio.view(np.uint32), want.view(np.uint32))


def test_the_priority_is_how_far_the_peers_target_moves():
    """Eq. (7) at the peer: c = s theta_ours + (1 - s) theta_peer with s = W_ji / (W_ij + W_ji) of our counters as
    it holds them; an entry's priority is how far c moves when the peer takes our value and counter there."""
    beta = Weights(0.1, 1.0)
    idx = np.array([0, 1, 2], np.int64)
    theta = np.array([1.0, 0.0, 1.0], np.float32)  # ours now
    held = np.array([1.0, 0.0, 0.0], np.float32)  # the peer holds: entry 0 same value, 1 same, 2 older value
    ours = np.array([10, 10, 10, 0], np.int32)  # we observed entries 0-2 ten times
    held_u = np.array([0, 10, 10, 0], np.int32)  # ... it knows that for entries 1 and 2 only
    theirs = np.zeros(4, np.int32)  # it observed nothing
    peer = np.array([0.0, 0.0, 0.0, 0.0], np.float32)  # its map is 0 everywhere
    view = PeerView(ours, np.array([1.0, 0.0, 1.0, 0.0], np.float32), held_u, theirs, peer)
    owed = Owed(idx, np.abs(theta - held), held)
    for backend in BACKENDS:
        p = priority(owed, beta, view, None, backend)
        s_full, s_half = 1.0 / 1.1, 0.5  # shares of u = 10 against 0 (eps from the extremes 0 and 10), 0 against 0
        assert np.allclose(p, [s_full - s_half, 0.0, s_full], atol=1e-6), backend  # counter only; nothing; value


@pytest.mark.parametrize("top", [200, 2**23 - 1, 2**23 + 1, 2**30])
def test_the_span_of_summed_counters_is_the_float32_sums_range(top):
    rng = np.random.default_rng(7)
    ours, theirs = (rng.integers(0, top, 100_003).astype(np.int32) for _ in range(2))  # an odd length: a tail
    ours[5], theirs[9] = top - 1, top - 1  # where float32 rounds the sums (from 2^24 up), the range is of the sums
    for mine, other in ((ours, theirs), (ours, None), (-ours, theirs)):  # unheard: zeros; negative: the float pass
        sums = torch.from_numpy(mine).float() + (0 if other is None else torch.from_numpy(other).float())
        lo, hi = torch.aminmax(sums)
        assert counter_span(mine, other, backend="cpp") == (float(lo), float(hi))


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_kth_largest_priority_is_exact_whichever_way_its_guess_falls(backend):
    rng = np.random.default_rng(6)
    n = 300_000  # above the sample size: the guess comes from every stride-th entry
    stride = n // SAMPLES
    smooth = rng.random(n).astype(np.float32)  # distinct values: the guess lies below, a small partition
    tied = rng.integers(0, 5, n).astype(np.float32)  # few values: the guess is the answer
    skewed = np.zeros(n, np.float32)
    skewed[::stride] = 1.0  # the sample sees only ones: a guess above the answer, the full partition
    hidden = np.zeros(n, np.float32)
    hidden[1::stride] = 1.0  # the sample sees only zeros: both guesses below the answer, the entries above them
    idx = np.arange(n, dtype=np.int64) * 3
    for prio in (smooth, tied, skewed, hidden):
        ranked = np.lexsort((idx, -prio))
        for k in (1, 2, 1_000, 75_000, 75_001, 200_000, n):
            assert kth_largest(prio, k, backend=backend) == np.sort(prio)[n - k], k
            assert np.array_equal(top(idx, prio, k, backend), np.sort(idx[ranked[:k]])), k  # each way, the top k


def test_a_restarted_receiver_gets_the_whole_map_again():
    init = initial()
    a, b = protocol(0, init), protocol(1, init)
    deliver(b, 0, a.maps(version(init, 0, 1), [1]))
    deliver(a, 1, b.acks([0]))
    assert a.sender.owed(1).idx.size == 0
    fresh = protocol(1, init)  # b restarted without its replica: a new life
    deliver(fresh, 0, a.maps(version(init, 0, 2), [1]))
    deliver(a, 1, fresh.acks([0]))  # its ack names the new life: a starts its shadow of b afresh
    deliver(fresh, 0, a.maps(version(init, 0, 3), [1]))
    assert np.array_equal(fresh.receiver.replica(0).theta.numpy(), coded(a))


def test_bad_bytes_are_counted_rejections_that_change_nothing():
    init = initial()
    a, b = protocol(0, init), protocol(1, init)
    good = a.maps(version(init, 0, 1), [1])[0].data
    seen = []
    for data, channel in ((good[:-1] + bytes([good[-1] ^ 1]), MAP), (b"junk", CONTROL), (good, CONTROL)):
        result = b.receive(0, channel, data, 0.0)
        seen.append((result.rejection.reason_code, result.first))
        assert result.message is None
    assert seen == [("bad_signature", True), ("truncated", True), ("wrong_kind", True)]
    assert b.peer(0).rejected == 3 and b.receiver.version(0) == 0
    assert b.receive(0, MAP, good, 0.0).message is not None  # the genuine message still applies


def test_state_dict_round_trip_keeps_replicas_and_counters():
    init = initial()
    a, b = protocol(0, init), protocol(1, init)
    deliver(b, 0, a.maps(version(init, 0, 1), [1]))
    resumed = protocol(1, init)
    resumed.load_state_dict(b.state_dict(), clean=True)
    assert resumed.receiver.version(0) == 1 and resumed.peer(0).maps_applied == 1
    assert resumed.receiver.life == b.receiver.life
    assert torch.equal(resumed.receiver.replica(0).theta, b.receiver.replica(0).theta)
    killed = protocol(1, init)
    killed.load_state_dict(b.state_dict(), clean=False)  # it may lack what it acked: a new life, no replicas
    assert killed.receiver.life != b.receiver.life and killed.receiver.senders() == []


def test_a_measured_budget_follows_what_the_edge_carries():
    edge = MeasuredBudget(floor=300, ceiling=100_000)
    assert edge.next(0, 0.0, 1.0) is None and edge.next(0, 5_000.0, 1.0) is None  # keeping up: unlimited
    assert edge.next(1, 0.0, 1.0) is None  # behind, but nothing confirmed yet (a cut link): no rate to go by
    assert edge.next(2, 32_000.0, 0.5) == 12_800  # behind: 80 % of what the confirmed rate carries in a round
    assert edge.next(3, 32_000.0, 0.5) == int(0.7 * 12_800)  # still behind at that size: at least 30 % less
    sizes = [edge.next(3, 32_000.0, 0.5) for _ in range(3)]  # keeping up again: it grows to find the link's rate
    assert sizes == sorted(sizes) and sizes[0] == int(0.7 * 12_800 * GROWTH) + 1
    assert edge.next(4, 1.0, 0.5) == 300  # never below the smallest message
    while (b := edge.next(4, 1.0, 0.5)) is not None:  # a link that keeps up for long is unlimited again
        assert b <= 100_000


def test_edge_budget_comes_from_the_config_else_the_rate():
    assert edge_budget(64_000, 1e6, 1.0) == 64_000
    assert edge_budget(None, 32_000, 0.5) == 12_800  # 80 % of 16 kB
    assert edge_budget(None, None, 1.0) is None


def test_a_peer_restarted_without_its_checkpoint_is_heard_at_once():
    """A peer whose new process counts its versions from 1 again (a new epoch, no checkpoint) must reach the
    consensus agent at once, not after its versions pass the old process's (TeamMember.receive)."""
    init = initial()
    agent = make_agent(
        "udon", 0, QuadraticProblem(torch.zeros(SHAPE), torch.ones(SHAPE), init.theta), ConsensusConfig(primal_steps=1)
    )
    member = TeamMember(0, [], None, agent, protocol(0, init))

    def hear(sender: PeerProtocol, version: int) -> tuple[int, ...]:
        msg = MapMessage(1, version, init.theta + 0.1 * version, torch.full(SHAPE, version, dtype=torch.int32))
        member.receive([Arrival(1, out.channel, out.data) for out in sender.maps(msg, [0])], [1], 0.0)
        return agent.local_step().heard

    old = protocol(1, init)
    assert hear(old, 50) == (1,) and hear(old, 50) == ()  # the same version again is not news
    assert hear(protocol(1, init), 1) == (1,)  # its next process: version 1 of a new epoch
