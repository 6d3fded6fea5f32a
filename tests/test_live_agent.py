"""udon-feed -> udon-agent --source live -> snapshot, as real processes on loopback Zenoh; the CLIs' errors.

The feed plays the tiny synthetic room (64 x 48) as robot 0's camera stream at 10 frames/s; the agent maps it.
The test waits on the agent's signed status messages (frames received, rounds), never on sleeps: the stream
pauses (the feed is killed) and starts again (a new feed process), and the agent maps on through both.
"""

from __future__ import annotations

import json
import signal

import numpy as np
import pytest
import trimesh
from procs.agent_harness import KEY, StatusWatcher, events, write_team
from procs.harness import Children, child_env, endpoint, free_port, wait_until
from typer.testing import CliRunner

from udon_mesh.agent.config import load_team_config
from udon_mesh.cli.agent import app as agent_app
from udon_mesh.cli.collect import app as collect_app
from udon_mesh.cli.feed import app as feed_app
from udon_mesh.cli.link import app as link_app
from udon_mesh.data.registry import open_dataset

TEAM = "livetest"


@pytest.fixture(autouse=True)
def env(monkeypatch, tmp_path_factory):
    monkeypatch.setenv("UDON_TEAM_KEY", KEY)
    monkeypatch.setenv("UDON_CACHE", str(tmp_path_factory.getbasetemp() / "udon-cache"))


def live_team(folder, **live) -> str:
    """A one-robot tiny team whose [live] bounds are the tiny room's (what its disk agents would use)."""
    probe = write_team(folder, TEAM, n_agents=1)
    bounds = open_dataset("tiny", config_path=probe).bounds
    table = {"bounds": [list(bounds.lo), list(bounds.hi)], "wait_s": 240.0, **live}
    return str(write_team(folder, TEAM, n_agents=1, extra={"live": table}))


def start_feed(kids: Children, name: str, config: str, ep: str):
    return kids.start(
        name,
        "feed_cli.py",
        "--id",
        "0",
        "--dataset",
        "tiny",
        "--config",
        config,
        "--connect",
        ep,
        "--fps",
        "10",
        "--loop",
        "--wait",
        "120",
    )


@pytest.mark.timeout(480)
@pytest.mark.slow
def test_a_live_agent_maps_a_feed_through_a_pause_and_a_publisher_restart(tmp_path):
    config = live_team(tmp_path)
    watch_port = free_port()
    watcher = StatusWatcher(TEAM, watch_port)
    kids = Children(tmp_path, child_env(UDON_TEAM_KEY=KEY))
    ep = endpoint(free_port())

    def status(key: str, default=0):
        return watcher.get(0, key, default)

    def wait(cond, timeout, what):
        return wait_until(cond, timeout, what, watcher.poll)

    try:
        kids.start(
            "agent0",
            "agent_cli.py",
            "--id",
            "0",
            "--source",
            "live",
            "--config",
            config,
            "--listen",
            ep,
            "--connect",
            endpoint(watch_port),
            "--log-json",
            "--duration",
            "400",
        )
        start_feed(kids, "feed1", config, ep)
        wait(
            lambda: status("frames_received") >= 5 and status("state", "") == "live",
            240,
            f"the agent to map 5 live frames\n{kids.logs()}",
        )
        assert status("source") == "live" and status("keys")["colour"] == "robot0/camera/color/image_raw"
        assert status("source_lag_s", None) is not None and 0 <= status("source_lag_s") < 30
        assert status("frames_dropped", None) is not None and status("messages_bad") == 0
        assert status("frames") >= 1  # frames mapped (the newest of those received)
        res = CliRunner().invoke(
            link_app,
            ["status", "--once", "--config", config, "--connect", ep],
            env={"COLUMNS": "200", "UDON_TEAM_KEY": KEY},
        )
        assert res.exit_code == 0 and "received," in res.output and "dropped, lag" in res.output, res.output

        kids.kill("feed1")  # the stream pauses: the agent maps on with its keyframes
        watcher.poll(0.5)
        paused_at, rounds = status("frames_received"), watcher.round(0)
        wait(
            lambda: watcher.round(0) >= rounds + 5 and status("source_silent_s") > 1.0,
            120,
            "rounds to go on while the stream is paused",
        )
        assert status("frames_received") <= paused_at + 10  # at most what was in flight

        start_feed(kids, "feed2", config, ep)  # the publisher starts again
        wait(lambda: status("frames_received") >= paused_at + 5, 180, f"frames after the restart\n{kids.logs()}")
        assert watcher.bus.get_snapshot(0, timeout=20) is not None  # the map it serves
        agent = kids.procs.pop("agent0")
        agent.send_signal(signal.SIGTERM)  # a final checkpoint, exit 0
        assert agent.wait(timeout=60) == 0
        agent.stdin.close()
        stop = events(kids, 0, "stop")
        assert stop and stop[-1]["frames"] >= 2 and stop[-1]["frames_received"] >= paused_at + 5
        ckpt = str(tmp_path / "checkpoints")
        res = CliRunner().invoke(  # no recording of the scene: the map meshed over the [live] box, unscored
            collect_app,
            ["--config", config, "--from-checkpoints", ckpt, "--out", str(tmp_path / "box"), "--no-report"],
            env={"UDON_TEAM_KEY": KEY, "COLUMNS": "200"},
        )
        assert res.exit_code == 0 and "live:robot0: the agents mapped live streams" in res.output, res.output
        box = json.loads((tmp_path / "box" / "metrics.json").read_text())
        assert box["dataset"] == "live:robot0" and not box["has_ground_truth"] and box["mean"] is None
        mesh = trimesh.load(tmp_path / "box" / "meshes" / "agent_0.ply")
        box_bounds = load_team_config(config).live_bounds()
        lo, hi = np.array(box_bounds.lo), np.array(box_bounds.hi)
        assert len(mesh.faces) > 0 and (mesh.vertices >= lo - 0.05).all() and (mesh.vertices <= hi + 0.05).all()
        res = CliRunner().invoke(
            collect_app,
            [
                "--config",
                config,
                "--from-checkpoints",
                ckpt,
                "--out",
                str(tmp_path / "out"),
                "--dataset",
                "tiny",
                "--no-report",
                "--protocol",
                "fast",
            ],
            env={"UDON_TEAM_KEY": KEY},
        )
        assert res.exit_code == 0 and (tmp_path / "out" / "meshes" / "agent_0.ply").is_file(), res.output
    finally:
        kids.close()
        watcher.close()


