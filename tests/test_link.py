"""Unit tests of the link model (token bucket, replacement, success draws, latency, partitions, units)."""

import math

import numpy as np
import pytest

from transport.link import Link, LinkPolicy, LinkTable, format_rate, parse_duration, parse_rate
from udon_mesh.errors import ConfigError

pytestmark = pytest.mark.timeout(30)


def msg(n: int, tag: int = 0) -> bytes:
    return bytes([tag]) * n


def test_unlimited_link_delivers_immediately():
    link = Link(LinkPolicy())
    link.offer(b"abc", 0.0)
    assert link.poll(0.0) == [b"abc"]
    assert link.stats.delivered == 1 and link.stats.bytes_delivered == 3 and link.stats.last_delivery_time == 0.0


def test_token_bucket_delays_a_large_message():
    # 1000 B/s, 1 s burst: a full bucket holds 1000 B; a 3000 B message needs 2 more seconds of tokens.
    link = Link(LinkPolicy(rate_bytes_per_s=1000.0))
    link.offer(msg(3000), 0.0)
    assert link.queued_bytes == 3000
    assert link.poll(1.99) == []
    assert link.next_event_time() == pytest.approx(2.0)
    assert link.poll(2.0) == [msg(3000)]
    # The bucket is empty now: a 500 B message offered at 2.0 leaves at 2.5.
    link.offer(msg(500), 2.0)
    assert link.poll(2.49) == []
    assert link.poll(2.5) == [msg(500)]


def test_small_messages_pass_within_the_burst():
    link = Link(LinkPolicy(rate_bytes_per_s=1000.0))
    for i in range(4):
        link.offer(msg(200, i), 0.0)  # 800 B <= 1000 B burst
    assert link.poll(0.0) == [msg(200, i) for i in range(4)]
    link.offer(msg(300, 9), 0.0)  # 200 B left: waits 0.1 s
    assert link.poll(0.05) == []
    assert link.poll(0.1) == [msg(300, 9)]


def test_idle_bucket_is_capped_at_one_second_of_rate():
    link = Link(LinkPolicy(rate_bytes_per_s=1000.0))
    link.poll(100.0)  # idle for a long time: still only 1000 B of tokens
    link.offer(msg(1500), 100.0)
    assert link.poll(100.49) == []
    assert link.poll(100.5) == [msg(1500)]


def test_newer_message_replaces_the_queued_one():
    link = Link(LinkPolicy(rate_bytes_per_s=1000.0))
    link.offer(msg(3000, 1), 0.0)
    link.offer(msg(3000, 2), 1.0)  # still waiting: replaced
    assert link.stats.replaced == 1
    assert link.poll(2.0) == [msg(3000, 2)]  # tokens accumulated since 0 carry over to the newer message
    assert link.stats.offered == 2 and link.stats.delivered == 1 and link.stats.dropped == 0


def test_latency_and_ordering():
    link = Link(LinkPolicy(latency_s=0.05))
    link.offer(b"a", 0.0)
    link.offer(b"b", 0.01)
    assert link.poll(0.049) == []
    assert link.poll(0.055) == [b"a"]
    assert link.poll(1.0) == [b"b"]
    assert link.stats.last_delivery_time == pytest.approx(0.06)


def test_latency_change_keeps_arrival_order_by_time():
    link = Link(LinkPolicy(latency_s=1.0))
    link.offer(b"slow", 0.0)
    link.set_policy(LinkPolicy(latency_s=0.1), now=0.2)
    link.offer(b"fast", 0.2)
    assert link.poll(2.0) == [b"fast", b"slow"]


def test_success_rate_statistics_with_seed():
    link = Link(LinkPolicy(success=0.3), seed=123)
    n = 4000
    delivered = 0
    for i in range(n):
        link.offer(b"x", float(i))
        delivered += len(link.poll(float(i)))
    rate = delivered / n
    assert abs(rate - 0.3) < 4 * math.sqrt(0.3 * 0.7 / n)
    assert link.stats.delivered + link.stats.dropped == n


def test_deterministic_given_seed():
    def run(seed):
        link = Link(LinkPolicy(success=0.5, rate_bytes_per_s=2000.0, latency_s=0.01), seed=seed)
        out = []
        rng = np.random.default_rng(7)
        for step in range(200):
            t = step * 0.1
            link.offer(msg(int(rng.integers(10, 800)), step % 256), t)
            out += [(t, p) for p in link.poll(t)]
        return out, link.stats

    assert run(5) == run(5)
    assert run(5)[0] != run(6)[0]


