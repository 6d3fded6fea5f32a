"""Roster updates while a team runs (docs/security.md, "Roster updates"): `udon keys revoke` / `add`, then
`udon keys push` to a live udon-agent over loopback Zenoh, no restart.

Agents 0 and 1 run from their own copy of the key folder (the robots': team.key, roster.toml version 1, their keys);
the operator changes its folder and pushes. The test checks that agent 0 adopts each version (its status), refuses
robot 1 from then on and drops its replica, duals and anchor map (the checkpoint), admits the added robot 3, ignores or refuses what would bring robot 1 back (a replay of version 1, a version 9 the revoked robot signed), and after a restart from its version-1
roster.toml keeps the pushed roster (its checkpoint).
"""

from __future__ import annotations

import shutil
import signal
from dataclasses import replace

import pytest
from procs.agent_harness import StatusWatcher, events, start_agent, write_team
from procs.harness import Children, child_env, endpoint, free_port, wait_until
from typer.testing import CliRunner

from transport import keys
from transport.bus import ZenohBus
from transport.codec import Codec, CodecConfig, TeamSeal
from transport.codec.identity import ROSTER_FILE, Keyring, Roster, load_private_key
from transport.config import TransportConfig
from udon_mesh.agent.checkpoint import load_checkpoint
from udon_mesh.cli.main import app

TEAM = "rosterlive"
pytestmark = pytest.mark.slow


@pytest.fixture(autouse=True)
def cache(monkeypatch, tmp_path_factory):
    monkeypatch.setenv("UDON_CACHE", str(tmp_path_factory.mktemp("udon-cache")))
    monkeypatch.delenv("UDON_TEAM_KEY", raising=False)


def cli(*args: str) -> str:
    res = CliRunner().invoke(app, list(args))
    assert res.exit_code == 0, res.output
    return res.output


