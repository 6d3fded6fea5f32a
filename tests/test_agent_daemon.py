"""udon-agent daemons as real processes on loopback Zenoh, plus the daemon's resume logic in-process.

Agents run tests/procs/agent_cli.py (the udon-agent entrypoint; it SIGTERMs itself when the test closes its
stdin) on a tiny synthetic room (30 frames of 64 x 48, a 4096-entry grid, 128 rays, B = 2). The test waits on
liveliness and on the agents' signed status messages (round, maps_applied, policy_version), never on sleeps.
"""

from __future__ import annotations

import io
import json
import re
import signal
import socket
import time

import pytest
from procs.agent_harness import KEY, StatusWatcher, events, start_agent, write_team
from procs.harness import Children, child_env, endpoint, free_port, wait_until
from typer.testing import CliRunner

from udon_mesh.agent.checkpoint import read_checkpoint_map
from udon_mesh.agent.config import daemon_config, load_team_config
from udon_mesh.agent.daemon import AgentDaemon
from udon_mesh.agent.status import StatusLog, read_events
from udon_mesh.cli.agent import app as agent_app
from udon_mesh.cli.link import app as link_app

TEAM = "agenttest"


@pytest.fixture(scope="session")
def frame_cache(tmp_path_factory):
    """One rendered-frame cache for every test here (the tiny room renders the same frames each time)."""
    return tmp_path_factory.mktemp("udon-cache")


@pytest.fixture(autouse=True)
def env(monkeypatch, frame_cache):
    monkeypatch.setenv("UDON_TEAM_KEY", KEY)
    monkeypatch.setenv("UDON_CACHE", str(frame_cache))


def link(*args: str):
    return CliRunner().invoke(link_app, list(args), env={"COLUMNS": "200", "UDON_TEAM_KEY": KEY})


