"""ZenohBus over real Zenoh sessions on loopback: keys, config, discovery, map parts, snapshots, errors.

Peers are separate processes (tests/procs/bus_peer.py) that report their state as JSON on their status key;
the test listens with its own bus and waits on liveliness and those status messages, never on bare sleeps.
"""

from __future__ import annotations

import hashlib
import json
import signal
import time

import numpy as np
import pytest
import zenoh
from procs.harness import Children, endpoint, free_port, wait_until

from transport import keys
from transport.bus import CLOSE_TIMEOUT_S, ZenohBus
from transport.config import TransportConfig, load_transport_config, transport_config_from_dict
from transport.session import TransportError
from udon_mesh.errors import ConfigError

pytestmark = pytest.mark.timeout(60)
TEAM = "bustest"
PART = 8_000  # bytes: one map part (transport/parts.py; 8 MB maps in parts: tests/test_transfer.py)


class Observer:
    """The test's own bus (agent 90): listens on a port the peers connect to, collects their latest state."""

    def __init__(self, port: int):
        self.cfg = TransportConfig(team=TEAM, listen=(endpoint(port),))
        self.bus = ZenohBus(self.cfg, 90, receive=("status",)).open()
        self.state: dict[int, dict] = {}

    def poll(self, timeout: float) -> None:
        self.bus.wait(timeout)
        for item in self.bus.poll():
            self.state[item.sender] = json.loads(item.payload)

    def of(self, agent: int) -> dict:
        return self.state.get(agent, {})

    def close(self) -> None:
        self.bus.close()


@pytest.fixture
def net(tmp_path):
    obs_port = free_port()
    obs = Observer(obs_port)
    kids = Children(tmp_path)
    yield obs, kids, endpoint(obs_port)
    kids.close()
    obs.close()


def start_peer(kids: Children, agent: int, *connect: str, **opts) -> str:
    ep = endpoint(free_port())
    extra = [x for k, v in opts.items() for x in (f"--{k.replace('_', '-')}", str(v))]
    kids.start(
        f"peer{agent}", "bus_peer.py", "--team", TEAM, "--id", str(agent), "--listen", ep, "--connect", *connect, *extra
    )
    return ep


# -- keys and config (no network) ------------------------------------------------------------------------------
def test_keys_round_trip():
    assert keys.map_msg("t", 2, 1) == "udon/t/map/2/1"
    assert keys.parse("udon/t/map/2/1") == keys.Key("t", "map", sender=1, recipient=2)
    assert keys.parse(keys.ack("t", 3, 4)) == keys.Key("t", "ack", sender=4, recipient=3)
    assert keys.parse(keys.alive("t", 0)) == keys.Key("t", "alive", 0)
    assert keys.parse(keys.ctl_link("t", 2, None)) == keys.Key("t", "ctl_link", 2, None)
    assert keys.parse(keys.ctl_link("t", 2, 5)).recipient == 5
    assert keys.parse(keys.policy("t", 7)).kind == "policy"
    assert zenoh.KeyExpr(keys.ctl_link_all("t")).intersects(keys.ctl_link("t", 1, None))
    assert zenoh.KeyExpr(keys.map_for("t", 2)).includes(keys.map_msg("t", 2, 9))
    for bad in (
        "udon/t/map/2",
        "udon/t/map/x/1",
        "other/t/alive/1",
        "udon/t/alive/01",
        "udon/t/alive/1000000000",
        "udon/t/nope/1",
    ):
        with pytest.raises(keys.BadKey):
            keys.parse(bad)
    with pytest.raises(ConfigError, match="team name"):
        keys.alive("a/b", 1)
    with pytest.raises(ConfigError, match="agent id"):
        keys.alive("t", keys.OPERATOR_ID)


