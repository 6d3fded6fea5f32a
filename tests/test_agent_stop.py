"""udon-agent stops cleanly while a peer's link is down: final checkpoint first, then the network thread, then
Zenoh (whose close may wait up to 10 s to flush a dead link: not waited for), and no shared memory.

Real udon-agent processes (tests/procs/agent_cli.py) on loopback Zenoh, a tiny team (tests/procs/agent_harness.py);
the peer's link is "down" because the peer is frozen (SIGSTOP: its sockets stay open, it reads nothing, as a cut
radio link before the lease expires). The test waits on liveliness and signed status messages.
"""

from __future__ import annotations

import signal
import time
from pathlib import Path

import pytest
from procs.agent_harness import KEY, StatusWatcher, events, start_agent, write_team
from procs.harness import Children, child_env, endpoint, free_port, wait_until

from udon_mesh.agent.checkpoint import read_checkpoint_map

TEAM = "stoptest"
STOP_S = 5.0  # issue 17: the process exits within 5 s on any link


@pytest.fixture(autouse=True)
def env(monkeypatch, tmp_path_factory):
    monkeypatch.setenv("UDON_TEAM_KEY", KEY)
    monkeypatch.setenv("UDON_CACHE", str(tmp_path_factory.mktemp("udon-cache")))


def shared_memory_maps(pid: int) -> list[str]:
    """The /dev/shm files process ``pid`` has mapped (Zenoh's shared-memory segments would be there)."""
    return [line.split()[-1] for line in Path(f"/proc/{pid}/maps").read_text().splitlines() if "/dev/shm/" in line]


@pytest.mark.timeout(180)
def test_sigterm_with_a_frozen_peer_writes_the_final_checkpoint_and_exits_within_5_s(tmp_path):
    config = write_team(tmp_path, TEAM, n_agents=2, every=50)
    port = free_port()
    watcher, wep = StatusWatcher(TEAM, port), endpoint(port)
    kids = Children(tmp_path, child_env(UDON_TEAM_KEY=KEY))
    ep = [endpoint(free_port()) for _ in range(2)]

    def wait(cond, timeout, what):
        return wait_until(cond, timeout, what, watcher.poll)

    try:
        start_agent(kids, config, 0, ep[0], wep)
        start_agent(kids, config, 1, ep[1], wep, ep[0])
        assert watcher.bus.wait_for_peers({0, 1}, timeout=90), kids.logs()
        wait(lambda: watcher.applied(0, 1) > 1 and watcher.applied(1, 0) > 1, 90, "agents 0 and 1 to apply maps")
        agent0, agent1 = kids.procs["agent0"], kids.procs["agent1"]
        assert shared_memory_maps(agent0.pid) == [], "Zenoh shared memory is on"
        timeouts = watcher.edge(0, 1)["timeouts"]
        agent1.send_signal(signal.SIGSTOP)
        try:
            wait(lambda: watcher.edge(0, 1)["timeouts"] > timeouts, 30, "agent 0's transfer to agent 1 to stall")
            last = watcher.round(0)
            kids.procs.pop("agent0")
            signalled = time.time()
            agent0.send_signal(signal.SIGTERM)
            code = agent0.wait(timeout=30)
            exited = time.time() - signalled
        finally:
            agent1.send_signal(signal.SIGCONT)
        agent0.stdin.close()
        stop = events(kids, 0, "stop")[-1]
        final = read_checkpoint_map(tmp_path / "checkpoints" / "agent_0.ckpt")
        assert code == 0 and "Traceback" not in (tmp_path / "agent0.log").read_text()
        assert final.round == stop["round"] >= last and final.written_at >= signalled  # the final checkpoint
        assert exited < STOP_S, f"SIGTERM to exit took {exited:.1f} s (zenoh closed: {stop.get('zenoh_closed')})"
    except AssertionError:
        print(kids.logs())
        raise
    finally:
        kids.close()
        watcher.close()
