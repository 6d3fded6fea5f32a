"""A live udon-agent of an encrypted team with per-robot keys, attacked over loopback Zenoh (docs/security.md).

One `udon-agent` (agent 0 of a roster 0, 1, 2 made by `udon keys init`, `encrypt = true`); in this process: an
outsider without keys, a member holding agent 1's key, and the operator. The test waits on the agent's signed
status messages, never on bare sleeps, and checks that every attack is a counted rejection while the agent maps
on, and that an operator table captured earlier and replayed after a restart is ignored.
"""

from __future__ import annotations

import signal

import pytest
import zenoh
from procs.agent_harness import StatusWatcher, events, start_agent, write_team
from procs.harness import Children, child_env, endpoint, free_port, wait_until
from typer.testing import CliRunner

from transport import keys
from transport.bus import ZenohBus
from transport.codec import Codec, CodecConfig
from transport.config import TransportConfig
from udon_mesh.cli.main import app

TEAM = "trustlive"
OPERATOR = keys.OPERATOR_ID


@pytest.fixture(autouse=True)
def cache(monkeypatch, tmp_path_factory):
    monkeypatch.setenv("UDON_CACHE", str(tmp_path_factory.mktemp("udon-cache")))
    monkeypatch.delenv("UDON_TEAM_KEY", raising=False)


def session(connect: str) -> zenoh.Session:
    """A raw Zenoh session (no token, no seal) on the team's loopback network."""
    conf = TransportConfig(team=TEAM, connect=(connect,), listen=("tcp/127.0.0.1:0",))
    return zenoh.open(conf.zenoh_config_object())


def put(s: zenoh.Session, key: str, payload: bytes) -> None:
    s.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)


