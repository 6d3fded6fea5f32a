"""udon-link and transport.node.Node against real Zenoh on loopback.

Agents are processes running tests/procs/node_loop.py (a Node loop that publishes status); the test waits on
their liveliness and on their signed status messages. udon-link runs once as a real process (the entrypoint)
and otherwise in-process through typer's runner (same code, without the ~2 s start-up of a new interpreter).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time

import pytest
from procs.harness import REPO, Children, child_env, endpoint, free_port, wait_until
from rich.console import Console
from typer.testing import CliRunner

from transport import keys
from transport import node as node_module
from transport.bus import ZenohBus
from transport.codec import Codec, CodecConfig, Rejected, TeamSeal
from transport.config import TransportConfig
from transport.link import LinkPolicy, LinkTable
from transport.node import Node
from udon_mesh.cli.link import app, build_config, render_status
from udon_mesh.errors import UdonError

pytestmark = pytest.mark.timeout(90)
TEAM = "linktest"
KEY = "0123456789abcdef0123456789abcdef"


@pytest.fixture(autouse=True)
def team_key(monkeypatch):
    monkeypatch.setenv("UDON_TEAM_KEY", KEY)


class Watcher:
    """The test's observer: sees liveliness and decodes the agents' status messages."""

    def __init__(self, port: int):
        self.bus = ZenohBus(
            TransportConfig(team=TEAM, listen=(endpoint(port),)), None, receive=("status",), seal=TeamSeal(KEY.encode())
        ).open()
        self.codec = Codec(CodecConfig(team=TEAM), KEY.encode(), 100)
        self.status: dict[int, dict] = {}

    def poll(self, timeout: float) -> None:
        self.bus.wait(timeout)
        for item in self.bus.poll():
            try:
                self.status[item.sender] = self.codec.decode_control(
                    item.payload, sender=item.sender, kind="status"
                ).body
            except Rejected:
                pass

    def edge(self, src: int, dst: int) -> dict | None:
        return next((e for e in self.status.get(src, {}).get("edges_out", []) if e["dst"] == dst), None)

    def close(self) -> None:
        self.bus.close()


def run_cli(*args: str):
    return CliRunner().invoke(app, list(args), env={"COLUMNS": "200", "UDON_TEAM_KEY": KEY})


def start_node(kids: Children, agent: int, listen: str, *connect: str) -> None:
    kids.start(
        f"node{agent}", "node_loop.py", "--team", TEAM, "--id", str(agent), "--listen", listen, "--connect", *connect
    )


def test_set_status_restart_and_partition(tmp_path):
    watch_port = free_port()
    watcher = Watcher(watch_port)
    kids = Children(tmp_path, child_env(UDON_TEAM_KEY=KEY))
    ep1, ep2, wep = endpoint(free_port()), endpoint(free_port()), endpoint(watch_port)
    try:
        start_node(kids, 1, ep1, wep)
        start_node(kids, 2, ep2, wep, ep1)
        assert watcher.bus.wait_for_peers({1, 2}, timeout=30), kids.logs()
        wait_until(
            lambda: watcher.edge(1, 2) and watcher.edge(2, 1), 20, "both nodes to report their edges", watcher.poll
        )

        # udon-link set, as a real process through the console entry point
        exe = shutil.which("udon-link", path=str(REPO / ".venv" / "bin")) or ""
        cmd = [exe] if exe else [sys.executable, "-m", "udon_mesh.cli.link"]
        res = subprocess.run(
            [
                *cmd,
                "set",
                "1",
                "2",
                "--success",
                "0.05",
                "--rate",
                "200kB/s",
                "--latency",
                "50ms",
                "--team",
                TEAM,
                "--connect",
                ep1,
            ],
            capture_output=True,
            text=True,
            timeout=40,
            env=child_env(UDON_TEAM_KEY=KEY),
        )
        assert res.returncode == 0, res.stdout + res.stderr
        assert "1 -> 2: up p=0.05 200kB/s 50ms" in res.stdout and "policy version 1" in res.stdout
        want = LinkPolicy(success=0.05, rate_bytes_per_s=2e5, latency_s=0.05).to_dict()
        wait_until(lambda: watcher.edge(1, 2)["policy"] == want, 10, "node 1 to apply the policy", watcher.poll)
        assert watcher.edge(2, 1)["policy"] == LinkPolicy().to_dict()  # the other direction is untouched

        res = run_cli("status", "--team", TEAM, "--connect", ep2)  # not a terminal: one table, as with --once
        assert res.exit_code == 0, res.output
        row = next(line for line in res.output.splitlines() if "1 -> 2" in line)
        assert "up p=0.05 200kB/s 50ms" in row
        assert "2 -> 1" in res.output and "agents" in res.output

        # a restarted node re-reads the current policy from its live peer
        kids.stop("node2")
        wait_until(lambda: 2 not in watcher.bus.peers(), 20, "node 2 to leave", watcher.poll)
        start_node(kids, 2, ep2, wep, ep1)
        assert watcher.bus.wait_for_peers({2}, timeout=30), kids.logs()
        watcher.poll(0)  # drain what the old node 2 sent; only the new one reports from here on
        watcher.status.pop(2, None)
        wait_until(
            lambda: watcher.status.get(2, {}).get("policy_version") == 1,
            30,
            "the restarted node 2 to adopt policy version 1",
            watcher.poll,
        )

        def show() -> dict:
            res = run_cli("show", "--json", "--team", TEAM, "--connect", ep1)
            assert res.exit_code == 0, res.output
            return json.loads(res.output)

        # the restarted node's token and table queryable may take a moment to be routed to ep1 under load, so a
        # fresh udon-link session can miss it (a clean-clone CI run did right after one that listed it): the
        # listing that shows both is the one checked
        shown: dict = {}

        def both_listed() -> bool:
            shown.update(show())
            return shown["agents"] == {"1": 1, "2": 1}

        wait_until(both_listed, 30, "udon-link show to list both nodes at version 1", watcher.poll)
        assert shown["version"] == 1 and shown["agents"] == {"1": 1, "2": 1}
        assert shown["edges"] == [{"src": 1, "dst": 2, **want}]

        # partition: both directions go down at the senders, and nothing more arrives
        res = run_cli("partition", "2", "--team", TEAM, "--connect", ep1)
        assert res.exit_code == 0, res.output
        wait_until(
            lambda: not watcher.edge(1, 2)["policy"]["up"] and not watcher.edge(2, 1)["policy"]["up"],
            10,
            "the partition to reach both nodes",
            watcher.poll,
        )
        dropped = watcher.edge(1, 2)["dropped"]
        wait_until(
            lambda: watcher.edge(1, 2)["dropped"] > dropped + 3, 10, "node 1 to drop messages to 2", watcher.poll
        )
        res = run_cli("heal", "2", "--team", TEAM, "--connect", ep2)
        assert res.exit_code == 0 and "policy version 3" in res.output, res.output
        wait_until(lambda: watcher.edge(2, 1)["policy"]["up"], 10, "the heal to reach node 2", watcher.poll)
    except AssertionError:
        print(kids.logs())
        raise
    finally:
        kids.close()
        watcher.close()


def test_receivers_block_a_down_edge_even_if_the_sender_does_not(tmp_path):
    """Node 2 believes 1 -> 2 is down; node 1 (older policy) still sends: node 2 drops and counts it."""
    ep1, ep2 = endpoint(free_port()), endpoint(free_port())
    cut = LinkTable()
    cut.drop(1, 2)
    cfg1 = TransportConfig(team=TEAM, listen=(ep1,))
    cfg2 = TransportConfig(team=TEAM, listen=(ep2,), connect=(ep1,))
    c1, c2 = (Codec(CodecConfig(team=TEAM), KEY.encode(), i) for i in (1, 2))
    with Node(cfg1, 1, c1) as n1, Node(cfg2, 2, c2, table=cut) as n2:
        assert n1.bus.wait_for_peers({2}, 10) and n2.bus.wait_for_peers({1}, 10)
        n1.send_map(2, b"map from 1")
        n2.send_map(1, b"map from 2")  # 2 -> 1 is up
        got1 = wait_until(lambda: n1.poll(), 10, "node 1 to receive", lambda t: n1.bus.wait(t))
        assert [(i.kind, i.sender, i.payload) for i in got1] == [("map", 2, b"map from 2")]
        wait_until(lambda: n2._in(1).blocked >= 1 or n2.poll(), 10, "node 2 to block", lambda t: n2.bus.wait(t))
        assert n2._in(1).maps == 0 and n2.status_body(0)["edges_in"][0]["blocked"] == 1
        assert n2.get_snapshot(1, timeout=1) is None  # a down edge: no snapshot either


def test_a_policy_change_an_agent_missed_reaches_it_through_the_refresh(monkeypatch):
    """Node 1 holds a newer table node 2 never heard of (as after a lost udon-link publication): node 2 adopts it
    from node 1's policy queryable within the refresh period, with no join event and no udon-link."""
    monkeypatch.setattr(node_module, "POLICY_REFRESH_S", 0.5)
    ep1, ep2 = endpoint(free_port()), endpoint(free_port())
    c1, c2 = (Codec(CodecConfig(team=TEAM), KEY.encode(), i) for i in (1, 2))
    with (
        Node(TransportConfig(team=TEAM, listen=(ep1,)), 1, c1) as n1,
        Node(TransportConfig(team=TEAM, listen=(ep2,), connect=(ep1,)), 2, c2) as n2,
    ):
        assert n1.bus.wait_for_peers({2}, 10) and n2.bus.wait_for_peers({1}, 10)
        settle = time.monotonic() + 1.0  # the join events, and the policy queries they start, are answered
        while time.monotonic() < settle:
            n1.poll(0.1), n2.poll(0.1)
        assert n2.table.version == 0
        newer = LinkTable(version=7)
        newer.drop(1, 2)
        operator = Codec(CodecConfig(team=TEAM), KEY.encode(), keys.OPERATOR_ID)
        n1._on_table(operator.encode_control("link_table", {"edges": newer.edges()}, version=7), keys.OPERATOR_ID)
        assert n1.table.version == 7  # served on policy/1 from now on; published nowhere
        wait_until(lambda: n2.table.version == 7, 10, "node 2 to adopt version 7", n2.poll)
        assert not n2.table.policy(1, 2).up and n2.status_body(0)["policy_version"] == 7


