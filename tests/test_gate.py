"""The bus's gate (docs/security.md): the team seal, per-sender byte-bounded queues, and what a Zenoh callback drops
before anything is queued, over real Zenoh sessions on loopback (explicit endpoints, no multicast)."""

from __future__ import annotations

import time

import pytest
import zenoh
from codec_cases import rejected
from procs.harness import endpoint, free_port, wait_until

from transport import keys
from transport.bus import ZenohBus
from transport.codec import TeamSeal
from transport.config import TransportConfig
from transport.inbox import Inbox

pytestmark = pytest.mark.timeout(90)
TEAM = "gateteam"
KEY = b"gate-test-team-key-0123456789abcdef"
MAP_LIMIT, CONTROL_LIMIT = 64 * 1024, 4 * 1024


@pytest.mark.parametrize("encrypt", [False, True])
def test_the_team_seal_binds_a_payload_to_its_key_and_team(encrypt):
    seal = TeamSeal(KEY, encrypt=encrypt)
    key = keys.map_msg(TEAM, 0, 1)
    sealed = seal.seal(key, b"inner bytes")
    assert seal.open(key, sealed) == b"inner bytes" and len(sealed) == len(b"inner bytes") + seal.overhead
    assert (b"inner bytes" in sealed) is not encrypt  # encrypted: nobody without the team key reads it
    rejected("bad_tag", seal.open, keys.map_msg(TEAM, 0, 2), sealed)  # moved to another key
    rejected("bad_tag", TeamSeal(b"another-team-key-0123456789abcdef", encrypt=encrypt).open, key, sealed)
    rejected("bad_tag", seal.open, key, sealed[:-1] + bytes([sealed[-1] ^ 1]))
    rejected("truncated", seal.open, key, sealed[: seal.overhead])
    if encrypt:
        assert seal.seal(key, b"x") != seal.seal(key, b"x")  # a fresh nonce each time


def test_an_inbox_flood_on_one_key_never_evicts_another_senders_message():
    box = Inbox(items_per_sender=32, bytes_per_sender=200, bytes_total=400)
    assert box.push(2, 0, "genuine map of 2", 150) == 0
    dropped = sum(box.push(1, i, f"junk {i}", 100) for i in range(1, 1001))
    assert dropped == 998 and box.total <= 400
    assert [item for _, item in sorted(box.drain())] == ["genuine map of 2", "junk 999", "junk 1000"]
    assert not box and box.total == 0
    box = Inbox(items_per_sender=2, bytes_per_sender=1000, bytes_total=1000)
    assert [box.push(1, i, i, 10) for i in range(4)] == [0, 0, 1, 1]  # items per sender bound too
    for s in range(3, 13):  # many senders: the one holding the most bytes loses its oldest first
        box.push(s, 100 + s, s, 100)
    assert box.total <= 1000 and {item for _, item in box.drain()} >= {12}
    with pytest.raises(ValueError):
        Inbox(1, 10, 5)


class Outsider:
    """A raw Zenoh session on the team's network, with a liveliness token so that the bus under test sees it."""

    def __init__(self, port: int, agent: int = 9):
        conf = TransportConfig(team=TEAM, connect=(endpoint(port),), listen=("tcp/127.0.0.1:0",))
        self.session = zenoh.open(conf.zenoh_config_object())
        self.token = self.session.liveliness().declare_token(keys.alive(TEAM, agent))

    def put(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)  # nothing lost on the way

    def close(self) -> None:
        self.token.undeclare()
        self.session.close()


