"""`udon demo` as a real process: quick-profile runs finish with a metrics table and a report, two runs at once
do not collide, and an agent crash or Ctrl-C stops every process cleanly with an exit status that says so.

The tests watch the demo's agents like any observer would (liveliness and status messages through
udon_mesh.collect.sources.LiveSource on the run's own agents.toml) and check afterwards that no process of the
run is left (psutil over every process's command line).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from udon_mesh.agent.config import load_team_config
from udon_mesh.cli import main as udon_main
from udon_mesh.collect.collector import TeamView
from udon_mesh.collect.job import observer_transport
from udon_mesh.collect.sources import LiveSource, StatusBook
from udon_mesh.demo import EXIT_FAILED, EXIT_INTERRUPTED

REPO = Path(__file__).resolve().parents[1]
QUICK = ("--profile", "quick", "--agents", "2")


def demo_command() -> list[str]:
    """`udon demo` once the main app mounts it, else the same command through its module."""
    names = {c.name for c in udon_main.app.registered_commands}
    if "demo" in names:
        return [sys.executable, "-c", "from udon_mesh.cli.main import entrypoint; entrypoint()", "demo"]
    return [sys.executable, "-m", "udon_mesh.cli.demo"]


class Demo:
    """One `udon demo` process with its output in files."""

    def __init__(self, tmp: Path, name: str, *args: str):
        self.out = tmp / name
        self.stdout, self.stderr = tmp / f"{name}.out", tmp / f"{name}.err"
        env = {**os.environ, "PYTHONPATH": str(REPO), "COLUMNS": "200", "UDON_CACHE": str(tmp / "cache")}
        with open(self.stdout, "wb") as out, open(self.stderr, "wb") as err:
            self.proc = subprocess.Popen(
                [*demo_command(), *QUICK, "--out", str(self.out), *args],
                stdout=out,
                stderr=err,
                env=env,
                cwd=tmp,
                start_new_session=True,
            )

    def wait(self, timeout: float) -> int:
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(f"udon demo did not finish within {timeout}s\n{self.output()}") from None

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)  # the test's own cleanup; the demo's agents die with it
            self.proc.wait(timeout=10)

    def output(self) -> str:
        return f"--- stdout\n{self.stdout.read_text(errors='replace')}\n--- stderr\n{self.stderr.read_text(errors='replace')}"

    def summary(self) -> dict:
        return json.loads((self.out / "demo.json").read_text())

    def watch_until_mapping(self, rounds: int, timeout: float = 120) -> dict[int, int]:
        """Wait for the run's agents.toml, then (over Zenoh) until every agent reported ``rounds`` rounds."""
        deadline = time.monotonic() + timeout
        config = self.out / "agents.toml"
        while not (config.is_file() and (self.out / "demo.json").is_file()):
            assert self.proc.poll() is None, self.output()
            assert time.monotonic() < deadline, f"no agents.toml from the demo\n{self.output()}"
            try:
                self.proc.wait(timeout=0.1)  # returns early only if the demo exits (then the assert above fails)
            except subprocess.TimeoutExpired:
                pass
        team = load_team_config(config)
        transport, book = observer_transport(team), StatusBook()
        view = TeamView.from_team_config(team)
        with LiveSource(transport, view.codec, transport.team_key(), book=book) as live:
            while not (
                len(book.progress()) == team.team.n_agents and min(r for r, _ in book.progress().values()) >= rounds
            ):
                assert self.proc.poll() is None, self.output()
                assert time.monotonic() < deadline, f"the agents did not reach round {rounds}\n{self.output()}"
                live.pump(0.5)
        return {a: r for a, (r, _) in book.progress().items()}


def leftovers(out: Path) -> list[str]:
    """Processes whose command line names the run's folder (its agents), with their pid."""
    found = []
    for p in psutil.process_iter(["pid", "cmdline"]):
        cmd = " ".join(p.info["cmdline"] or [])
        if str(out) in cmd and p.info["pid"] != os.getpid():
            found.append(f"{p.info['pid']}: {cmd}")
    return found


@pytest.mark.timeout(300)
@pytest.mark.slow
def test_two_quick_demos_at_once_finish_with_a_table_and_do_not_collide(tmp_path):
    demos = [Demo(tmp_path, f"run{i}", "--duration", "8") for i in range(2)]
    try:
        codes = [d.wait(240) for d in demos]
    finally:
        for d in demos:
            d.kill()
    for d, code in zip(demos, codes):
        assert code == 0, d.output()
        text = d.stdout.read_text()
        assert "fused" in text and "Completion ratio" in text and "report:" in text, d.output()
        assert (d.out / "report.md").is_file() and (d.out / "meshes" / "fused.ply").is_file()
        metrics = json.loads((d.out / "metrics.json").read_text())
        assert sorted(metrics["agents"]) == ["0", "1"] and metrics["fused"]["completion_ratio"] > 0
        assert all(a["round"] > 0 for a in metrics["agents"].values())
        assert "agent 0: round" in d.stderr.read_text()  # the live progress line
        assert d.summary()["exit_code"] == 0
        assert leftovers(d.out) == []
    a, b = (load_team_config(d.out / "agents.toml") for d in demos)
    assert a.name != b.name
    assert not {e for x in a.agents for e in x.listen} & {e for x in b.agents for e in x.listen}


@pytest.mark.timeout(200)
@pytest.mark.slow
def test_agent_crash_stops_everything_with_status_1(tmp_path):
    demo = Demo(tmp_path, "crash", "--duration", "120")
    try:
        demo.watch_until_mapping(rounds=2)
        victim = demo.summary()["agents"]["1"]
        os.kill(victim, signal.SIGKILL)  # an agent crashes
        assert demo.wait(60) == EXIT_FAILED, demo.output()
    finally:
        demo.kill()
    err = demo.stderr.read_text()
    assert f"agent 1 (pid {victim}) was killed by SIGKILL" in err, demo.output()
    assert demo.summary()["exit_code"] == EXIT_FAILED
    assert leftovers(demo.out) == []
    assert (demo.out / "checkpoints" / "agent_0.ckpt").is_file()  # the survivor stopped cleanly (SIGTERM)


@pytest.mark.timeout(120)
@pytest.mark.slow
def test_ctrl_c_stops_everything_with_status_130(tmp_path):
    demo = Demo(tmp_path, "sigint", "--duration", "120")
    try:
        demo.watch_until_mapping(rounds=1)
        pids = list(demo.summary()["agents"].values())
        demo.proc.send_signal(signal.SIGINT)  # what Ctrl-C sends to the foreground process
        assert demo.wait(60) == EXIT_INTERRUPTED, demo.output()
    finally:
        demo.kill()
    assert "interrupted" in demo.stderr.read_text()
    assert not any(psutil.pid_exists(p) and psutil.Process(p).status() != psutil.STATUS_ZOMBIE for p in pids)
    assert leftovers(demo.out) == []
