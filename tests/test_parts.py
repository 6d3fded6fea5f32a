"""transport.parts on a simulated clock: frames, reassembly, the one-map slot, retransmission, the delay window."""

from __future__ import annotations

import heapq

import numpy as np
import pytest

from transport.parts import (
    PART,
    BadPart,
    Part,
    PartConfig,
    PartReceiver,
    PartSender,
    Receipt,
    decode_part,
    decode_receipt,
    encode_part,
    encode_receipt,
)

CFG = PartConfig(part_bytes=1000)


def payload(n: int, seed: int = 0) -> bytes:
    return np.random.default_rng(seed).bytes(n)


def test_frames_round_trip_and_malformed_ones_are_refused():
    part = Part(stream=7, message=3, offset=1000, total=2500, data=b"x" * 1000)
    assert decode_part(encode_part(part)) == part
    receipt = Receipt(7, 3, 2000, gap=True)
    assert decode_receipt(encode_receipt(receipt)) == receipt
    good = encode_part(part)
    for bad, match in (
        (good[: PART.size], "more than"),
        (b"XX" + good[2:], "not a version-1 part"),
        (encode_part(Part(7, 3, 2000, 2500, b"y" * 501)), "beyond"),
    ):
        with pytest.raises(BadPart, match=match):
            decode_part(bad)
    with pytest.raises(BadPart, match="a receipt is"):
        decode_receipt(encode_receipt(receipt) + b"!")


def deliver(frames: list[bytes], receiver: PartReceiver, sender: PartSender, now: float, sender_id: int = 1):
    """Hand ``frames`` to the receiver and its receipts back to the sender; the whole messages that came out."""
    out = []
    for frame in frames:
        whole, receipt = receiver.on_part(sender_id, frame)
        if whole is not None:
            out.append(whole)
        if receipt is not None:
            sender.on_receipt(receipt, now)
    return out


def test_a_message_arrives_whole_and_the_window_bounds_what_is_unconfirmed():
    sender, receiver = PartSender(CFG, stream=1), PartReceiver(10**6)
    msg = payload(10_500)
    sender.offer(msg, 0.0)
    frames = sender.poll(0.0)
    assert len(frames) == 2 and sender.in_flight_bytes == 2000  # the initial window: min_window_parts parts
    got, t = [], 0.0
    while not got:
        t += 0.01
        got += deliver(frames, receiver, sender, t)
        frames = sender.poll(t)
        assert sender.in_flight_bytes <= max(sender.window.bytes, CFG.part_bytes)
    assert got == [msg] and sender.stats.delivered == 1 and sender.window.bytes > 2000  # slow start grew it
    assert sender.stats.bytes_acked == len(msg) and sender.queued_bytes == 0 and sender.rate(t) > 0
    assert sender.to_dict(t)["newest_map_age_s"] == pytest.approx(t)


def test_the_newest_map_replaces_the_waiting_one_and_the_transfer_under_way_finishes():
    sender, receiver = PartSender(CFG, stream=1), PartReceiver(10**6)
    first, second, third = payload(3000, 1), payload(3000, 2), payload(3000, 3)
    sender.offer(first, 0.0)
    frames = sender.poll(0.0)
    sender.offer(second, 0.1)
    sender.offer(third, 0.2)  # replaces the second, still waiting
    assert sender.stats.superseded == 1 and sender.queued_bytes == 1000 + 3000
    got, t = [], 0.2
    while len(got) < 2:
        t += 0.01
        got += deliver(frames, receiver, sender, t)
        frames = sender.poll(t)
    assert got == [first, third] and sender.stats.delivered == 2


def test_a_lost_part_is_sent_again_at_once_when_a_receipt_shows_the_gap():
    sender, receiver = PartSender(CFG, stream=1), PartReceiver(10**6)
    msg = payload(6000)
    sender.offer(msg, 0.0)
    got, t, lost = [], 0.0, False
    frames = sender.poll(0.0)
    while not got and t < 1.0:  # well before the retransmission timeout
        t += 0.01
        if not lost and len(frames) > 1:
            frames, lost = frames[1:], True  # the first part of this batch never arrives
        got += deliver(frames, receiver, sender, t)
        frames = sender.poll(t)
    assert lost and got == [msg] and sender.stats.retransmitted > 0 and sender.stats.timeouts == 0