@pytest.mark.timeout(420)
@pytest.mark.slow
def test_team_discovery_restart_partition_and_sigterm(tmp_path):
    config = write_team(tmp_path, TEAM, n_agents=3, every=5)
    watch_port = free_port()
    watcher = StatusWatcher(TEAM, watch_port)
    kids = Children(tmp_path, child_env(UDON_TEAM_KEY=KEY))  # UDON_CACHE: the env fixture's
    wep, ep = endpoint(watch_port), [endpoint(free_port()) for _ in range(3)]
    connect = {0: (wep,), 1: (wep, ep[0]), 2: (wep, ep[0])}
    ckpt = {i: tmp_path / "checkpoints" / f"agent_{i}.ckpt" for i in range(3)}

    def wait(cond, timeout, what):
        return wait_until(cond, timeout, what, watcher.poll)

    def advance(agents, n, timeout=40):
        """Wait until each of ``agents`` has completed ``n`` more rounds (counted from their newest status)."""
        watcher.poll(0.0)  # statuses queued while the test did something else: start from the newest
        start = {a: watcher.round(a) for a in agents}
        wait(
            lambda: all(watcher.round(a) >= start[a] + n for a in agents),
            timeout,
            f"agents {agents} to complete {n} more rounds",
        )

    try:
        # 1. two agents discover each other and exchange maps
        start_agent(kids, config, 0, ep[0], *connect[0])
        start_agent(kids, config, 1, ep[1], *connect[1])
        assert watcher.bus.wait_for_peers({0, 1}, timeout=120), kids.logs()  # start-up: imports, kernel load
        wait(lambda: watcher.applied(0, 1) > 0 and watcher.applied(1, 0) > 0, 60, "agents 0 and 1 to apply maps")
        r0 = watcher.round(0)
        wait(lambda: watcher.round(0) > r0 + 2 and watcher.applied(0, 1) > 2, 30, "rounds and deliveries to grow")
        assert watcher.get(0, "peers") == [1] and watcher.get(0, "method") == "udon"

        # udon-link status shows the daemons
        res = link("status", "--once", "--json", "--config", str(config), "--connect", ep[0])
        assert res.exit_code == 0, res.output
        rows = json.loads(res.output)
        assert {a["agent"] for a in rows["agents"]} == {0, 1} and all(a["round"] > 0 for a in rows["agents"])

        # 2. a late joiner is discovered by both and starts receiving
        start_agent(kids, config, 2, ep[2], *connect[2])
        assert watcher.bus.wait_for_peers({2}, timeout=120), kids.logs()  # start-up (imports) can be slow on busy cores
        wait(
            lambda: (
                watcher.applied(2, 0) > 0
                and watcher.applied(2, 1) > 0
                and watcher.applied(0, 2) > 0
                and watcher.applied(1, 2) > 0
            ),
            60,
            "the late joiner 2 to exchange maps with 0 and 1",
        )

        # 3. udon-link partition 1 cuts it off: its deliveries stop growing, the others' go on
        res = link("partition", "1", "--config", str(config), "--connect", ep[0], "--timeout", "15")
        assert res.exit_code == 0, res.output
        assert all(f"{s} -> {d}: DOWN" in res.output for s, d in ((0, 1), (1, 0), (1, 2), (2, 1))), res.output
        cut = int(res.output.split("policy version ")[1].split()[0])
        # maps whose parts left before the cut are applied by now, everywhere (parts in flight need a few rounds)
        advance([0, 1, 2], 10)
        frozen = (watcher.applied(1), watcher.applied(0, 1), watcher.applied(2, 1))
        between = watcher.applied(0, 2)
        advance([0, 1, 2], 3)
        assert (watcher.applied(1), watcher.applied(0, 1), watcher.applied(2, 1)) == frozen
        assert watcher.applied(0, 2) > between and watcher.get(1, "policy_version") == cut

        # 4. kill -9 of agent 1 after a checkpoint; the others keep mapping; the same command resumes it, and it
        #    adopts the cut from its peers (the policy survives the restart)
        wait(lambda: (watcher.get(1, "checkpoint_round") or 0) >= 5, 30, "agent 1's first checkpoint")
        kids.kill("agent1", signal.SIGKILL)
        saved = read_checkpoint_map(ckpt[1])
        assert saved.round >= 5 and saved.agent_id == 1 and saved.team == TEAM
        wait(lambda: 1 not in watcher.bus.peers(), 20, "agent 1 to disappear")
        advance([0, 2], 2)
        watcher.forget(1)
        start_agent(kids, config, 1, ep[1], *connect[1])
        wait(lambda: watcher.get(1, "policy_version") == cut, 120, "the restarted agent 1 to adopt the cut")  # start-up
        assert watcher.round(1) >= saved.round, "resumed from its checkpoint, not from round 0"
        resumed = events(kids, 1, "resumed")
        assert resumed and resumed[-1]["round"] == saved.round and resumed[-1]["continue_round"] >= saved.round
        frozen = watcher.applied(1)
        advance([1], 3)
        assert watcher.applied(1) == frozen

        # 5. heal restores the exchange with the restarted agent, both ways
        res = link("heal", "1", "--config", str(config), "--connect", ep[0], "--timeout", "15")
        assert res.exit_code == 0, res.output
        sent_to = (watcher.applied(0, 1), watcher.applied(2, 1))
        wait(
            lambda: (
                watcher.applied(1, 0)
                and watcher.applied(1, 2)
                and watcher.applied(1) > frozen + 2
                and watcher.applied(0, 1) > sent_to[0]
                and watcher.applied(2, 1) > sent_to[1]
            ),
            40,
            "agent 1 and its peers to exchange maps again after heal",
        )

        # 6. SIGTERM: the current round ends, a final checkpoint of it is written, exit 0; a second SIGTERM at
        #    once (what a dying multi-threaded parent's PR_SET_PDEATHSIG sends) does not abort that
        last = watcher.round(0)
        proc = kids.procs.pop("agent0")
        signalled = time.time()
        proc.send_signal(signal.SIGTERM)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
        proc.stdin.close()
        final = read_checkpoint_map(ckpt[0])
        stop = events(kids, 0, "stop")[-1]
        assert final.round >= last and stop["round"] == final.round and final.written_at >= signalled
        # the checkpoint is on disk within a round or so (then the interpreter's shutdown, ~1 s unloaded: torch)
        assert stop["time"] - signalled < 8, f"SIGTERM to final checkpoint took {stop['time'] - signalled:.1f} s"
        advance([1, 2], 2)  # the others keep mapping without agent 0
    except AssertionError:
        print(kids.logs())
        raise
    finally:
        kids.close()
        watcher.close()


def test_corrupt_checkpoint_is_set_aside_with_a_clear_message(tmp_path):
    config = write_team(tmp_path, TEAM, n_agents=2)
    ckpt = tmp_path / "checkpoints" / "agent_1.ckpt"
    ckpt.parent.mkdir()
    ckpt.write_bytes(b"PK\x03\x04 not really a checkpoint")
    res = CliRunner().invoke(
        agent_app,
        [
            "--id",
            "1",
            "-d",
            "tiny",
            "-c",
            str(config),
            "--listen",
            endpoint(free_port()),
            "--rounds",
            "3",
            "--log-json",
        ],
    )
    assert res.exit_code == 0, res.output
    lines = [json.loads(line) for line in res.stdout.splitlines() if line.startswith("{")]
    rejected = [e for e in lines if e["event"] == "checkpoint_rejected"]
    assert len(rejected) == 1 and "unreadable" in rejected[0]["message"] and "starting fresh" in rejected[0]["message"]
    aside = list(ckpt.parent.glob("agent_1.ckpt.corrupt-*"))
    assert len(aside) == 1 and aside[0].read_bytes().startswith(b"PK\x03\x04 not")
    assert read_checkpoint_map(ckpt).round == 3  # a fresh run wrote a good one


