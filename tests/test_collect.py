"""udon-collect: from checkpoints on disk, live from real udon-agent processes over loopback Zenoh, and as an
observer that can be SIGKILLed and restarted without the agents noticing.

The team is the demo's "quick" profile (a 30-frame 64 x 48 synthetic room, a 4096-entry grid, 256 rays, B = 3),
written by udon_mesh.demo (its agents.toml writer and process group); the tests wait on liveliness and on the
agents' status messages, never on bare sleeps.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from procs.quick_team import N_AGENTS, train_checkpoints, write_team
from typer.testing import CliRunner

from udon_mesh.agent.checkpoint import checkpoint_path
from udon_mesh.agent.config import load_team_config
from udon_mesh.cli.collect import app
from udon_mesh.collect.collector import Collector, TeamView
from udon_mesh.collect.job import observer_transport
from udon_mesh.collect.sources import AgentMap, LiveSource, StatusBook
from udon_mesh.data.registry import open_dataset
from udon_mesh.data.scene_box import SceneBox
from udon_mesh.data.splits import FrameSubset
from udon_mesh.demo import DATASET
from udon_mesh.evaluation.evaluate import EvalConfig
from udon_mesh.optim.mapper import Mapper
from udon_mesh.processes import Team

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module", autouse=True)
def cache(tmp_path_factory):
    """One synthetic-room cache for the module (the agents and the collector read the same rendered frames), and
    one torch thread for the in-process mapping (more threads spin against the agents on a busy machine)."""
    old, threads = os.environ.get("UDON_CACHE"), torch.get_num_threads()
    os.environ["UDON_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
    if old is None:
        os.environ.pop("UDON_CACHE", None)
    else:
        os.environ["UDON_CACHE"] = old


def collect(*args: str):
    return CliRunner().invoke(app, list(args), env={"COLUMNS": "200"})


def assert_outputs(out: Path, agents: list[int], *, with_metrics: bool = True) -> dict:
    for a in agents:
        assert (out / "meshes" / f"agent_{a}.ply").stat().st_size > 0
    assert (out / "meshes" / "fused.ply").is_file()
    metrics = json.loads((out / "metrics.json").read_text())
    assert sorted(metrics["agents"]) == [str(a) for a in agents]
    report = (out / "report.md").read_text()
    assert "## Meshes" in report and (out / "figures" / "meshes_top.png").is_file()
    if with_metrics:
        assert metrics["has_ground_truth"] is True
        for row in [*metrics["agents"].values(), metrics["fused"]]:
            assert 0.0 < row["completion_ratio"] <= 100.0 and row["artifacts_cm"] > 0
        assert "| fused" in report and "Completion ratio" in report
    return metrics


@pytest.mark.timeout(150)
def test_collect_from_checkpoints_with_and_without_config(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no ./agents.toml here: without --config nothing else is read
    config = write_team(tmp_path / "run")
    train_checkpoints(config)
    ckpt = config.parent / "checkpoints"

    res = collect("--config", str(config), "--from-checkpoints", str(ckpt), "--out", str(tmp_path / "a"))
    assert res.exit_code == 0, res.output
    metrics = assert_outputs(tmp_path / "a", [0, 1])
    assert metrics["source"].startswith("checkpoints") and metrics["agents"]["1"]["round"] == 15
    assert "fused" in res.output and str(tmp_path / "a" / "report.md") in res.output.replace("\n", "")
    # the fused map is the Eq. (7) fusion of the two maps, not one of them
    assert metrics["fused"] != metrics["agents"]["0"] and metrics["fused"] != metrics["agents"]["1"]

    # without --config: the team and dataset come from the checkpoint headers (the agents.toml they name)
    res = collect("--from-checkpoints", str(ckpt), "--out", str(tmp_path / "b"), "--no-report")
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "b" / "metrics.json").read_text())["fused"] == metrics["fused"]
    assert not (tmp_path / "b" / "report.md").exists()

    # an empty folder is a clear error, not a traceback
    (tmp_path / "empty").mkdir()
    res = collect("--config", str(config), "--from-checkpoints", str(tmp_path / "empty"))
    assert res.exit_code == 2 and "no agent checkpoint" in res.output and "Traceback" not in res.output


def test_status_book_edges_and_history_survive_a_restart(tmp_path):
    history = tmp_path / "status.jsonl"
    book = StatusBook(history, "t")
    policy = {"success": 0.05, "rate_bytes_per_s": None, "latency_s": 0.0, "up": True}
    out0 = {
        "dst": 1,
        "policy": policy,
        "offered": 10,
        "delivered": 2,
        "dropped": 8,
        "bytes_delivered": 4000,
        "last_sent_age_s": 3.0,
    }
    in1 = {"src": 0, "received": 2, "rejected": 1, "last_contact_age_s": 1.5}
    now = time.time()
    for rnd in (1, 2, 2, 3):  # a repeated round is recorded once
        book.add(
            0,
            {
                "round": rnd,
                "frames": rnd,
                "losses": {"reconstruction": 1.0 / rnd, "dual": 0.0, "l2": 0.0, "dual_norm": 5.0},
                "edges_out": [out0],
            },
            now,
        )
    book.add(1, {"round": 1, "frames": 1, "edges_in": [in1]}, now - 2.0)
    assert book.losses() == {"agent 0": {"reconstruction": [1.0, 0.5, 1 / 3], "dual": [0.0] * 3, "l2": [0.0] * 3}}
    [edge] = book.edges(now)
    assert edge["policy"] == "up p=0.05 unlimited 0ms" and (edge["offered"], edge["dropped"], edge["bytes"]) == (
        10,
        8,
        4000,
    )
    assert (edge["delivered"], edge["rejected"]) == (2, 1)  # what the receiver says arrived and refused
    other = StatusBook(tmp_path / "other.jsonl", "t")
    other.add(0, {"round": 1, "frames": 1, "edges_out": [out0]}, now)
    other.add(1, {"round": 1, "frames": 1, "edges_in": [in1], "quarantined": [0]}, now)
    assert other.edges(now)[0]["rejected"] == "1 (quarantined)"  # agent 1 holds agent 0 in quarantine
    assert edge["last_contact_s"] == pytest.approx(3.5)  # its age in the receiver's status, plus that status's age
    assert book.progress() == {0: (3, 3), 1: (1, 1)}
    history.write_text(history.read_text() + '{"team": "t", "agent": 0, "rou')  # a collector killed mid-line
    assert StatusBook(history, "t").losses() == book.losses()  # a restarted collector keeps the curves
    assert StatusBook(history, "another-team").losses() is None


class NoGroundTruth(FrameSubset):
    """The tiny room without its mesh, as a dataset without ground truth (TUM, 7-Scenes) looks."""

    def gt_mesh(self):
        return None


def trained_maps(tmp_path: Path):
    """(team, dataset, N_AGENTS equal maps after 5 primal steps on the first frame)."""
    config = write_team(tmp_path / "run")
    team = load_team_config(config)
    ds = open_dataset(DATASET, config_path=config)
    mapper = Mapper(team.map_config(0), ds.bounds, grid_seed=team.team.seed)
    mapper.add_frame(ds[0])
    for _ in range(5):
        mapper.primal_step()
    maps = [
        AgentMap(i, 5, 5, 1, mapper.theta.detach().clone(), mapper.counters.clone(), "test", time.time())
        for i in range(N_AGENTS)
    ]
    return team, ds, maps


@pytest.mark.timeout(60)
def test_dataset_without_ground_truth_skips_metrics_and_says_so(tmp_path):
    team, ds, maps = trained_maps(tmp_path)
    collector = Collector(
        TeamView.from_team_config(team),
        NoGroundTruth(ds, range(len(ds)), name="no-gt"),
        tmp_path / "out",
        EvalConfig(protocol="fast", mesh_voxel=0.1),
    )
    result = collector.write(maps, source="test")
    assert result.rows == {} and result.metrics["has_ground_truth"] is False and result.metrics["fused"] is None
    assert any("no ground-truth mesh: metrics skipped" in n for n in result.notes)
    report = (tmp_path / "out" / "report.md").read_text()
    assert "No metrics." in report and "metrics skipped" in report
    assert (tmp_path / "out" / "meshes" / "fused.ply").is_file()


@pytest.mark.timeout(60)
def test_a_live_team_without_a_recording_is_meshed_over_its_box_unscored(tmp_path):
    team, ds, maps = trained_maps(tmp_path)
    box = SceneBox("live:robot0", ds.bounds)
    result = Collector(TeamView.from_team_config(team), box, tmp_path / "out", EvalConfig(mesh_voxel=0.1)).write(
        maps, source="test"
    )
    assert result.metrics["dataset"] == "live:robot0" and result.metrics["has_ground_truth"] is False
    assert result.rows == {} and result.trajectories == {}
    assert any("mapped live streams" in n and "uncut and unscored" in n for n in result.notes)
    fused = result.surfaces["fused"]
    lo, hi = np.array(ds.bounds.lo), np.array(ds.bounds.hi)
    assert len(fused.faces) > 0 and (fused.vertices >= lo - 0.1).all() and (fused.vertices <= hi + 0.1).all()
    assert "mapped live streams" in (tmp_path / "out" / "report.md").read_text()


@pytest.mark.timeout(30)
def test_no_agents_within_timeout_says_how_to_connect(tmp_path):
    config = write_team(tmp_path / "run")  # nobody runs this team
    res = collect("--config", str(config), "--timeout", "1", "--out", str(tmp_path / "out"))
    assert res.exit_code == 2, res.output
    assert "no agent of team" in res.output and "--connect" in res.output and "Traceback" not in res.output


def start_collector(config: Path, out: Path, log: Path, *args: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO), "COLUMNS": "200"}
    with open(log, "ab") as f:
        return subprocess.Popen(
            [
                sys.executable,
                "-m",
                "udon_mesh.cli.collect",
                "--config",
                str(config),
                "--out",
                str(out),
                "--timeout",
                "60",
                *args,
            ],
            stdout=f,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
        )


@pytest.mark.timeout(240)
@pytest.mark.slow
def test_live_collection_survives_collector_sigkill_and_restart(tmp_path):
    config = write_team(tmp_path / "run")
    team_cfg = load_team_config(config)
    team = Team(config, N_AGENTS, tmp_path / "logs", threads=1, dataset=DATASET)
    out = tmp_path / "out"
    view = TeamView.from_team_config(team_cfg)
    book = StatusBook()
    transport = observer_transport(team_cfg)
    collector = None
    with LiveSource(transport, view.codec, transport.team_key(), book=book) as watch:

        def wait(cond, timeout: float, what: str):
            deadline = time.monotonic() + timeout
            while not cond():
                team.check()  # an agent that exits fails the test at once, with its log
                assert time.monotonic() < deadline, f"timed out after {timeout}s waiting for {what}"
                watch.pump(0.25)

        def rounds() -> dict[int, int]:
            return {a: r for a, (r, _) in book.progress().items()}

        try:
            team.start()
            wait(lambda: len(rounds()) == N_AGENTS and min(rounds().values()) >= 3, 90, "both agents to map")
            collector = start_collector(config, out, tmp_path / "collector.log", "--watch", "1")
            wait(
                lambda: (out / "report.md").is_file() or collector.poll() is not None,
                120,
                "the collector's first collection",
            )
            assert collector.poll() is None, (tmp_path / "collector.log").read_text()
            assert_outputs(out, [0, 1])
            collector.kill()  # SIGKILL, mid-watch
            collector.wait(timeout=10)
            before = rounds()
            wait(lambda: all(rounds()[a] >= before[a] + 5 for a in before), 60, "rounds to keep increasing")
            status = {a: book.latest[a].body for a in range(N_AGENTS)}
            assert [status[0]["peers"], status[1]["peers"]] == [[1], [0]]  # the observer is never a peer
            assert all(s.get("rejected", 0) == 0 for s in status.values())

            collector = start_collector(config, out, tmp_path / "collector.log")  # once, then exit
            assert collector.wait(timeout=120) == 0, (tmp_path / "collector.log").read_text()
            metrics = assert_outputs(out, [0, 1])
            assert all(metrics["agents"][str(a)]["version"] >= before[a] for a in before)
            assert "## Communication" in (out / "report.md").read_text()
            assert (out / "figures" / "losses.png").is_file()
            after = rounds()
            wait(lambda: all(rounds()[a] > after[a] for a in after), 60, "rounds to go on after the restart")
        finally:
            if collector is not None and collector.poll() is None:
                collector.kill()
                collector.wait(timeout=10)
            codes = team.stop(grace_s=15)
    assert codes == {0: 0, 1: 0}, "agents must stop cleanly on SIGTERM (final checkpoint)"
    assert all(checkpoint_path(team_cfg.checkpoint_dir(), a).is_file() for a in range(N_AGENTS))