def test_a_lost_tail_is_probed_after_two_round_trips_not_a_timeout_and_halves_the_window():
    """A burst cut short at its end (the sender's Zenoh queue was full) shows the receiver no gap: the last part
    goes again after two round trips, its receipt shows the gap, and the rest follows; the window halves."""
    sender, receiver = PartSender(CFG, stream=1), PartReceiver(10**6)
    warm = payload(20_000, 1)
    sender.offer(warm, 0.0)
    frames, t, got = sender.poll(0.0), 0.0, []
    while not got:  # a first message on a good link: RTT samples of 10 ms, the window grows in slow start
        t += 0.01
        got += deliver(frames, receiver, sender, t)
        frames = sender.poll(t)
    before = sender.window.bytes
    msg = payload(8000, 2)
    sender.offer(msg, t)
    frames = sender.poll(t)
    assert len(frames) == 8  # the whole message in one burst (within the window) ...
    frames, cut_at, got = frames[:5], t, []  # ... of which the last three parts are lost
    while not got and t < cut_at + CFG.min_rto_s:
        t += 0.01
        got += deliver(frames, receiver, sender, t)
        frames = sender.poll(t)
    assert got == [msg] and sender.stats.timeouts == 0 and sender.stats.probes == 1
    assert t - cut_at < 0.1 and sender.window.ssthresh < before and sender.window.bytes < before


def test_a_dead_link_times_out_and_the_newer_map_goes_instead_of_the_stalled_one():
    sender, receiver = PartSender(CFG, stream=1), PartReceiver(10**6)
    old, new = payload(5000, 1), payload(5000, 2)
    sender.offer(old, 0.0)
    assert len(sender.poll(0.0)) == 2  # into a dead link: no receipts come
    sender.offer(new, 0.5)
    assert sender.poll(1.0) == [] and sender.next_event_time() == pytest.approx(CFG.initial_rto_s)
    again = sender.poll(CFG.initial_rto_s)  # the first timeout: a stall, maybe; the same parts again
    assert sender.stats.timeouts == 1 and [decode_part(f).offset for f in again] == [0, 1000]
    assert {decode_part(f).message for f in again} == {1} and sender.stats.retransmitted == 2000
    t = CFG.initial_rto_s + sender.window.rto  # the second in a row (doubled): the stalled map is given up
    frames = sender.poll(t)
    assert sender.stats.superseded == 1 and {decode_part(f).message for f in frames} == {2}
    got = []
    while not got:  # the link is back
        t += 0.01
        got += deliver(frames, receiver, sender, t)
        frames = sender.poll(t)
    assert got == [new]
    sender.offer(old, t)
    sender.drop()  # the peer left
    assert sender.stats.dropped == 1 and sender.poll(t + 10) == [] and sender.queued_bytes == 0


def test_a_link_back_from_a_few_dead_seconds_is_found_by_a_nudge_not_the_doubled_timeout():
    """Dead from t = 0.01 to 5.0 s (Zenoh re-routing after a peer left): the timeouts back off (2, then 4 s), but a
    nudge of a few bytes goes every min_rto_s; the first receipt after the link is back ends the backoff and the
    message follows at once, not at the next doubled timeout (t = 6 s)."""
    sender, receiver = PartSender(CFG, stream=1), PartReceiver(10**6)
    msg = payload(6000, 3)
    sender.offer(msg, 0.0)
    frames, t, got = sender.poll(0.0), 0.0, []
    while t < 8.0 and not got:
        if not 0.01 <= t < 5.0:  # the link carries what was sent now
            got += deliver(frames, receiver, sender, t)
        t = round(t + 0.01, 2)
        frames = sender.poll(t)
    assert got == [msg] and sender.stats.timeouts >= 2 and sender.stats.probes >= 1
    assert t <= 5.0 + CFG.min_rto_s + 0.05, f"delivered at {t} s"
    nudges = [decode_part(f) for f in frames if len(decode_part(f).data) < CFG.part_bytes]
    assert sender.window.backoff == 1 and not nudges  # back to normal sending