def test_down_link_drops_everything_and_restore():
    link = Link(LinkPolicy(rate_bytes_per_s=1000.0, latency_s=0.5))
    link.offer(msg(500, 1), 0.0)  # in flight
    link.offer(msg(3000, 2), 0.0)  # queued
    link.set_policy(LinkPolicy(rate_bytes_per_s=1000.0, latency_s=0.5, up=False), now=0.1)
    link.offer(msg(10, 3), 0.2)
    assert link.poll(10.0) == []
    assert link.stats.dropped == 3 and link.in_flight == 0 and link.queued_bytes == 0
    link.set_policy(LinkPolicy(rate_bytes_per_s=1000.0), now=10.0)
    link.offer(msg(10, 4), 10.0)
    assert link.poll(10.0) == [msg(10, 4)]


def test_clock_must_not_go_backwards():
    link = Link()
    link.poll(1.0)
    with pytest.raises(ValueError, match="backwards"):
        link.offer(b"x", 0.5)


def test_policy_validation():
    for bad in (dict(success=1.5), dict(success=-0.1), dict(rate_bytes_per_s=0.0), dict(latency_s=-1.0)):
        with pytest.raises(ValueError):
            LinkPolicy(**bad)


def test_link_table_partition_restore_and_round_trip():
    table = LinkTable(default=LinkPolicy(success=0.9))
    table.set(1, 2, success=0.05, rate_bytes_per_s=2e5, latency_s=0.05)
    table.drop(1, 3)
    assert table.policy(1, 2) == LinkPolicy(0.05, 2e5, 0.05, True)
    assert table.policy(2, 1) == LinkPolicy(success=0.9)
    assert not table.policy(1, 3).up and table.policy(3, 1).up
    table.partition(2, others=[1, 2, 3, 4])
    assert not table.policy(1, 2).up and not table.policy(2, 4).up and not table.policy(4, 2).up
    assert table.policy(1, 2).success == 0.05  # the edge keeps its parameters while cut
    assert table.policy(1, 3).up is False and table.policy(3, 4).up
    table.heal(2, others=[1, 3, 4])
    assert table.policy(1, 2).up and table.policy(4, 2).up
    table.restore(1, 3)
    assert table.policy(1, 3).up
    table.reset(1, 2)
    assert table.policy(1, 2) == table.default
    table.set(4, 5, up=False)
    table.version = 3
    again = LinkTable.from_dict(table.to_dict())
    assert again == table and again.agents() == {1, 2, 3, 4, 5}
    wire = LinkTable.from_edges(table.edges(), default=table.default, version=3)
    assert wire == table and wire.digest() == table.digest()
    newer = again.copy()
    newer.version = 4
    assert newer.newer_than(table) and not table.newer_than(newer)
    same_version = table.copy()
    same_version.drop(7, 8)
    assert same_version.newer_than(table) != table.newer_than(same_version)  # a total order


def test_link_table_from_dict_errors_name_the_key():
    with pytest.raises(ConfigError, match=r"links.edges\[0\].sucess"):
        LinkTable.from_dict({"edges": [{"src": 1, "dst": 2, "sucess": 0.5}]})
    with pytest.raises(ConfigError, match=r"links.default.success"):
        LinkTable.from_dict({"default": {"success": "high"}})
    with pytest.raises(ConfigError, match="different agents"):
        LinkTable.from_dict({"edges": [{"src": 1, "dst": 1}]})
    with pytest.raises(ConfigError, match=r"links.edges\[0\].src"):
        LinkTable.from_dict({"edges": [{"dst": 1}]})
    with pytest.raises(ValueError, match="different agents"):
        LinkTable().set(2, 2, up=False)


@pytest.mark.parametrize(
    "text,value",
    [
        ("200kB/s", 2e5),
        ("1.5MB/s", 1.5e6),
        ("10B/s", 10.0),
        ("8kbit/s", 1000.0),
        ("2Mbit/s", 2.5e5),
        ("1 KiB/s", 1024.0),
        ("1e3B/s", 1000.0),
    ],
)
def test_parse_rate(text, value):
    assert parse_rate(text) == pytest.approx(value)


@pytest.mark.parametrize("text,value", [("50ms", 0.05), ("1.5s", 1.5), ("0s", 0.0), ("250us", 2.5e-4)])
def test_parse_duration(text, value):
    assert parse_duration(text) == pytest.approx(value)


@pytest.mark.parametrize(
    "text,match",
    [
        ("200", "number and a unit"),
        ("fast", "number and a unit"),
        ("200kb/s", "unknown rate unit"),
        ("0kB/s", "must be > 0"),
        ("-5kB/s", "number and a unit"),
    ],
)
def test_parse_rate_errors(text, match):
    with pytest.raises(ConfigError, match=match):
        parse_rate(text)


def test_parse_duration_errors():
    with pytest.raises(ConfigError, match="unknown duration unit 'h'"):
        parse_duration("2h")
    with pytest.raises(ConfigError, match="number and a unit"):
        parse_duration("soon")


def test_format_rate():
    assert format_rate(2e5) == "200kB/s" and format_rate(1.5e6) == "1.5MB/s" and format_rate(12) == "12B/s"