@pytest.mark.timeout(420)
def test_an_encrypted_team_with_robot_keys_survives_outsiders_members_and_replays(tmp_path):
    res = CliRunner().invoke(app, ["keys", "init", "--agents", "3", "--out", str(tmp_path / "keys"), "--team", TEAM])
    assert res.exit_code == 0, res.output
    config = write_team(tmp_path, TEAM, n_agents=3, every=5, transport={"keys": "keys", "encrypt": True})
    t = TransportConfig(team=TEAM, keys=str(tmp_path / "keys"), encrypt=True)
    seal, cfg = t.team_seal(), CodecConfig(team=TEAM)
    watch_port, ep0 = free_port(), endpoint(free_port())
    watcher = StatusWatcher(TEAM, watch_port, t)
    kids = Children(tmp_path, child_env())
    opened: list = []

    def wait(cond, timeout, what):
        return wait_until(cond, timeout, what, watcher.poll)

    def rejections(peer: int) -> dict:
        return watcher.get(0, "rejections", {}).get(str(peer), {})

    try:
        start_agent(kids, config, 0, ep0, endpoint(watch_port))
        assert watcher.bus.wait_for_peers({0}, timeout=150), kids.logs()
        wait(lambda: watcher.round(0) >= 2, 60, "agent 0 to map")

        # an outsider: junk on map and ack keys, its own snapshot reflected, a snapshot query; nothing gets in
        outsider = session(ep0)
        opened.append(outsider)
        for key in (keys.map_msg(TEAM, 0, 1), keys.ack(TEAM, 0, 2), keys.map_msg(TEAM, 0, 0)):
            put(outsider, key, b"\x89" + bytes(500))
        assert not [r for r in outsider.get(keys.snapshot(TEAM, 0), timeout=2.0) if r.ok is not None]

        # a member with agent 1's key: its own acks and maps go in, but it cannot speak for agent 2 or the operator
        member_cfg = TransportConfig(team=TEAM, keys=t.keys, encrypt=True, connect=(ep0,), listen=("tcp/127.0.0.1:0",))
        one = Codec(cfg, None, 1, keyring=member_cfg.keyring(1))
        member = ZenohBus(member_cfg, 1, receive=(), seal=seal).open()
        opened.append(member)
        assert member.wait_for_peers({0}, 30)
        as_two = ZenohBus(member_cfg, 2, receive=(), seal=seal).open()  # the key names agent 2, agent 1 signs
        opened.append(as_two)
        as_two.publish_ack(
            0, one.encode_control("ack", {"target": 0, "epoch": 1, "life": 1, "version": 0, "held": []}, to=0)
        )
        table = {"edges": [{"src": 0, "dst": 1, "up": False}]}
        member.publish_ctl(0, 1, one.encode_control("link_table", table, version=50))  # "as the operator"
        snapshot = member.get_snapshot(0, timeout=10.0)  # a member may read it ...
        assert snapshot is not None
        put(outsider, keys.map_msg(TEAM, 0, 0), seal.seal(keys.map_msg(TEAM, 0, 0), snapshot))  # ... and reflect it
        wait(
            lambda: (
                rejections(1).get("bad_tag") == 1
                and rejections(2).get("bad_tag") == 1
                and rejections(0).get("self_sender") == 2  # junk and the reflected snapshot, dropped by the key
                and rejections(2).get("bad_signature") == 1
                and rejections(OPERATOR).get("bad_signature") == 1
            ),
            30,
            "agent 0 to count every attack",
        )
        assert watcher.get(0, "policy_version") == 0 and watcher.get(0, "queries_refused", 0) >= 1
        r = watcher.round(0)
        wait(lambda: watcher.round(0) >= r + 3, 30, "agent 0 to map on")

        # the operator publishes tables 1 and 2; table 1's sealed bytes are kept, as an eavesdropper would
        operator = Codec(cfg, None, OPERATOR, keyring=t.keyring(OPERATOR))
        ctl = keys.ctl_link(TEAM, 0, 1)
        captured = seal.seal(ctl, operator.encode_control("link_table", table, version=1))
        put(outsider, ctl, captured)
        wait(lambda: watcher.get(0, "policy_version") == 1, 30, "agent 0 to adopt table 1")
        put(outsider, ctl, seal.seal(ctl, operator.encode_control("link_table", {"edges": []}, version=2)))
        wait(lambda: watcher.get(0, "policy_version") == 2, 30, "agent 0 to adopt table 2")
        proc = kids.procs.pop("agent0")
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 0, kids.logs()  # a clean stop: its checkpoint keeps table 2
        proc.stdin.close()
        watcher.forget(0)
        start_agent(kids, config, 0, ep0, endpoint(watch_port))
        # the new process's status: a fresh Node has counted nothing yet (the old one's last status may come late)
        wait(
            lambda: events(kids, 0, "resumed") and watcher.round(0) >= 1 and watcher.get(0, "rejections") == {},
            150,
            "agent 0 to resume",
        )
        assert watcher.get(0, "policy_version") == 2
        late = session(ep0)  # a fresh session: the old one lost its link to agent 0 when it stopped
        opened.append(late)
        opened.append(late.liveliness().declare_token(keys.alive(TEAM, 1)))  # (anyone may declare one)
        wait(lambda: 1 in watcher.get(0, "peers", []), 30, "agent 0 to see the late session")
        put(late, ctl, captured)  # the replay, after the restart
        try:
            wait(
                lambda: watcher.get(0, "ignored", {}).get(str(OPERATOR), {}).get("stale") == 1,
                30,
                "agent 0 to ignore the replayed table",
            )
        except AssertionError:
            raise AssertionError(
                str({k: watcher.get(0, k) for k in ("ignored", "rejections", "policy_version", "peers", "round")})
            ) from None
        assert watcher.get(0, "policy_version") == 2
    except AssertionError:
        print(kids.logs())
        raise
    finally:
        for item in reversed(opened):
            (item.undeclare if isinstance(item, zenoh.LivelinessToken) else item.close)()
        kids.close()
        watcher.close()