def test_the_receiver_keeps_each_senders_newest_message_and_bounded_state():
    receiver = PartReceiver(5000, max_partial=2, max_senders=3)
    a1 = encode_part(Part(1, 1, 0, 3000, b"a" * 1000))
    a2 = encode_part(Part(1, 2, 0, 2000, b"b" * 1000))
    assert receiver.on_part(1, a1) == (None, Receipt(1, 1, 1000))
    assert receiver.on_part(1, a2) == (None, Receipt(1, 2, 1000))  # newer: the first is dropped
    assert receiver.on_part(1, encode_part(Part(1, 1, 1000, 3000, b"a" * 1000))) == (None, None)  # given up
    assert receiver.on_part(1, encode_part(Part(1, 2, 1500, 2000, b"b" * 500))) == (None, Receipt(1, 2, 1000, True))
    whole, receipt = receiver.on_part(1, encode_part(Part(1, 2, 500, 2000, b"b" * 1500)))  # overlaps what it holds
    assert whole == b"b" * 2000 and receipt == Receipt(1, 2, 2000)
    assert receiver.on_part(1, a2) == (None, Receipt(1, 2, 2000))  # a duplicate after completion: not again
    assert receiver.on_part(1, encode_part(Part(9, 1, 0, 4, b"new!")))[0] == b"new!"  # a new stream (restart)
    assert receiver.on_part(2, encode_part(Part(5, 1, 1000, 3000, b"c" * 1000))) == (None, Receipt(5, 1, 0, True))
    with pytest.raises(BadPart, match="exceeds max_message_bytes"):
        receiver.on_part(2, encode_part(Part(5, 1, 0, 6000, b"c" * 1000)))
    assert receiver.on_part(2, encode_part(Part(5, 1, 0, 9000, b"c" * 9000)))[0] is not None  # one part: the codec
    for sender in (3, 4, 5):  # judges its length; three partial messages: the oldest goes
        receiver.on_part(sender, encode_part(Part(1, 1, 0, 2000, b"d" * 1000)))
    assert receiver.on_part(3, encode_part(Part(1, 1, 1000, 2000, b"d" * 1000))) == (None, Receipt(1, 1, 0, True))
    with pytest.raises(BadPart, match="length changed"):
        receiver.on_part(5, encode_part(Part(1, 1, 1000, 3000, b"d" * 1000)))


class Bottleneck:
    """A link of ``rate`` bytes/s with a FIFO queue and ``delay`` seconds of propagation each way (receipts
    return uncapped), on a simulated clock."""

    def __init__(self, rate: float, delay: float):
        self.rate, self.delay = rate, delay
        self.free_at = 0.0  # when the link finishes sending what it holds
        self.events: list[tuple[float, int, str, bytes]] = []
        self.seq = 0
        self.queue_delays: list[tuple[float, float]] = []  # (time, seconds a part waited before its turn)

    def send(self, frame: bytes, now: float) -> None:
        start = max(now, self.free_at)
        self.queue_delays.append((now, start - now))
        self.free_at = start + len(frame) / self.rate
        self.push(self.free_at + self.delay, "part", frame)

    def push(self, t: float, kind: str, data: bytes) -> None:
        heapq.heappush(self.events, (t, self.seq, kind, data))
        self.seq += 1


@pytest.mark.parametrize("rate", [250_000.0, 32_000.0])  # 2 Mbit/s and 256 kbit/s
def test_the_window_fills_a_capped_link_without_building_a_queue(rate):
    cfg = PartConfig()  # 8 kB parts, 0.1 s target
    sender, receiver, link = PartSender(cfg, stream=1), PartReceiver(10**8), Bottleneck(rate, 0.002)
    period, t, dt, delivered = 0.5, 0.0, 0.001, []
    map_bytes = int(1.5 * rate * period)  # more than the link carries in a round
    for step in range(int(40 / dt)):  # 40 simulated seconds, a new map every round
        t = step * dt
        if step % int(period / dt) == 0:
            sender.offer(payload(map_bytes, step), t)
        while link.events and link.events[0][0] <= t:
            _, _, kind, data = heapq.heappop(link.events)
            if kind == "part":
                whole, receipt = receiver.on_part(1, data)
                if whole is not None:
                    delivered.append(t)
                if receipt is not None:
                    link.push(t + link.delay, "receipt", encode_receipt(receipt))
            else:
                sender.on_receipt(decode_receipt(data), t)
        for frame in sender.poll(t):
            link.send(frame, t)
    late = [d for when, d in link.queue_delays if when > 20]
    one_part = (cfg.part_bytes + PART.size) / rate
    assert sender.stats.bytes_acked / 40 > 0.85 * rate  # the link is kept busy ...
    assert max(late) <= cfg.target_delay_s + 2 * one_part  # ... with at most ~ the target queued ahead of a part
    assert sender.stats.timeouts == 0 and sender.stats.superseded > 0
    assert max(np.diff(delivered)) < 2 * map_bytes / rate + period  # the newest map goes, one after the other
