"""Plausibility bounds of received maps (udon_mesh/exchange/bounds.py, docs/security.md): what a member holding one
robot's key can make a victim's replica of its map do."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch
from codec_cases import KEY, body, frame, initial, rejected
from wire_doc import peek

from transport.codec import MAP_KINDS, Codec, CodecConfig, MapReceiver, Proposal, Rejected
from udon_mesh.exchange.bounds import Bounds, BoundsConfig, adam_step_ratio

pytestmark = pytest.mark.timeout(60)
STEP = 0.01  # the largest honest change of an entry per round in these tests
IDX = (1, 2, 6)


def test_adams_step_ratio_bounds_every_step_adam_takes():
    ratio = adam_step_ratio(0.9, 0.99)
    assert 10.0 < ratio < 11.0 and adam_step_ratio(0.9, 0.999) > ratio and adam_step_ratio(0.99, 0.9) == np.inf
    torch.manual_seed(0)
    worst = 0.0
    for scale in ("normal", "spikes", "sign"):  # gradients built to push |m / sqrt(v)| up
        p = torch.zeros(256, requires_grad=True)
        opt = torch.optim.Adam([p], lr=1e-3, betas=(0.9, 0.99), eps=0.0)
        for t in range(300):
            g = {
                "normal": torch.randn(256),
                "spikes": torch.randn(256) * (1e3 if t % 50 == 0 else 1e-3),
                "sign": torch.full((256,), 1e-6 if t > 3 else 1e3),
            }[scale]
            before = p.detach().clone()
            p.grad = g
            opt.step()
            worst = max(worst, float((p.detach() - before).abs().max()) / 1e-3)
    assert 1.0 < worst <= ratio * (1 + 1e-5), (worst, ratio)


def screened(cfg: BoundsConfig = BoundsConfig(), bounds: list | None = None):
    """A receiver of agent 1's map (agent 2) and the screen its protocol passes, at a driver time (``bounds``:
    gets the Bounds object appended)."""
    codec = Codec(CodecConfig(), KEY, 2)
    r, b = MapReceiver(codec, initial()), Bounds(cfg, step=STEP, counts=2)
    if bounds is not None:
        bounds.append(b)

    def receive(data: bytes, now: float = 0.0):
        return r.receive(codec.open(data, sender=1, kinds=MAP_KINDS), functools.partial(b.screen, now=now))

    return r, receive


def test_absurd_values_and_falling_counters_are_rejected_and_change_nothing():
    r, receive = screened()
    receive(frame(body(values=(0.001, -0.001, 0.002), counters=(1, 1, 1)), version=1))
    before = r.replica(1)
    for values in ((1e10, 0, 0), (0, -1e30, 0), (0, 0, 101.0)):  # |theta| > theta_limit 100
        rejected("implausible", receive, frame(body(values=values), version=2))
    rejected("implausible", receive, frame(body(values=(0.001, -0.001, 0.002), counters=(0, 1, 1)), version=2))
    rejected("implausible", receive, frame(body(counters=(-5, 1, 1)), version=2))
    after = r.replica(1)
    assert torch.equal(after.theta, before.theta) and after.version == before.version == 1


def test_a_large_move_is_clipped_to_the_bound_and_not_acked_as_held():
    got: list = []
    r, receive = screened(bounds=got)
    msg = receive(frame(body(values=(50.0, -50.0, 0.004), counters=(90, 1, 1)), version=3))  # 3 rounds
    theta, counters = msg.theta.reshape(-1), msg.counters.reshape(-1)
    theta0 = initial().theta.reshape(-1)
    moved = (theta[list(IDX)] - theta0[list(IDX)]).abs()
    assert torch.all(moved[:2] <= 3 * STEP + 1e-5) and theta[6] == pytest.approx(0.004, abs=1e-7)  # within: as is
    assert counters[1] == 3 * 2 + 1  # grown by at most B per round plus the counter step
    assert 3 not in peek(r.ack_for(1))["body"]["held"]  # so the sender sends those entries again
    assert (got[0].clipped, got[0].clipped_entries) == (1, 2)  # entries 1 and 2 (entry 6 moved within it)
    honest = receive(frame(body(values=(0.02, -0.02, 0.004), counters=(9, 1, 1)), version=4))
    assert honest.theta.reshape(-1)[1] == pytest.approx(0.02, abs=1e-6)


def test_versions_may_run_ahead_only_by_the_slack_and_the_elapsed_rounds():
    cfg = BoundsConfig(version_slack=10, rounds_per_s=5.0)
    r, receive = screened(cfg)
    receive(frame(body(), version=100), now=0.0)  # a first message may start anywhere below 2^40
    rejected("implausible", receive, frame(body(), version=111), now=0.0)
    assert receive(frame(body(), version=110), now=0.0).version == 110
    rejected("implausible", receive, frame(body(), version=2**40), now=1.0)  # stale forever otherwise
    assert receive(frame(body(), version=110 + 10 + 50), now=10.0).version == 170  # 10 s: 50 rounds more
    rejected("implausible", receive, frame(body(), version=2**40 + 1), now=1e9)  # the codec's own bound


def test_bounds_config_is_checked():
    for bad in (
        dict(theta_limit=0.0),
        dict(theta_limit=float("inf")),
        dict(margin=0.5),
        dict(version_slack=0),
        dict(rounds_per_s=float("nan")),
    ):
        with pytest.raises(ValueError):
            BoundsConfig(**bad)


def test_a_peer_whose_signed_messages_keep_failing_is_quarantined_for_a_while():
    from udon_mesh.exchange import PeerProtocol

    cfg = BoundsConfig(quarantine_after=3, quarantine_window_s=10.0, quarantine_s=30.0)
    protocol = PeerProtocol(Codec(CodecConfig(), KEY, 2), initial(), bounds=Bounds(cfg, step=STEP, counts=2))
    q = protocol.bounds.quarantine
    good = frame(body(values=(0.001, 0.0, 0.0)), version=1)
    for i in range(5):  # unsigned or harmless rejections never count: nobody can get agent 1 quarantined
        assert protocol.receive(1, "map", good[:-1] + b"x", now=i).rejection.reason_code == "bad_signature"
        assert protocol.receive(1, "map", good[:40], now=i).rejection.reason_code == "truncated"
    assert protocol.receive(1, "map", good, now=5.0).message is not None
    for _ in range(3):
        assert protocol.receive(1, "map", good, now=5.0).rejection.reason_code == "replay"  # harmless
    assert not q.holds(1, 5.0)
    for t in (6.0, 7.0, 8.0):  # three signed, implausible messages within the window
        assert protocol.receive(1, "map", frame(body(values=(1e9, 0, 0)), version=2), now=t).rejection is not None
    assert q.peers(8.0) == [1]
    late = frame(body(values=(0.002, 0.0, 0.0)), version=2)
    assert protocol.receive(1, "map", late, now=20.0).rejection.reason_code == "quarantined"
    assert protocol.receive(1, "map", late, now=38.5).message is not None  # 30 s later: read again
    assert q.peers(38.5) == []
    with pytest.raises(ValueError):
        BoundsConfig(quarantine_s=0.0)


def test_an_entry_left_unsent_for_many_versions_may_move_by_all_of_them():
    """Under a budget an entry can go unsent while others are: its bound counts the rounds since it was written."""
    got: list = []
    r, receive = screened(bounds=got)
    receive(frame(body(idx=(1, 2), values=(0.0, 0.0), counters=(0, 0)), version=1))
    for v in range(2, 11):  # entry 2 moves every round, entry 1 is not sent
        receive(frame(body(idx=(2,), values=(0.5 * STEP * v,), counters=(v,)), version=v))
    msg = receive(frame(body(idx=(1,), values=(9.5 * STEP,), counters=(18,)), version=11))  # 10 rounds of moves
    assert msg.theta.reshape(-1)[1] == pytest.approx(9.5 * STEP, abs=1e-7) and got[0].clipped == 0
    assert 11 in peek(r.ack_for(1))["body"]["held"]


def test_a_restart_from_a_checkpoint_keeps_each_entrys_bound():
    """The version that last wrote each entry is checkpointed: after a resume an entry written one version ago may
    move by one round's bound, not by every round since the initial map."""
    got: list = []
    r, receive = screened(bounds=got)
    receive(frame(body(idx=(1, 2), values=(0.0, 0.0), counters=(0, 0)), version=1))
    for v in range(2, 11):
        receive(frame(body(idx=(1, 2), values=(0.5 * STEP * v, 0.0), counters=(v, v)), version=v))
    state = r.state_dict()
    codec, b = Codec(CodecConfig(), KEY, 2), Bounds(BoundsConfig(), step=STEP, counts=2)
    resumed = MapReceiver(codec, initial())
    resumed.load_state_dict(state)
    held = 0.5 * STEP * 10  # entry 1 as version 10 wrote it
    jump = frame(body(idx=(1,), values=(held + 6 * STEP,), counters=(12,)), version=11)  # 6 rounds' worth in one
    msg = resumed.receive(codec.open(jump, sender=1, kinds=MAP_KINDS), functools.partial(b.screen, now=0.0))
    assert msg.theta.reshape(-1)[1] == pytest.approx(held + STEP, abs=1e-5)  # one round's move, the rest clipped
    assert b.clipped == 1 and 11 not in peek(resumed.ack_for(1))["body"]["held"]