def test_the_gate_drops_bad_samples_by_length_seal_and_sender_before_queuing():
    port = free_port()
    seal = TeamSeal(KEY)
    cfg = TransportConfig(team=TEAM, listen=(endpoint(port),))
    bus = ZenohBus(cfg, 0, seal=seal, limits=(MAP_LIMIT, CONTROL_LIMIT), senders=frozenset({1, 2})).open()
    stranger = Outsider(port, agent=9)  # a token of an id outside the team: never a peer (no maps sent to it)
    outsider = Outsider(port, agent=1)  # anyone can declare a member's token, though
    try:
        wait_until(lambda: 1 in bus.peers() and bus.unknown_tokens, 20, "the outsiders' liveliness", bus.wait)
        assert bus.peers() == {1} and bus.unknown_tokens == 1
        genuine = seal.seal(keys.map_msg(TEAM, 0, 2), b"genuine map of 2")
        outsider.put(keys.map_msg(TEAM, 0, 2), genuine)  # (a member would send this; the seal is what counts)
        sent = {
            "bad_tag": [
                (keys.map_msg(TEAM, 0, 1), b"junk without a seal" * 10),
                (
                    keys.ack(TEAM, 0, 1),
                    TeamSeal(b"not-our-team-key-0123456789abcdef").seal(
                        keys.ack(TEAM, 0, 1), b"sealed by another team"
                    ),
                ),
                (keys.map_msg(TEAM, 0, 1), seal.seal(keys.map_msg(TEAM, 0, 2), b"moved from 2's key")),
            ],
            "truncated": [(keys.ack(TEAM, 0, 2), b"short")],
            "oversize": [
                (keys.map_msg(TEAM, 0, 1), bytes(MAP_LIMIT + seal.overhead + 1)),
                (keys.ack(TEAM, 0, 1), bytes(CONTROL_LIMIT + seal.overhead + 1)),
                (keys.ctl_link(TEAM, 0, 1), bytes(CONTROL_LIMIT + seal.overhead + 1)),  # booked under udon-link
            ],
            "self_sender": [(keys.map_msg(TEAM, 0, 0), seal.seal(keys.map_msg(TEAM, 0, 0), b"my own snapshot"))],
            "unknown_signer": [(keys.map_msg(TEAM, 0, 7), seal.seal(keys.map_msg(TEAM, 0, 7), b"not a member"))],
        }
        for items in sent.values():
            for key, payload in items:
                outsider.put(key, payload)
        flood = 200  # a member's flood on its own key: 200 x 60 KiB
        for i in range(flood):
            outsider.put(keys.map_msg(TEAM, 0, 1), seal.seal(keys.map_msg(TEAM, 0, 1), bytes([i % 256]) * 60_000))
        want = {reason: len(items) for reason, items in sent.items()}

        def settled() -> bool:
            log = bus.gate_rejections()
            return all(log.count(reason=r) == n for r, n in want.items()) and sum(bus.overflow.values()) >= flood - 2

        try:
            wait_until(settled, 30, f"the gate's counts {want}", bus.wait)
        except AssertionError:
            raise AssertionError(f"{bus.gate_rejections().as_dict()} overflow {bus.overflow}, want {want}") from None
        time.sleep(0.2)  # nothing more is on its way (all were put before the last flood message)
        items = bus.poll()
        assert [it.payload for it in items if it.sender == 2] == [b"genuine map of 2"]  # not evicted by the flood
        ones = [it for it in items if it.sender == 1]
        assert len(ones) == 2 and ones[-1].payload[0] == (flood - 1) % 256  # the flood's newest, within 2 x limit
        log = bus.gate_rejections()
        assert log.count() == sum(want.values()), log.as_dict()
        assert log.count(peer=keys.OPERATOR_ID) == 1 and log.count(peer=0) == 1  # the table; our own map key
    finally:
        outsider.close()
        stranger.close()
        bus.close()


@pytest.mark.parametrize("encrypt", [True])
def test_an_encrypted_team_answers_snapshot_queries_only_of_members(encrypt):
    port = free_port()
    seal = TeamSeal(KEY, encrypt=encrypt)
    cfg = TransportConfig(team=TEAM, listen=(endpoint(port),))
    snapshot = b"the secret map of agent 0"
    owner = ZenohBus(cfg, 0, seal=seal, snapshot_provider=lambda: snapshot).open()
    joined = TransportConfig(team=TEAM, connect=(endpoint(port),), listen=("tcp/127.0.0.1:0",))
    member = ZenohBus(joined, 1, seal=TeamSeal(KEY, encrypt=encrypt), receive=()).open()
    stranger = ZenohBus(
        joined, 2, seal=TeamSeal(b"a-guessed-team-key-0123456789abcdef", encrypt=encrypt), receive=()
    ).open()
    outsider = Outsider(port)
    try:
        for bus in (member, stranger):
            wait_until(lambda b=bus: 0 in b.peers(), 20, "agent 0's liveliness", bus.wait)
        assert member.get_snapshot(0, timeout=5.0) == snapshot
        assert stranger.get_snapshot(0, timeout=2.0) is None  # no answer to a query without the team's seal
        replies = list(outsider.session.get(keys.snapshot(TEAM, 0), timeout=2.0))  # a bare query: no answer
        assert not [r for r in replies if r.ok is not None]
        assert owner.queries_refused >= 2
        # what a member's query did receive on the wire is ciphertext
        raw = list(
            outsider.session.get(
                keys.snapshot(TEAM, 0), timeout=5.0, payload=seal.seal(keys.snapshot(TEAM, 0), b"udon-query/3")
            )
        )
        answers = [r.ok.payload.to_bytes() for r in raw if r.ok is not None]
        assert answers and all(snapshot not in a for a in answers)  # a replayed query gets only ciphertext
    finally:
        outsider.close()
        for bus in (stranger, member, owner):
            bus.close()


def test_an_agent_asking_every_table_does_not_count_its_own_answer_as_a_rejection():
    port = free_port()
    seal = TeamSeal(KEY)
    cfg = TransportConfig(team=TEAM, listen=(endpoint(port),))
    joined = TransportConfig(team=TEAM, connect=(endpoint(port),), listen=("tcp/127.0.0.1:0",))
    me = ZenohBus(cfg, 0, seal=seal, policy_provider=lambda: b"table of 0", senders=frozenset({1})).open()
    peer = ZenohBus(joined, 1, seal=seal, policy_provider=lambda: b"table of 1", receive=()).open()
    try:
        wait_until(lambda: 1 in me.peers(), 20, "agent 1's liveliness", me.wait)
        assert me.query_policies(timeout=3.0) == {1: b"table of 1"}
        me.ask_policy(None, timeout=3.0)
        wait_until(lambda: any(it.kind == "policy" for it in me.poll()), 10, "agent 1's answer", me.wait)
        time.sleep(0.5)  # our own answer comes in the same moment
        assert me.gate_rejections().count() == 0, me.gate_rejections().as_dict()
    finally:
        peer.close()
        me.close()