def test_transport_config_toml_and_zenoh_config(tmp_path):
    (tmp_path / "z.json5").write_text("{ transport: { link: { tx: { lease: 3000 }, rx: { buffer_size: 32768 } } } }")
    (tmp_path / "agents.toml").write_text(
        '[transport]\nteam = "lab"\nlisten = ["tcp/127.0.0.1:7700"]\nzenoh_config = "z.json5"\n'
        'key_file = "team.key"\n[other]\nx = 1\n'
    )
    cfg = load_transport_config(tmp_path / "agents.toml")
    assert cfg.team == "lab" and cfg.zenoh_config == str(tmp_path / "z.json5")
    conf = cfg.zenoh_config_object()

    def get(key):
        return json.loads(conf.get_json(key))

    assert get("listen/endpoints") == ["tcp/127.0.0.1:7700"]
    assert get("scouting/multicast/enabled") is False and get("scouting/gossip/enabled") is True
    assert get("transport/link/rx/buffer_size") == 32768  # the file's options come through ...
    assert get("transport/link/tx/lease") == 5000 and get("transport/link/tx/keep_alive") == 4  # ... lease_s wins
    assert get("transport/shared_memory/enabled") is False  # every byte over TCP unless shared_memory = true
    shm = TransportConfig(shared_memory=True, lease_s=2.5).zenoh_config_object()
    assert json.loads(shm.get_json("transport/shared_memory/enabled")) is True
    assert json.loads(shm.get_json("transport/link/tx/lease")) == 2500
    with pytest.raises(ConfigError, match="lease_s must be in"):
        transport_config_from_dict({"lease_s": 0.1})
    with pytest.raises(ConfigError, match="part_bytes must be in"):
        transport_config_from_dict({"part_bytes": 10**6})
    with pytest.raises(ConfigError, match="team key file"):
        cfg.team_key()
    (tmp_path / "team.key").write_text("0123456789abcdef0123\n")
    with pytest.raises(ConfigError, match=r"open to group or others \(mode 0644\).*chmod 600"):
        cfg.team_key()  # a key file others may read is refused, with the fix
    (tmp_path / "team.key").chmod(0o600)
    assert cfg.team_key() == b"0123456789abcdef0123"
    default = TransportConfig().zenoh_config_object()
    assert json.loads(default.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    (tmp_path / "z2.json5").write_text('{ listen: { endpoints: ["tcp/127.0.0.1:7800"] } }')
    from_file = TransportConfig(zenoh_config=str(tmp_path / "z2.json5")).zenoh_config_object()
    assert json.loads(from_file.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7800"]  # the file's, kept
    (tmp_path / "bad.toml").write_text('[transport]\nlisten = "tcp/127.0.0.1:1"\n')
    with pytest.raises(ConfigError, match=r"'transport.listen' must be an array"):
        load_transport_config(tmp_path / "bad.toml")
    (tmp_path / "bad2.toml").write_text("[transport]\nmulticast = true\n")
    with pytest.raises(ConfigError, match=r"unknown key 'transport.multicast'"):
        load_transport_config(tmp_path / "bad2.toml")
    with pytest.raises(ConfigError, match="bad listen endpoint"):
        TransportConfig(listen=("127.0.0.1:7447",)).zenoh_config_object()


def test_open_errors_name_the_endpoint_and_the_fix():
    port = free_port()
    cfg = TransportConfig(team=TEAM, listen=(endpoint(port),))
    with ZenohBus(cfg, 1):
        with pytest.raises(
            TransportError,
            match=rf"cannot listen on tcp/127.0.0.1:{port}: the port is already in "
            r"use.*--listen",
        ):
            ZenohBus(cfg, 2).open()
    with pytest.raises(TransportError, match="tcp/<ip>:<port>|check the endpoints"):
        ZenohBus(TransportConfig(team=TEAM, listen=("tcp/localhost:notaport",)), 1).open()


def test_a_peer_event_nobody_takes_wakes_one_wait_not_every_one():
    """A status reader never takes peer events (events()); a join wakes its next wait once, and later waits sleep
    their timeout instead of returning at once (a reader that spun a core beside the agents, c5e45e9)."""
    port = free_port()
    reader = ZenohBus(TransportConfig(team=TEAM, listen=(endpoint(port),)), None, receive=("status",)).open()
    joined = TransportConfig(team=TEAM, connect=(endpoint(port),), listen=("tcp/127.0.0.1:0",))
    try:
        with ZenohBus(joined, 3, receive=()):
            wait_until(lambda: 3 in reader.peers(), 20, "agent 3's liveliness", reader.wait)
            began = time.monotonic()
            woke = sum(reader.wait(0.3) for _ in range(4))  # a stray event (another test's peer) may wake one
            assert woke <= 1 and time.monotonic() - began >= 0.85, woke
    finally:
        reader.close()


# -- processes --------------------------------------------------------------------------------------------------
def test_two_peers_discover_each_other_and_exchange_a_map_part(net):
    obs, kids, obs_ep = net
    ep2 = start_peer(kids, 2, obs_ep)
    start_peer(kids, 1, obs_ep, ep2, send_to=2, size=PART)  # sends once it sees 2 alive
    want = hashlib.sha256(np.random.default_rng(1).bytes(PART)).hexdigest()
    try:
        assert obs.bus.wait_for_peers({1, 2}, timeout=20), "peers did not appear via liveliness"
        got = wait_until(
            lambda: [m for m in obs.of(2).get("maps", []) if m[0] == 1], 30, "peer 2 to get the map", obs.poll
        )
        assert got == [[1, PART, want]]
        assert obs.of(1)["sent"] == want and 2 in obs.of(1)["peers"] and 1 in obs.of(2)["peers"]
        # the snapshot queryable answers
        assert obs.bus.get_snapshot(2, timeout=5) == b"snapshot of 2"
        assert obs.bus.get_snapshot(7, timeout=0.5) is None  # nobody serves agent 7
    except AssertionError:
        print(kids.logs())
        raise


def test_late_joiner_is_discovered_and_a_leaver_is_noticed(net):
    obs, kids, obs_ep = net
    ep1 = start_peer(kids, 1, obs_ep)
    ep2 = start_peer(kids, 2, obs_ep, ep1)
    try:
        wait_until(
            lambda: 2 in obs.of(1).get("peers", []) and 1 in obs.of(2).get("peers", []),
            20,
            "peers 1 and 2 to see each other",
            obs.poll,
        )
        start_peer(kids, 3, ep2)  # knows only peer 2: gossip introduces it to the others
        for agent in (1, 2):
            wait_until(
                lambda a=agent: 3 in obs.of(a).get("peers", []), 20, f"peer {agent} to see the late joiner", obs.poll
            )
        kids.kill("peer3", signal.SIGKILL)  # a crash: no clean undeclare, the TCP links just close
        for agent in (1, 2):
            wait_until(
                lambda a=agent: ["left", 3] in obs.of(a).get("events", []),
                20,
                f"peer {agent} to notice that 3 left",
                obs.poll,
            )
            assert 3 not in obs.of(agent)["peers"]
        assert 3 not in obs.bus.peers()
        kids.stop("peer2")  # a clean exit
        wait_until(lambda: ["left", 2] in obs.of(1).get("events", []), 20, "peer 1 to notice that 2 left", obs.poll)
    except AssertionError:
        print(kids.logs())
        raise


def test_a_peer_whose_link_is_down_does_not_hold_up_the_exit(net):
    """Zenoh's session close waits (up to 10 s) to flush what is queued for a peer whose link is down: ZenohBus.close
    gives up after CLOSE_TIMEOUT_S and the process ends anyway (finish_process), with exit status 0."""
    obs, kids, obs_ep = net
    ep2 = start_peer(kids, 2, obs_ep, lease_s=60)  # peer 1 closes the link only after peer 2's lease: not here
    sender = kids.start(
        "peer1",
        "bus_peer.py",
        "--team",
        TEAM,
        "--id",
        "1",
        "--listen",
        endpoint(free_port()),
        "--connect",
        obs_ep,
        ep2,
        "--send-to",
        "2",
        "--size",
        "60000",
        "--flood",
        "--lease-s",
        "60",
    )
    try:
        wait_until(lambda: obs.of(1).get("flooded", 0) > 0, 30, "peer 1 to send to peer 2", obs.poll)
        kids.procs["peer2"].send_signal(signal.SIGSTOP)  # its sockets stay open; it reads nothing (a dead link)
        flooded = obs.of(1)["flooded"]
        wait_until(
            lambda: obs.of(1)["flooded"] > flooded + 30_000_000,
            60,  # beyond any socket buffer
            "peer 1 to queue 30 MB for the frozen peer (its puts never wait)",
            obs.poll,
        )
        kids.procs.pop("peer1")
        sender.stdin.close()
        began = time.monotonic()
        assert sender.wait(timeout=30) == 0
        took = time.monotonic() - began
        log = (kids.logdir / "peer1.log").read_text()
        assert "closed in time: False" in log, log  # Zenoh was still flushing: the case this is about
        assert took < CLOSE_TIMEOUT_S + 3, f"the exit took {took:.1f} s"
    except AssertionError:
        print(kids.logs())
        raise
    finally:
        kids.procs["peer2"].send_signal(signal.SIGCONT)