def proposals(seed: int):
    """Random proposals for each coding, most within the bounds, some entries just beside a bound, some beyond."""
    rng = np.random.default_rng(seed)
    k, version = 4096, 40
    for coding, near in (("lat", 0), ("lat", 1), ("f16d", 1), ("f32", 1), ("lat", 2), ("lat", 3), ("lat", 4)):
        written = rng.integers(0, version, k).astype(np.int64)
        rounds = np.maximum(version - written, 1)
        old_theta = rng.normal(0, 0.3, k).astype(np.float32)
        old_counters = rng.integers(0, 200, k).astype(np.int32)
        error = 0.2 if coding == "lat" else 0.0
        allowed = rounds * STEP + error + 1e-6
        move = rng.uniform(-0.9, 0.9, k) * allowed
        grow = rng.integers(0, rounds * 2 + 1)
        if near == 1:  # a share of the entries within a float32 ulp or two of the bound, either side
            edge, sign = rng.random(k) < 0.3, np.sign(rng.normal(size=k))
            if coding == "f16d":  # its bound grows with |theta| + |old|
                allowed = allowed + 2.0**-10 * (np.abs(old_theta + sign * allowed) + np.abs(old_theta))
            move[edge] = (sign * allowed * (1 + rng.uniform(-1e-7, 1e-7, k)))[edge]
        theta = (old_theta + move).astype(np.float32)
        counters = (old_counters + grow).astype(np.int32)
        if near == 2:  # counters beyond their bound, and a few at it
            counters[:40] += 50
            counters[40:80] = old_counters[40:80] + rounds[40:80] * 2 + 1
        if near == 3:  # a counter that fell: rejected
            counters[7] = old_counters[7] - 1
        if near == 4:  # |theta| beyond theta_limit: rejected, unless a NaN makes numpy's largest NaN too
            theta[9] = 101.0
            theta[11] = np.nan if seed == 2 else theta[11]
        body = {"values": coding, "counter_step": 1} | ({"step": error} if coding == "lat" else {})
        idx = np.arange(k, dtype=np.int64)
        yield Proposal(1, version - 1, version, idx, written, old_theta, theta, old_counters, counters, body)


@pytest.mark.parametrize("step", [STEP, float("inf")])
def test_the_compiled_screen_reaches_the_numpy_screens_verdicts(step):
    """Same rejections, same clipped values and counts, to the bit: the kernel only decides, numpy clips."""
    clipped = 0
    for seed in range(3):
        for p in proposals(seed):
            out = []
            for backend in ("cpp", "numpy"):
                b = Bounds(BoundsConfig(), step=step, counts=2, backend=backend)
                try:
                    s = b.screen(p, 0.0)
                    out.append((s.theta.tobytes(), s.counters.tobytes(), s.exact, b.clipped, b.clipped_entries))
                except Rejected as err:
                    out.append(str(err))
            assert out[0] == out[1]
            clipped += not isinstance(out[0], str) and not out[0][2]
    assert clipped == (13 if step == STEP else 3)  # beside and beyond a bound, and a NaN (without a step: counters)
    with pytest.raises(ValueError, match="backend"):
        Bounds(BoundsConfig(), step=STEP, counts=2, backend="fast")
