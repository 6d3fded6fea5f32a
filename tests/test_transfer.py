"""Map transfers between real processes on loopback Zenoh (transport/parts.py inside transport.node.Node).

The processes run tests/procs/node_loop.py (a Node loop sending deterministic dummy maps every round); the test
waits on their liveliness and signed status messages, and counts rounds, never wall-clock time: a frozen peer
(SIGSTOP: its sockets stay open and nothing is read, like a dead radio link) must not slow the sender's rounds or
its edge to a healthy peer.
"""

from __future__ import annotations

import hashlib
import signal

import pytest
from procs.agent_harness import KEY, StatusWatcher
from procs.harness import Children, child_env, dummy_map, endpoint, free_port, wait_until
from procs.tcp_relay import CountingRelay

pytestmark = pytest.mark.timeout(240)
TEAM = "transfertest"
MAP_BYTES = 500_000  # per round (50 ms) and peer, so a sender that blocked would fill the socket buffers of a frozen
# peer within the test's window (checked: with the puts of old, congestion control BLOCK and no parts, node 1
# completed 12 rounds while node 2 completed 100)


@pytest.fixture
def net(tmp_path):
    port = free_port()
    watcher = StatusWatcher(TEAM, port)
    kids = Children(tmp_path, child_env(UDON_TEAM_KEY=KEY))
    yield watcher, kids, endpoint(port)
    kids.close()
    watcher.close()


def start_node(kids: Children, agent: int, listen: str, *connect: str, extra: tuple[str, ...] = ()) -> None:
    kids.start(
        f"node{agent}",
        "node_loop.py",
        "--team",
        TEAM,
        "--id",
        str(agent),
        "--listen",
        listen,
        "--connect",
        *connect,
        *extra,
    )


def test_an_8_mb_map_crosses_tcp_in_parts_with_shared_memory_off(net):
    """Shared memory is off by default (TransportConfig.shared_memory): on one machine the map still goes over
    TCP. Node 1 reaches node 2 only through a relay that counts the bytes; 8 MB arrive intact, 8 MB crossed it."""
    watcher, kids, wep = net
    big = 8_000_000
    port2 = free_port()
    with CountingRelay(port2) as relay:
        start_node(kids, 2, endpoint(port2), wep, extra=("--hash", "--no-gossip"))
        start_node(
            kids,
            1,
            endpoint(free_port()),
            wep,
            endpoint(relay.port),
            extra=("--payload-bytes", str(big), "--send-rounds", "1", "--no-gossip"),
        )
        try:
            assert watcher.bus.wait_for_peers({1, 2}, timeout=30), kids.logs()
            want = hashlib.sha256(dummy_map(1, 1, big)).hexdigest()
            wait_until(
                lambda: watcher.get(2, "last_map_sha", {}).get("1") == want,
                120,
                "node 2 to receive node 1's map whole",
                watcher.poll,
            )
            assert relay.forward >= big, f"only {relay.forward} bytes crossed TCP: shared memory carried the rest?"
            wait_until(
                lambda: watcher.edge(1, 2).get("maps_delivered") == 1,
                10,
                "node 2's receipt to reach node 1",
                watcher.poll,
            )
            assert watcher.edge(1, 2)["bytes_sent"] >= big and relay.backward < big // 100  # receipts are small
        except AssertionError:
            print(kids.logs())
            raise


@pytest.mark.slow
def test_a_frozen_peer_slows_neither_the_senders_rounds_nor_its_other_edge(net):
    watcher, kids, wep = net
    ep1 = endpoint(free_port())
    start_node(kids, 1, ep1, wep, extra=("--payload-bytes", str(MAP_BYTES)))
    for agent in (2, 3):
        start_node(kids, agent, endpoint(free_port()), wep, ep1)

    def got(agent: int, sender: int) -> int:
        return watcher.get(agent, "maps_from", {}).get(str(sender), 0)

    def wait(cond, timeout, what):
        return wait_until(cond, timeout, what, watcher.poll)

    def progress(rounds: int) -> tuple[int, int]:
        """While node 2 completes ``rounds`` rounds: (rounds node 1 completed, maps node 2 received from it)."""
        watcher.poll(0.0)
        r1, r2, m2 = watcher.round(1), watcher.round(2), got(2, 1)
        wait(lambda: watcher.round(2) >= r2 + rounds, 60, f"node 2 to complete {rounds} rounds")
        return watcher.round(1) - r1, got(2, 1) - m2

    try:
        assert watcher.bus.wait_for_peers({1, 2, 3}, timeout=60), kids.logs()
        wait(lambda: got(2, 1) >= 5 and got(3, 1) >= 5, 30, "nodes 2 and 3 to receive node 1's maps")
        rounds, maps = progress(100)  # counted in node 2's rounds (of the same length): all three healthy
        frozen = kids.procs["node3"]
        timeouts = watcher.edge(1, 3)["timeouts"]
        frozen.send_signal(signal.SIGSTOP)  # node 3 reads nothing more: node 1's edge to it stalls
        try:
            wait(lambda: watcher.edge(1, 3)["timeouts"] > timeouts, 30, "node 1's transfer to node 3 to stall")
            delivered = watcher.edge(1, 3)["maps_delivered"]
            rounds_frozen, maps_frozen = progress(100)
            assert maps > 10 and rounds_frozen >= 0.6 * rounds and maps_frozen >= 0.5 * maps, (
                f"with node 3 frozen node 1 did {rounds_frozen} rounds and node 2 got {maps_frozen} maps, against "
                f"{rounds} and {maps} before"
            )
            assert watcher.edge(1, 3)["maps_delivered"] == delivered and 2 in watcher.get(1, "peers")
            assert watcher.edge(1, 3)["queued_bytes"] <= 2 * MAP_BYTES  # one map waiting, the rest of one on its way
        finally:
            frozen.send_signal(signal.SIGCONT)
        m3 = got(3, 1)
        wait(lambda: got(3, 1) > m3 + 3, 40, "node 3 to receive node 1's maps again")
    except AssertionError:
        print(kids.logs())
        raise