def test_errors_say_how_to_connect(tmp_path):
    res = run_cli("show", "--team", TEAM, "--connect", endpoint(free_port()), "--timeout", "1")
    assert res.exit_code == 2 and "pass --connect tcp/<host>:<port>" in res.output
    res = run_cli("show", "--team", TEAM, "--config", str(tmp_path / "nope.toml"))
    assert res.exit_code == 2 and "does not exist" in res.output
    (tmp_path / "agents.toml").write_text('[transport]\nteam = "x"\n')
    res = run_cli("status", "--once", "--config", str(tmp_path / "agents.toml"))
    assert res.exit_code == 2 and "does not know where the agents are" in res.output
    res = run_cli("set", "1", "2", "--rate", "fast", "--connect", "tcp/127.0.0.1:1")
    assert res.exit_code == 2 and "number and a unit" in res.output
    res = run_cli("set", "1", "1", "--success", "0.5", "--connect", "tcp/127.0.0.1:1")
    assert res.exit_code == 2 and "two different agents" in res.output
    res = run_cli("drop", "1", str(keys.OPERATOR_ID), "--connect", "tcp/127.0.0.1:1")
    assert res.exit_code == 2 and "agent id" in res.output


def test_wrong_team_key_is_reported(tmp_path):
    ep = endpoint(free_port())
    codec = Codec(CodecConfig(team=TEAM), b"another key, 16+ bytes long", 1)
    with Node(TransportConfig(team=TEAM, listen=(ep,)), 1, codec):
        res = run_cli("show", "--team", TEAM, "--connect", ep, "--timeout", "3")
    assert res.exit_code == 2 and "bad_signature" in res.output and "team key differs" in res.output