def test_a_live_agent_without_bounds_or_stream_stops_with_one_error_line(tmp_path):
    bare = write_team(tmp_path / "bare", TEAM, n_agents=1)
    res = CliRunner().invoke(agent_app, ["--id", "0", "--source", "live", "--config", str(bare)])
    assert res.exit_code == 2 and "needs `bounds = [[x_lo" in res.output and "Traceback" not in res.output
    res = CliRunner().invoke(agent_app, ["--id", "0", "--source", "live", "--dataset", "tiny", "--config", str(bare)])
    assert res.exit_code == 2 and "exclude each other" in res.output
    res = CliRunner().invoke(agent_app, ["--id", "0", "--source", "camera", "--config", str(bare)])
    assert res.exit_code == 2 and "--source must be one of dataset, live" in res.output
    config = live_team(tmp_path / "quiet", wait_s=1.0)
    res = CliRunner().invoke(
        agent_app,
        [
            "--id",
            "0",
            "--source",
            "live",
            "--config",
            config,
            "--listen",
            endpoint(free_port()),
            "--checkpoint-dir",
            str(tmp_path),
        ],
    )
    assert res.exit_code == 2, res.output
    assert "no frame came on its live stream" in res.output
    assert "missing: camera info on robot0/camera/color/camera_info" in res.output
    assert "colour robot0/camera/color/image_raw: 0 messages" in res.output


def test_udon_feed_help_and_bad_input(tmp_path):
    res = CliRunner().invoke(feed_app, ["--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0 and "--fps" in res.output and "--agent-id" in res.output
    config = live_team(tmp_path)
    for args, text in (
        (["--id", "0", "--fps", "-1"], "fps must be > 0"),
        (["--id", "5", "--connect", "tcp/127.0.0.1:1"], "out of range"),
        (["--id", "0", "--depth-encoding", "8UC1", "--connect", "tcp/127.0.0.1:1"], "depth_encoding"),
        (["--id", "0"], "no fixed listen endpoint"),
        (["--id", "0", "--dataset", "nowhere", "--connect", "tcp/127.0.0.1:1"], "neither a dataset"),
    ):
        res = CliRunner().invoke(feed_app, [*args, "--config", config])
        assert res.exit_code == 2 and text in res.output and "Traceback" not in res.output, (args, res.output)
