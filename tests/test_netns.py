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
ECHO = ("import socket,sys\ns=socket.create_server((sys.argv[1],7000))\n"
        "while True:\n c,_=s.accept();c.sendall(c.recv(64));c.close()")
CALL = ("import socket,sys\ntry:\n c=socket.create_connection((sys.argv[1],7000),timeout=2);c.sendall(b'hi');"
        "print(c.recv(64).decode())\nexcept OSError as e: print(type(e).__name__)")


def namespaces(prefix: str) -> list[str]:
    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    return [line.split()[0] for line in out.splitlines() if line.startswith(prefix)]


def call(net: Testbed, src: int, dst: int) -> str:
    done = subprocess.run(net.command(src, [sys.executable, "-c", CALL, net.address(dst)]), capture_output=True,
                          text=True, timeout=30)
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
        holder = subprocess.Popen([sys.executable, str(REPO / "benchmarks" / "netns.py"), "--hold", "2"],
                                  stdout=subprocess.PIPE, text=True)
        try:
            line = holder.stdout.readline()
            assert line.startswith("ready "), line
            prefix = line.split()[1]
            assert len(namespaces(prefix)) == 4
            holder.send_signal(sig)
            holder.wait(timeout=30)
        finally:
            if holder.poll() is None:
                holder.kill()
        assert namespaces(prefix) == [], f"{signal.Signals(sig).name} left {namespaces(prefix)}"


def test_a_tbf_capped_link_slows_neither_the_senders_rounds_nor_its_other_edge(tmp_path):
    """Node 0 sends 100 kB maps every 50 ms round to nodes 1 and 2; then robot 2's link is capped to 256 kbit/s
    (tbf, both directions): node 0 keeps its pace and its edge to node 1, and still gets maps through to node 2."""
    with Testbed(3) as net:
        kids = Children(tmp_path, child_env(UDON_TEAM_KEY=KEY))
        files = {i: tmp_path / f"status{i}.json" for i in range(3)}
        ep0 = f"tcp/{net.address(0)}:7447"
        for i in range(3):
            extra = ["--payload-bytes", "100000"] if i == 0 else []
            kids.start(f"node{i}", "node_loop.py", "--team", TEAM, "--id", str(i), "--listen",
                       f"tcp/{net.address(i)}:7447", "--connect", *([] if i == 0 else [ep0]), "--status-file",
                       str(files[i]), *extra, "--max-s", "170", prefix=tuple(net.command(i, [])))

        def status(i: int) -> dict:
            try:
                return json.loads(files[i].read_text())
            except (FileNotFoundError, json.JSONDecodeError):
                return {}

        def got(i: int) -> int:
            return status(i).get("maps_from", {}).get("0", 0)

        def edge(dst: int) -> dict:
            return next((e for e in status(0).get("edges_out", []) if e["dst"] == dst), {})

        def progress(rounds: int) -> tuple[int, int]:
            r0, r1, m1 = status(0)["round"], status(1)["round"], got(1)
            wait_until(lambda: status(1)["round"] >= r1 + rounds, 60, f"node 1 to do {rounds} rounds", poll)
            return status(0)["round"] - r0, got(1) - m1

        def poll(timeout: float) -> None:
            """Until a node writes its next status (every 0.2 s) or ``timeout`` passes."""
            seen = [f.stat().st_mtime_ns if f.exists() else 0 for f in files.values()]
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline and seen == [f.stat().st_mtime_ns if f.exists() else 0
                                                            for f in files.values()]:
                time.sleep(0.02)

        try:
            wait_until(lambda: got(1) >= 5 and got(2) >= 5, 90, "nodes 1 and 2 to receive node 0's maps", poll)
            rounds, maps = progress(100)  # counted in node 1's rounds (of the same length)
            net.cap("256kbit", robots=[2])
            delivered, superseded = edge(2)["maps_delivered"], edge(2)["maps_superseded"]
            rounds_capped, maps_capped = progress(100)
            assert maps > 10 and rounds_capped >= 0.6 * rounds and maps_capped >= 0.5 * maps, \
                f"capped: {rounds_capped} rounds, {maps_capped} maps; before: {rounds}, {maps}"
            wait_until(lambda: edge(2)["maps_delivered"] > delivered, 60, "a map to cross the capped link", poll)
            assert edge(2)["maps_superseded"] > superseded  # the newest map replaced waiting ones
            wait_until(lambda: edge(2)["rate_bytes_per_s"] < 40_000, 30, "the edge's rate to show the cap", poll)
            logs = kids.logs()
            assert "Closing transport" not in logs, logs
        except AssertionError:
            print(kids.logs())
            raise
        finally:
            kids.close()