def test_partition_knows_the_team_from_agents_toml_not_only_the_agents_seen(tmp_path):
    """`udon-link partition` cuts the edges to every agent the agents.toml declares, also those not seen yet."""
    config = tmp_path / "agents.toml"
    config.write_text(f'[team]\nn_agents = 4\n\n[transport]\nteam = "{TEAM}"\nconnect = ["tcp/127.0.0.1:1"]\n')
    cfg = build_config(config, None, None, 5.0)
    assert cfg.team_agents == frozenset({0, 1, 2, 3})
    table = LinkTable()
    table.partition(2, cfg.team_agents)
    assert all(not table.policy(a, b).up for a, b in ((2, 0), (0, 2), (2, 3), (3, 2), (1, 2)))
    config.write_text('[team]\nn_agents = "four"\n')
    with pytest.raises(UdonError, match="team.n_agents"):
        build_config(config, None, ["tcp/127.0.0.1:1"], 5.0)


def test_the_status_table_shows_each_edges_transfer():
    status = {
        0: {
            "_received": time.time(),
            "round": 7,
            "edges_out": [
                {
                    "dst": 1,
                    "queued_bytes": 12_000,
                    "rate_bytes_per_s": 31_250.0,
                    "maps_superseded": 3,
                    "newest_map_age_s": 0.84,
                },
                {"dst": 2},
            ],
        }
    }  # an edge that confirmed nothing yet
    console = Console(width=400, record=True)
    console.print(render_status(status, {0}, {}))
    rows = {}
    for line in console.export_text().splitlines():
        cells = [c.strip() for c in line.replace("┃", "│").strip("│ ").split("│")]
        if "->" in cells[0] or cells[0] == "edge":
            rows[cells[0]] = cells
    transfer = {col: rows["0 -> 1"][i] for i, col in enumerate(rows["edge"])}
    assert [transfer[c] for c in ("queued", "rate", "superseded", "newest map")] == [
        "12.0kB",
        "31.2kB/s",
        "3",
        "0.8s old",
    ]
    assert rows["0 -> 2"][-4:] == ["-"] * 4
