"""CLI smoke runs of `udon map` and `udon bench --quick`, and clean errors for bad input."""

import json

import pytest
import torch
from typer.testing import CliRunner

from udon_mesh.cli.main import app
from udon_mesh.config import DecoderConfig
from udon_mesh.map.decoders import Decoders, save_decoders

runner = CliRunner()


@pytest.fixture()
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("UDON_CACHE", str(tmp_path / "cache"))
    return tmp_path


def test_udon_map_smoke_writes_mesh_and_metrics(cache):
    out = cache / "map"
    res = runner.invoke(
        app,
        [
            "map",
            "--frames",
            "0:3",
            "--steps-per-frame",
            "3",
            "--rays",
            "128",
            "--mesh-voxel",
            "0.15",
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["iterations"] == 9 and metrics["frames"] == 3
    assert set(metrics) >= {"artifacts_cm", "holes_cm", "completion_ratio", "iterations", "wall_s"}
    assert 0.0 <= metrics["completion_ratio"] <= 100.0
    assert (out / "mesh.ply").stat().st_size > 0
    saved = torch.load(out / "map.pt", weights_only=True)
    assert saved["counters"].dtype == torch.int32 and int(saved["counters"].max()) <= 9


@pytest.mark.parametrize(
    "args, message",
    [
        (["--frames", "5:5"], "selects no frames"),
        (["--frames", "abc"], "--frames must look like A:B"),
        (["--dataset", "no-such-scene"], "no-such-scene"),
        (["--decoders", "/nonexistent/decoders.pt"], "not found"),
    ],
)
def test_udon_map_bad_input_is_one_clean_error(cache, args, message):
    res = runner.invoke(app, ["map", "--out", str(cache / "bad"), *args])
    assert res.exit_code == 2, res.output
    assert message in res.output and "Traceback" not in res.output


def test_udon_map_refuses_mismatched_decoders(cache):
    path = cache / "dec.pt"
    save_decoders(Decoders(DecoderConfig(hidden=16), 32), path)
    res = runner.invoke(app, ["map", "--frames", "0:1", "--decoders", str(path), "--out", str(cache / "x")])
    assert res.exit_code == 2 and "does not match the map config" in res.output and "hidden" in res.output


@pytest.mark.slow
def test_udon_bench_quick_runs_the_machinery(cache):
    out = cache / "bench"
    res = runner.invoke(app, ["bench", "losses", "--quick", "--out", str(out)])
    assert res.exit_code == 0, res.output
    results = json.loads((out / "losses" / "results.json").read_text())
    assert {r["method"] for r in results["runs"]} == {"cadmm", "ramen", "udon"}
    assert (out / "losses" / "losses.png").stat().st_size > 0
    assert "udon" in (out / "losses" / "table.md").read_text()
    assert (out / "losses" / "table.md").read_text().startswith("# udon bench losses (synthetic-room, quick profile)")
    assert "Scored under the `fast` protocol" in (out / "losses" / "table.md").read_text()  # the quick profile's
    bad = runner.invoke(app, ["bench", "table9", "--quick", "--out", str(out)])
    assert bad.exit_code == 2 and "unknown experiment" in bad.output
    # --jobs 2: the same runs in two worker processes give the same metrics
    apart = runner.invoke(app, ["bench", "losses", "--quick", "--jobs", "2", "--resume", "--out", str(cache / "jobs")])
    assert apart.exit_code == 0, apart.output
    assert "--resume: no finished runs under" in apart.output and "reused 0 of 3 runs" in apart.output
    par = json.loads((cache / "jobs" / "losses" / "results.json").read_text())["runs"]
    assert [r["method"] for r in par] == [r["method"] for r in results["runs"]] and not any(r["reused"] for r in par)
    for one, two in zip(results["runs"], par):
        assert two["metrics"]["per_agent"] == one["metrics"]["per_agent"], one["method"]
        assert two["metrics"]["fused"] == one["metrics"]["fused"], one["method"]
    bad = runner.invoke(app, ["bench", "losses", "--quick", "--jobs", "0", "--out", str(out)])
    assert bad.exit_code == 2 and "--jobs must be >= 1" in bad.output
    bad = runner.invoke(app, ["bench", "losses", "--quick", "--rho", "-1", "--out", str(out)])
    assert bad.exit_code == 2 and "--rho must be a positive number" in bad.output
    # --resume takes the finished runs as they are (same config and dataset), and simulates a changed one again
    stamp = out / "losses" / "runs" / "1pct_udon_seed0" / "experiment_run.json"
    doctored = json.loads(stamp.read_text())
    doctored["config"]["seed"] = 99
    stamp.write_text(json.dumps(doctored))
    again = runner.invoke(app, ["bench", "losses", "--quick", "--resume", "--out", str(out)])
    assert again.exit_code == 0, again.output
    reused = {r["method"]: r["reused"] for r in json.loads((out / "losses" / "results.json").read_text())["runs"]}
    assert reused == {"cadmm": True, "ramen": True, "udon": False} and "--resume: reused 2 of 3 runs" in again.output
    assert json.loads(stamp.read_text())["config"]["seed"] == 0
    # --extra-rounds is a larger budget for every method: a new config, so nothing is reused
    longer = runner.invoke(
        app, ["bench", "losses", "--quick", "--extra-rounds", "2", "--methods", "udon", "--resume", "--out", str(out)]
    )
    assert longer.exit_code == 0, longer.output
    (run,) = json.loads((out / "losses" / "results.json").read_text())["runs"]
    assert not run["reused"] and run["metrics"]["rounds"] == [8 + 2] * 3  # 24 frames / 3 agents, + 2
    bad = runner.invoke(app, ["bench", "losses", "--quick", "--extra-rounds", "-1", "--out", str(out)])
    assert bad.exit_code == 2 and "--extra-rounds must be >= 0" in bad.output


@pytest.mark.slow
def test_udon_bench_bandwidth_quick_writes_rows_table_and_plot(cache):
    out = cache / "bw"
    res = runner.invoke(
        app,
        [
            "bench",
            "bandwidth",
            "--quick",
            "--methods",
            "udon",
            "--budgets",
            "16kB",
            "--rates",
            "0.5",
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    rows = json.loads((out / "bandwidth" / "results.json").read_text())["rows"]
    assert {(r["method"], r["budget_bytes"]) for r in rows} == {
        ("udon", 16000),
        ("none", None),
        ("udon-exact-fp32", None),
    }
    assert all({"bytes_per_delivered_message", "mean", "fused", "seed", "success_rate"} <= r.keys() for r in rows)
    budgeted = next(r for r in rows if r["budget_bytes"] == 16000)
    assert budgeted["bytes_per_delivered_message"] is not None and budgeted["bytes_per_delivered_message"] <= 16000
    assert "bytes per delivered message" in (out / "bandwidth" / "table.md").read_text()
    assert (out / "bandwidth" / "bandwidth.png").stat().st_size > 0
    bad = runner.invoke(app, ["bench", "bandwidth", "--quick", "--budgets", "lots", "--out", str(out)])
    assert bad.exit_code == 2 and "error:" in bad.output and "Traceback" not in bad.output
