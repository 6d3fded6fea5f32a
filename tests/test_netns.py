"""The network-namespace testbed of benchmarks/bench_netns.py (benchmarks/netns.py): hosts, tbf caps, cuts and a
clean-up that also happens on an exception or a signal; and a tbf-capped link over real Zenoh.

Skipped, with the reason, where network namespaces cannot be made (not root, no iproute2, a restricted container).
The Zenoh test runs tests/procs/node_loop.py processes inside the namespaces; they write their status bodies to
files, which the test (outside their network) waits on, counting rounds, never wall-clock time.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import pytest
from procs.harness import REPO, Children, child_env, wait_until

sys.path.insert(0, str(REPO / "benchmarks"))
from netns import Testbed, available  # noqa: E402

WHY_NOT = available()
pytestmark = [pytest.mark.timeout(180), pytest.mark.skipif(WHY_NOT is not None, reason=f"no namespaces: {WHY_NOT}")]
KEY = "netns-test-team-key-0123456789abcdef"
TEAM = "netnstest"
ECHO = (
    "import socket,sys\ns=socket.create_server((sys.argv[1],7000))\n"
    "while True:\n c,_=s.accept();c.sendall(c.recv(64));c.close()"
)
CALL = (
    "import socket,sys\ntry:\n c=socket.create_connection((sys.argv[1],7000),timeout=2);c.sendall(b'hi');"
    "print(c.recv(64).decode())\nexcept OSError as e: print(type(e).__name__)"
)


def namespaces(prefix: str) -> list[str]:
    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    return [line.split()[0] for line in out.splitlines() if line.startswith(prefix)]


def call(net: Testbed, src: int, dst: int) -> str:
    done = subprocess.run(
        net.command(src, [sys.executable, "-c", CALL, net.address(dst)]), capture_output=True, text=True, timeout=30
    )
    return done.stdout.strip()


def test_hosts_talk_over_their_links_which_caps_and_cuts_change(tmp_path):
    with Testbed(2, shm_root=tmp_path) as net:
        prefix = net.prefix
        assert len(namespaces(prefix)) == 4  # switch, two robots, observer
        host_addrs = subprocess.run(["ip", "-o", "addr"], capture_output=True, text=True).stdout
        assert "10.77.0." not in host_addrs, "an address leaked into the host's namespace"
        server = subprocess.Popen(net.command(1, [sys.executable, "-c", ECHO, net.address(1)]))
        try:
            wait_until(lambda: call(net, 0, 1) == "hi", 30, "robot 0 to reach robot 1", time.sleep)
            net.cap("256kbit")
            assert "tbf" in net.qdisc(0) and "rate 256Kbit" in net.qdisc(0)
            assert call(net, 0, 1) == "hi"
            net.cut(0)
            assert call(net, 0, 1) in ("OSError", "TimeoutError")  # ENETUNREACH: its link is down
            net.restore(0)
            wait_until(lambda: call(net, 0, 1) == "hi", 30, "the restored link to carry again", time.sleep)
            net.cap(None)
            assert "tbf" not in net.qdisc(0)
        finally:
            server.kill()
            server.wait()
        assert (tmp_path / "robot0").is_dir()  # command() gave robot 0 its own /dev/shm folder
    assert namespaces(prefix) == []


def test_the_testbed_is_removed_on_an_exception_and_on_sigint_or_sigterm():
    with pytest.raises(RuntimeError, match="inside the testbed"):
        with Testbed(1) as net:
            prefix = net.prefix
            raise RuntimeError("an error inside the testbed")
    assert namespaces(prefix) == []
    for sig in (signal.SIGINT, signal.SIGTERM):
        holder = subprocess.Popen(
            [sys.executable, str(REPO / "benchmarks" / "netns.py"), "--hold", "2"], stdout=subprocess.PIPE, text=True
        )
        prefix = None
        try:
            line = holder.stdout.readline()
            assert line.startswith("ready "), line
            prefix = line.split()[1]
            assert len(namespaces(prefix)) == 4
            holder.send_signal(sig)
            holder.wait(timeout=30)
        finally:
            if holder.poll() is None:  # only on a failure above: kill it and delete what its clean-up did not
                holder.kill()
                holder.wait()
                for ns in namespaces(prefix) if prefix else []:
                    subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        assert namespaces(prefix) == [], f"{signal.Signals(sig).name} left {namespaces(prefix)}"


class Nodes:
    """tests/procs/node_loop.py processes, one in each robot's namespace, and their status files."""

    def __init__(self, net: Testbed, tmp_path, *, connect_all: bool, payload: dict[int, int]):
        self.kids = Children(tmp_path, child_env(UDON_TEAM_KEY=KEY))
        self.files = {i: tmp_path / f"status{i}.json" for i in range(net.robots)}
        eps = [f"tcp/{net.address(i)}:7447" for i in range(net.robots)]
        for i in range(net.robots):
            connect = [e for e in eps if e != eps[i]] if connect_all else [] if i == 0 else [eps[0]]
            extra = ["--payload-bytes", str(payload[i])] if i in payload else []
            extra += ["--no-gossip"] if connect_all else []
            self.kids.start(
                f"node{i}",
                "node_loop.py",
                "--team",
                TEAM,
                "--id",
                str(i),
                "--listen",
                eps[i],
                "--connect",
                *connect,
                "--status-file",
                str(self.files[i]),
                *extra,
                "--max-s",
                "170",
                prefix=tuple(net.command(i, [])),
            )

    def status(self, i: int) -> dict:
        try:
            return json.loads(self.files[i].read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return {}

    def got(self, i: int, sender: int) -> int:
        """Maps node ``i`` received from ``sender``."""
        return self.status(i).get("maps_from", {}).get(str(sender), 0)

    def edge(self, src: int, dst: int) -> dict:
        return next((e for e in self.status(src).get("edges_out", []) if e["dst"] == dst), {})

    def poll(self, timeout: float) -> None:
        """Until a node writes its next status (every 0.2 s) or ``timeout`` passes."""

        def stamps() -> list[int]:
            return [f.stat().st_mtime_ns if f.exists() else 0 for f in self.files.values()]

        seen, deadline = stamps(), time.monotonic() + timeout
        while time.monotonic() < deadline and seen == stamps():
            time.sleep(0.02)

    def rounds(self, i: int, n: int) -> None:
        """Until node ``i`` did ``n`` more rounds."""
        r = self.status(i)["round"]
        wait_until(lambda: self.status(i)["round"] >= r + n, 60, f"node {i} to do {n} rounds", self.poll)

    def close(self) -> None:
        self.kids.close()


@pytest.mark.slow
def test_a_tbf_capped_link_slows_neither_the_senders_rounds_nor_its_other_edge(tmp_path):
    """Node 0 sends 100 kB maps every 50 ms round to nodes 1 and 2; then robot 2's link is capped to 256 kbit/s
    (tbf, both directions): node 0 keeps its pace and its edge to node 1, and still gets maps through to node 2."""
    with Testbed(3) as net:
        nodes = Nodes(net, tmp_path, connect_all=False, payload={0: 100_000})

        def progress(rounds: int) -> tuple[int, int]:  # counted in node 1's rounds (of the same length)
            r0, m1 = nodes.status(0)["round"], nodes.got(1, 0)
            nodes.rounds(1, rounds)
            return nodes.status(0)["round"] - r0, nodes.got(1, 0) - m1

        try:
            wait_until(
                lambda: nodes.got(1, 0) >= 5 and nodes.got(2, 0) >= 5,
                90,
                "nodes 1 and 2 to receive node 0's maps",
                nodes.poll,
            )
            rounds, maps = progress(100)
            net.cap("256kbit", robots=[2])
            delivered, superseded = nodes.edge(0, 2)["maps_delivered"], nodes.edge(0, 2)["maps_superseded"]
            rounds_capped, maps_capped = progress(100)
            assert maps > 10 and rounds_capped >= 0.6 * rounds and maps_capped >= 0.5 * maps, (
                f"capped: {rounds_capped} rounds, {maps_capped} maps; before: {rounds}, {maps}"
            )
            wait_until(
                lambda: nodes.edge(0, 2)["maps_delivered"] > delivered, 60, "a map to cross the capped link", nodes.poll
            )
            assert nodes.edge(0, 2)["maps_superseded"] > superseded  # the newest map replaced waiting ones
            wait_until(
                lambda: nodes.edge(0, 2)["rate_bytes_per_s"] < 40_000, 30, "the edge's rate to show the cap", nodes.poll
            )
            logs = nodes.kids.logs()
            assert "Closing transport" not in logs, logs
        except AssertionError:
            print(nodes.kids.logs())
            raise
        finally:
            nodes.close()


@pytest.mark.slow
def test_a_cut_robot_leaves_after_its_lease_and_the_others_go_on(tmp_path):
    """Three nodes, each connected to the others (as udon-agents are), send 20 kB maps every 50 ms round on 2 Mbit/s
    links. Robot 2's link goes down: nodes 0 and 1 see it leave after the lease (5 s), their maps to each other keep
    coming through the 400 rounds after that, and no transport is closed for a blocked queue.

    Closing the dead link holds one of Zenoh's RX threads in the kernel for 10 s (SO_LINGER); with Zenoh's default
    two RX threads the survivors' maps to each other stopped for those 10 s (newest map 9.6-11.1 s old in 9 of 10
    runs); with 16 RX threads, a close that ran on Zenoh's net runtime (2 threads) instead still stopped them for
    6.0-10.4 s in 4 of 26 runs. transport.session gives Zenoh 16 RX and 8 net threads, so the maps must keep coming
    (docs/network.md, "Departures")."""
    with Testbed(3) as net:
        net.cap("2mbit")
        nodes = Nodes(net, tmp_path, connect_all=True, payload={i: 20_000 for i in range(3)})
        try:
            wait_until(
                lambda: all(nodes.got(i, j) >= 5 for i in range(3) for j in range(3) if i != j),
                90,
                "every node to receive maps of every other",
                nodes.poll,
            )
            net.cut(2)
            cut = time.monotonic()
            wait_until(
                lambda: 2 not in nodes.status(0)["peers"] and 2 not in nodes.status(1)["peers"],
                30,
                "nodes 0 and 1 to see robot 2 leave",
                nodes.poll,
            )
            left_s = time.monotonic() - cut
            got = nodes.got(1, 0), nodes.got(0, 1)
            oldest = 0.0
            end = nodes.status(1)["round"] + 400
            while nodes.status(1)["round"] < end:
                nodes.poll(0.2)
                oldest = max(oldest, *(nodes.edge(a, b).get("newest_map_age_s") or 0.0 for a, b in ((0, 1), (1, 0))))
            assert 4.0 <= left_s <= 12.0, f"robot 2 left {left_s:.1f} s after the cut (lease 5 s)"
            assert oldest < 5.0, f"the maps between nodes 0 and 1 were {oldest:.1f} s old after robot 2 left"
            assert nodes.got(1, 0) - got[0] > 50 and nodes.got(0, 1) - got[1] > 50
            assert nodes.edge(0, 1)["newest_map_age_s"] < 3.0 and nodes.edge(1, 0)["newest_map_age_s"] < 3.0
            logs = nodes.kids.logs()
            assert "Closing transport" not in logs, logs
        except AssertionError:
            print(nodes.kids.logs())
            raise
        finally:
            nodes.close()
