"""The peer protocol (udon_mesh.exchange) on its own: two members over an in-memory wire, as both drivers use it."""

from __future__ import annotations

import torch

from transport.codec import Codec, CodecConfig
from transport.messages import MapMessage
from udon_mesh.exchange import CONTROL, MAP, Outgoing, PeerProtocol

KEY = b"exchange-test-key-0123456789abcdef"


def initial() -> MapMessage:
    g = torch.Generator().manual_seed(0)
    return MapMessage(0, 0, torch.randn(64, 2, generator=g), torch.zeros(64, 2, dtype=torch.int32))


def protocol(agent: int, init: MapMessage, quantize: str = "none") -> PeerProtocol:
    return PeerProtocol(Codec(CodecConfig(quantize=quantize), KEY, agent), init)  # wall-clock seq, as the daemons


def version(init: MapMessage, sender: int, v: int) -> MapMessage:
    g = torch.Generator().manual_seed(100 * sender + v)
    theta = init.theta + 0.01 * v * torch.randn(init.theta.shape, generator=g)
    return MapMessage(sender, v, theta, torch.full(init.theta.shape, v, dtype=torch.int32))


def deliver(dst: PeerProtocol, src: int, items: list[Outgoing], now: float = 0.0) -> list:
    """Hand ``items`` (from ``src``) to ``dst``; returns the Incoming results."""
    return [dst.receive(src, out.channel, out.data, now) for out in items]


def test_maps_acks_and_bases_reach_the_senders_map_exactly():
    init = initial()
    a, b = protocol(0, init), protocol(1, init)
    for v in range(1, 6):
        sent = a.maps(version(init, 0, v), [1])
        assert [o.channel for o in sent] == [MAP] and a.peer(1).maps_sent == v
        [got] = deliver(b, 0, sent, now=float(v))
        assert got.message is not None and got.message.version == v
        assert torch.equal(got.message.theta, version(init, 0, v).theta)
        acks = b.acks([0])
        assert [o.channel for o in acks] == [CONTROL]
        deliver(a, 1, acks)
        assert a.sender.acked_version(1) == v  # the next map is a delta against what b holds
    stats = b.peer(0)
    assert (stats.maps_applied, stats.rejected, stats.last_applied) == (5, 0, 5.0)
    assert stats.bytes_applied == a.peer(1).bytes_sent


def test_a_receiver_that_lost_its_replica_asks_for_a_snapshot_and_gets_one_next():
    init = initial()
    a, b = protocol(0, init), protocol(1, init)
    deliver(b, 0, a.maps(version(init, 0, 1), [1]))
    deliver(a, 1, b.acks([0]))
    fresh = protocol(1, init)  # b restarted without its replica
    [need] = deliver(fresh, 0, a.maps(version(init, 0, 2), [1]))  # a delta against version 1: not held
    assert need.message is None and [o.channel for o in need.replies] == [CONTROL]
    deliver(a, 1, list(need.replies))  # the snapshot request
    [snap] = deliver(fresh, 0, a.maps(version(init, 0, 3), [1]))
    assert snap.message is not None and snap.message.version == 3 and fresh.peer(0).snapshots_applied == 1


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
    resumed.load_state_dict(b.state_dict())
    assert resumed.receiver.version(0) == 1 and resumed.peer(0).maps_applied == 1
    assert torch.equal(resumed.receiver.replica(0).theta, b.receiver.replica(0).theta)