def test_resume_restores_the_whole_state_in_process(tmp_path):
    team = load_team_config(write_team(tmp_path, TEAM, n_agents=2, every=2, period=0.0))
    cfg = daemon_config(team, 0, "tiny", listen=[endpoint(free_port())], rounds=4)
    log = StatusLog(0, json_lines=True, stream=io.StringIO())
    first = AgentDaemon(cfg, log=log)
    assert first.run()["round"] == 4
    saved = read_checkpoint_map(cfg.checkpoint_path)
    assert saved.round == 4 and saved.frames_mapped == 4 and saved.config["team"]["name"] == TEAM

    # a clean (exit) checkpoint continues at its round; the state is the one saved
    again = AgentDaemon(cfg, log=log)
    assert again.resume()
    assert again.agent.round == 4 and again.cursor == 4 and again.mapper.steps == first.mapper.steps
    assert (again.mapper.theta.detach() == saved.theta).all() and (again.mapper.counters == saved.counters).all()
    assert (
        again.mapper.optimizer.state_dict()["state"][0]["step"]
        == first.mapper.optimizer.state_dict()["state"][0]["step"]
    )

    # a periodic checkpoint (the process was killed after it) continues K rounds later: peers may hold those
    # versions already
    again.checkpoint(clean=False)
    third = AgentDaemon(cfg, log=log)
    assert third.resume() and third.agent.round == 4 + team.checkpoint.every_rounds


def test_frame_rate_paces_the_stream_and_mapping_goes_on(tmp_path):
    team = load_team_config(write_team(tmp_path, TEAM, n_agents=2, every=0, period=0.0))
    # one frame every 20 s: the first arrives at once, the rounds after it map without a new frame
    cfg = daemon_config(team, 1, "tiny", listen=[endpoint(free_port())], frame_rate=0.05, rounds=3)
    out = io.StringIO()
    began = time.monotonic()
    summary = AgentDaemon(cfg, log=StatusLog(1, json_lines=True, stream=out, period_s=0.0)).run()
    assert time.monotonic() - began < 20, "too slow a machine for this test"
    assert (summary["frames"], summary["round"]) == (1, 3)
    rounds = [e for e in map(json.loads, out.getvalue().splitlines()) if e["event"] == "round"]
    assert [(e["round"], e["frames"], e["frames_total"]) for e in rounds] == [(1, 1, 15), (2, 1, 15), (3, 1, 15)]


@pytest.mark.parametrize(
    "args, match",
    [
        (["-d", "nope"], "dataset 'nope' is neither a dataset name"),
        (["--id", "7"], "agent id 7 is out of range: the team has 2 agents"),
        (["--device", "cuda"], "CUDA is not available|device"),
        (["--duration", "soon"], "--duration must be seconds"),
        (["--frame-rate", "-1"], "--frame-rate must be > 0"),
    ],
)
def test_user_mistakes_are_one_line_errors(tmp_path, args, match):
    config = write_team(tmp_path, TEAM, n_agents=2)
    base = ["--id", "1", "-d", "tiny", "-c", str(config), "--listen", endpoint(free_port()), "--rounds", "1"]
    res = CliRunner().invoke(agent_app, base + args)
    if "cuda" in args and res.exit_code == 0:
        pytest.skip("this machine has CUDA")
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output
    assert res.output.startswith("error: ") and re.search(match, res.output), res.output


def test_port_in_use_is_a_clear_error(tmp_path):
    config = write_team(tmp_path, TEAM, n_agents=2)
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        res = CliRunner().invoke(
            agent_app, ["--id", "0", "-d", "tiny", "-c", str(config), "--listen", endpoint(port), "--rounds", "1"]
        )
    assert res.exit_code == 2 and "already in use" in res.output and "Traceback" not in res.output, res.output


def test_read_events_skips_human_lines_and_a_line_cut_short(tmp_path):
    log = tmp_path / "agent.log"
    log.write_text(
        'agent 1 | round 3\n{"event": "start", "round": 0}\n[1, 2]\n{"event": "round", "round": 1}\n'
        '{"event": "stop", "rou'
    )
    assert [e["event"] for e in read_events(log)] == ["start", "round"]
    assert read_events(log, "round") == [{"event": "round", "round": 1}]
    assert read_events(tmp_path / "missing.log") == []