@pytest.mark.timeout(420)
def test_a_pushed_roster_revokes_and_admits_robots_without_a_restart(tmp_path):
    ops, robot = tmp_path / "keys", tmp_path / "robot"
    cli("keys", "init", "--agents", "3", "--out", str(ops), "--team", TEAM)
    robot.mkdir()
    for name in ("team.key", ROSTER_FILE, "agent_0.key", "agent_1.key"):  # two robots on this host
        shutil.copy2(ops / name, robot / name)
    config = write_team(tmp_path, TEAM, n_agents=3, every=5, transport={"keys": "robot", "encrypt": True})
    t = TransportConfig(team=TEAM, keys=str(ops), encrypt=True)
    watch_port, ep0, ep1 = free_port(), endpoint(free_port()), endpoint(free_port())
    watcher = StatusWatcher(TEAM, watch_port, t)
    kids = Children(tmp_path, child_env())
    opened: list[ZenohBus] = []

    def wait(cond, timeout, what):
        return wait_until(cond, timeout, what, watcher.poll)

    def member(agent: int) -> tuple[ZenohBus, Codec]:
        cfg = TransportConfig(team=TEAM, keys=str(ops), encrypt=True, connect=(ep0,), listen=("tcp/127.0.0.1:0",))
        bus = ZenohBus(cfg, agent, receive=(), seal=cfg.team_seal()).open()
        opened.append(bus)
        return bus, Codec(CodecConfig(team=TEAM), None, agent, keyring=cfg.keyring(agent))

    def ack(bus: ZenohBus, codec: Codec) -> None:
        body = {"target": 0, "epoch": 1, "life": 1, "version": 0, "held": []}
        bus.publish_ack(0, codec.encode_control("ack", body, to=0))

    def rejected(peer: int) -> dict:
        return watcher.get(0, "rejections", {}).get(str(peer), {})

    try:
        start_agent(kids, config, 0, ep0, endpoint(watch_port))
        start_agent(kids, config, 1, ep1, ep0, endpoint(watch_port))
        assert watcher.bus.wait_for_peers({0, 1}, timeout=150), kids.logs()
        wait(
            lambda: watcher.applied(0, 1) >= 2 and watcher.get(0, "roster_version") == 1, 90, "agent 0 to use 1's maps"
        )
        one = member(1)  # robot 1's key in other hands as well

        # robot 1 is lost: revoked and pushed; agent 0 drops it as a peer and refuses it from then on
        cli("keys", "revoke", "--dir", str(ops), "--agent", "1")
        out = cli("keys", "push", "--config", str(config), "--dir", str(ops), "--connect", ep0, "--timeout", "30")
        assert "every live agent confirmed it" in out, out
        wait(lambda: watcher.get(0, "roster_version") == 2, 30, "agent 0 to report roster version 2")
        wait(lambda: 1 not in watcher.get(0, "peers", [1]), 30, "agent 0 to drop robot 1")
        ack(*one)
        wait(lambda: rejected(1).get("unknown_signer", 0) >= 1, 30, "agent 0 to refuse robot 1")
        applied = watcher.applied(0, 1)
        # the status (network thread) says version 2 as soon as the node adopts it; the log line comes from the
        # agent's thread at its next round boundary
        wait(lambda: events(kids, 0, "roster"), 30, "agent 0 to log the roster it adopted")
        assert [e["version"] for e in events(kids, 0, "roster")] == [2]
        wait(lambda: watcher.get(1, "roster_version") == 2, 30, "agent 1 to adopt it too")  # and to map on alone
        wait(lambda: events(kids, 1, "revoked"), 30, "agent 1 to say it is revoked")
        assert rejected(1).get("bad_tag") is None  # it still holds the team key: rotation is not done (docs)

        # the version-1 roster again (a replay, e.g. by the revoked robot): ignored, robot 1 stays out
        operator = Codec(CodecConfig(team=TEAM), None, keys.OPERATOR_ID, keyring=t.keyring(keys.OPERATOR_ID))
        old = Roster.load(robot / ROSTER_FILE)
        one[0].publish_roster(operator.encode_control("roster", old.to_body(), version=old.version))
        wait(lambda: watcher.get(0, "ignored", {}).get("1", {}).get("stale", 0) >= 1, 30, "the replay to be ignored")
        # a version 9 that robot 1 signs itself, as if it were the operator: refused
        fake = Keyring(keys.OPERATOR_ID, load_private_key(ops / "agent_1.key"), roster=old)
        forger = Codec(CodecConfig(team=TEAM), None, keys.OPERATOR_ID, keyring=fake)
        one[0].publish_roster(forger.encode_control("roster", replace(old, version=9).to_body(), version=9))
        wait(lambda: rejected(1).get("bad_signature", 0) >= 1, 30, "the forged roster to be refused")
        assert watcher.get(0, "roster_version") == 2 and 1 not in watcher.get(0, "peers", [])

        # the team key is rotated: agent 0 opens its box and seals with the new key; robot 1 got no box, so its old
        # key no longer reads agent 0's (encrypted) traffic
        old_key = (ops / "team.key").read_bytes().strip()
        cli("keys", "rotate", "--dir", str(ops))
        watcher.bus.set_seal(watcher.bus.seal.rotated((ops / "team.key").read_bytes().strip(), 600))  # reads both
        cli("keys", "push", "--config", str(config), "--dir", str(ops), "--connect", ep0, "--timeout", "30")
        wait(lambda: watcher.get(0, "roster_version") == 3, 30, "agent 0 to report roster version 3")
        spy_cfg = TransportConfig(team=TEAM, connect=(ep0,), listen=("tcp/127.0.0.1:0",))
        spy = ZenohBus(spy_cfg, None, receive=("status",), seal=TeamSeal(old_key, encrypt=True)).open()
        opened.append(spy)
        wait(lambda: spy.gate_rejections().count(0, "bad_tag") >= 3, 30, "agent 0's statuses to be sealed anew")
        assert not [item for item in spy.poll() if item.sender == 0]
        wait(lambda: events(kids, 0, "roster")[-1]["version"] == 3, 30, "agent 0 to log roster version 3")

        # robot 3 joins: added and pushed, its token is admitted without a restart of agent 0
        cli("keys", "add", "--dir", str(ops), "--agent", "3")
        cli("keys", "push", "--config", str(config), "--dir", str(ops), "--connect", ep0, "--timeout", "30")
        wait(lambda: watcher.get(0, "roster_version") == 4, 30, "agent 0 to report roster version 4")
        three = member(3)
        wait(lambda: 3 in watcher.get(0, "peers", []), 30, "agent 0 to admit robot 3")
        ack(*three)

        # a restart from the robot's own roster.toml (still version 1): the checkpoint keeps version 3
        proc = kids.procs.pop("agent0")
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 0, kids.logs()
        proc.stdin.close()
        assert kids.procs["agent1"].poll() is None and watcher.applied(0, 1) == applied  # nothing of 1 since
        state = load_checkpoint(tmp_path / "checkpoints" / "agent_0.ckpt", expect={"agent_id": 0})
        assert 1 not in state["agent"]["algorithm"]["duals"] and 1 not in state["agent"]["algorithm"]["last"]
        assert 1 not in state["protocol"]["receiver"]["replicas"]  # its replica, duals and anchor map: gone
        watcher.forget(0)
        start_agent(kids, config, 0, ep0, endpoint(watch_port))
        wait(lambda: events(kids, 0, "resumed") and watcher.round(0) >= 1, 150, "agent 0 to resume")
        assert watcher.get(0, "roster_version") == 4
        spy.poll()
        sealed_anew = spy.gate_rejections().count(0, "bad_tag")
        wait(lambda: spy.gate_rejections().count(0, "bad_tag") > sealed_anew + 2, 60, "the new process's new seal")
        assert not [item for item in spy.poll() if item.sender == 0]  # its team.key file is still the old one
        wait(lambda: 3 in watcher.get(0, "peers", []) and 1 not in watcher.get(0, "peers", [1]), 30, "the peers")
        assert rejected(3) == {}, watcher.get(0, "rejections")
    except AssertionError:
        print(kids.logs())
        raise
    finally:
        for bus in reversed(opened):
            bus.close()
        kids.close()
        watcher.close()
