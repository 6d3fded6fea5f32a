"""What a live viewer costs the agents it watches (issue 20: "its refresh costs the agents nothing measurable").

A team of real udon-agent processes on loopback (benchmarks/live_team.py) maps flat out (no minimum round period)
through alternating phases of ``--phase`` seconds: ``off`` (nobody watches) and ``on`` (``udon-collect --viewer
--watch W`` runs, and with ``--browser`` a headless Chromium keeps the page open, so every refresh also goes to a
browser). The agents are pinned to the first CPU and everything else (this process, the collector and its
meshing, the browser) to the others, so that the collector's own work does not take the agents' core: what is
left is what watching costs the agents themselves (answering snapshot queries; the snapshot is encoded by the
agent's round whether or not anyone asks). Needs at least 2 CPUs.

Per phase and agent: rounds per minute and CPU milliseconds per round (psutil), maps applied per minute; per
``on`` phase the collector's refreshes (its log). Prints JSON with the ratio on / off of each and, as the yardstick
of "measurable", the spread between phases of the same kind.

    python benchmarks/bench_viewer_cost.py                       # 3 agents, 4 phases of 60 s, with a browser
    python benchmarks/bench_viewer_cost.py --phase 30 --no-browser
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import ExitStack
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import psutil
import torch
import typer
from live_team import Monitor, Team, TeamSettings, prepare, say, tool_env, usage, write_team

from udon_mesh import processes
from udon_mesh.cli.common import user_errors
from udon_mesh.cli.options import ConfigOptions, Opt
from udon_mesh.errors import ConfigError

CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


@dataclass(frozen=True)
class ViewerCostConfig:
    """One run (the team: live_team.TeamSettings with the overrides in :meth:`settings`)."""

    agents: int = 3
    phase_s: float = 60.0  # seconds per phase
    phases: int = 4  # off, on, off, on, ...
    watch_s: float = 5.0  # the collector's refresh period (udon-collect --watch)
    browser: bool = True  # keep the page open in headless Chromium (playwright) during the on phases
    protocol: str = "fast"  # the collector's scoring (fast: more refreshes, more snapshot queries per phase)
    log2_table_size: int = 16  # the demo's grid (65,536 rows per level): snapshots of the demo's size
    startup_timeout_s: float = 600.0
    out: Path | None = None  # run folder; None: a new temporary one (kept)

    def __post_init__(self) -> None:
        if self.agents < 2 or self.phases < 2 or self.phase_s <= 0 or self.watch_s <= 0:
            raise ConfigError("--agents and --phases must be >= 2, --phase and --watch > 0")

    def settings(self) -> TeamSettings:
        return TeamSettings(
            n_agents=self.agents,
            log2_table_size=self.log2_table_size,
            round_period_s=0.0,
            status_period_s=1.0,
            snapshot_every_rounds=1,
        )


OPTIONS = ConfigOptions(
    ViewerCostConfig,
    {
        "agents": Opt("--agents"),
        "phase_s": Opt("--phase"),
        "phases": Opt("--phases"),
        "watch_s": Opt("--watch"),
        "browser": Opt("--browser/--no-browser"),
        "protocol": Opt("--protocol"),
        "log2_table_size": Opt("--log2-table-size"),
        "out": Opt("--out"),
    },
)


@contextlib.contextmanager
def watching(folder: Path, team_file: Path, cfg: ViewerCostConfig, phase: int):
    """``udon-collect --viewer --watch`` (and the page in headless Chromium with ``cfg.browser``) while the block
    runs, from its second snapshot fetch on (the first refresh is done); yields the collector's log path."""
    port = processes.free_ports(1)[0]
    log = folder / f"collect_{phase}.log"
    cmd = [
        sys.executable,
        "-m",
        "udon_mesh.cli.collect",
        "--config",
        str(team_file),
        "--viewer",
        "--viewer-port",
        str(port),
        "--watch",
        str(cfg.watch_s),
        "--no-report",
        "--protocol",
        cfg.protocol,
        "--out",
        str(folder / f"collect_{phase}"),
    ]
    with open(log, "wb") as f:
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT, env=tool_env())
    try:
        with ExitStack() as stack:
            if cfg.browser:
                stack.enter_context(browser_page(f"http://127.0.0.1:{port}", proc))
            deadline = time.monotonic() + cfg.startup_timeout_s
            while refreshes(log) < 2:  # the first refresh done: the collector is up and refreshing
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"udon-collect did not start refreshing; its log: {log}")
                time.sleep(0.5)
            yield log
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@contextlib.contextmanager
def browser_page(url: str, proc: subprocess.Popen):
    """Headless Chromium with ``url`` open (retried until the collector serves it)."""
    from playwright.sync_api import Error, sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=shutil.which("chromium"), headless=True, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 960, "height": 640})
            deadline = time.monotonic() + 120
            while True:
                try:
                    page.goto(url, timeout=10_000)
                    break
                except Error:
                    if proc.poll() is not None or time.monotonic() > deadline:
                        raise
                    time.sleep(1.0)
            yield page
        finally:
            browser.close()


class Pinner(threading.Thread):
    """Keeps every thread of this process's descendants, except the agents, on ``cpus``: Chromium's software
    renderer (SwiftShader) sets its worker threads' affinity to every CPU itself, which would put the browser on
    the agents' core. Counts the threads it had to move back."""

    def __init__(self, cpus: list[int], agents: set[int]):
        super().__init__(daemon=True)
        self.cpus, self.agents, self.moved = set(cpus), agents, 0
        self.stopping = threading.Event()

    def run(self) -> None:
        while not self.stopping.wait(0.5):
            for proc in psutil.Process().children(recursive=True):
                if proc.pid in self.agents:
                    continue
                with contextlib.suppress(psutil.Error):
                    for t in proc.threads():
                        with contextlib.suppress(OSError):
                            if os.sched_getaffinity(t.id) != self.cpus:
                                os.sched_setaffinity(t.id, self.cpus)
                                self.moved += 1

    def stop(self) -> None:
        self.stopping.set()
        self.join()


def measure(mon: Monitor, team: Team, seconds: float, agent_cpu: int) -> dict[str, Any]:
    """Each agent's rounds, CPU seconds and maps applied over ``seconds`` (status messages pumped meanwhile), and
    how the agents' CPU spent its time (/proc/stat: user, system, idle, steal ...)."""

    def snap() -> dict[int, tuple[int, float, int]]:
        mon.pump(0.5)
        return {
            a.agent_id: (mon.round(a.agent_id), (usage(a.proc.pid) or (0, 0.0))[1], mon.applied(a.agent_id))
            for a in team.agents
        }

    first, cpu0, t0 = snap(), cpu_ticks(agent_cpu), time.monotonic()
    while time.monotonic() - t0 < seconds:
        team.check()
        mon.pump(1.0)
    last, cpu1, dt = snap(), cpu_ticks(agent_cpu), time.monotonic() - t0
    spent = {k: cpu1[k] - cpu0[k] for k in cpu0}
    total = sum(spent.values()) or 1
    out = {}
    for i, (r0, c0, m0) in first.items():
        r1, c1, m1 = last[i]
        rounds = max(r1 - r0, 0)
        out[str(i)] = {
            "rounds": rounds,
            "rounds_per_min": round(60.0 * rounds / dt, 2),
            "cpu_ms_per_round": round(1000.0 * (c1 - c0) / rounds, 1) if rounds else None,
            "maps_applied_per_min": round(60.0 * (m1 - m0) / dt, 2),
        }
    share = {
        k: round(v / total, 3)
        for k, v in spent.items()
        if k in ("user", "system", "idle", "iowait", "softirq", "steal")
    }
    return {"seconds": round(dt, 1), "agents": out, f"cpu{agent_cpu}_share": share}


def cpu_ticks(cpu: int) -> dict[str, int]:
    """The kernel's time counters of CPU ``cpu`` (/proc/stat, in clock ticks)."""
    names = ("user", "nice", "system", "idle", "iowait", "irq", "softirq", "steal")
    with open("/proc/stat") as f:
        for line in f:
            if line.startswith(f"cpu{cpu} "):
                return dict(zip(names, map(int, line.split()[1:9]), strict=True))
    raise RuntimeError(f"cpu{cpu} not in /proc/stat")


def refreshes(log: Path) -> int:
    """The collector's refreshes: the snapshot fetches its log reports."""
    return sum("fetching the snapshots" in line for line in log.read_text(errors="replace").splitlines())


def summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per quantity: mean over agents and phases of each kind, ratio on / off, and the spread between phases of
    the same kind (max / min of the phase means), the noise a real cost would have to exceed."""
    out: dict[str, Any] = {}
    for key in ("rounds_per_min", "cpu_ms_per_round", "maps_applied_per_min"):
        per_phase: dict[str, list[float]] = {"off": [], "on": []}
        for row in rows:
            vals = [a[key] for a in row["agents"].values() if a[key] is not None]
            if vals:
                per_phase[row["kind"]].append(statistics.fmean(vals))
        off, on = per_phase["off"], per_phase["on"]
        if not off or not on:
            continue
        spread = [max(v) / min(v) for v in (off, on) if len(v) > 1 and min(v) > 0]
        out[key] = {
            "off": round(statistics.fmean(off), 2),
            "on": round(statistics.fmean(on), 2),
            "on_over_off": round(statistics.fmean(on) / statistics.fmean(off), 3) if statistics.fmean(off) else None,
            "same_kind_spread": round(max(spread), 3) if spread else None,
        }
    return out


def run(cfg: ViewerCostConfig) -> dict[str, Any]:
    """Start the team, alternate the phases, stop it (module doc)."""
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        raise ConfigError("bench_viewer_cost needs at least 2 CPUs: the agents get one, the viewer the rest")
    began = time.monotonic()
    folder = Path(cfg.out) if cfg.out else Path(tempfile.mkdtemp(prefix="bench_viewer_cost_"))
    settings = cfg.settings()
    team_cfg = write_team(folder, settings, "viewcost")
    dataset = prepare(team_cfg)
    out: dict[str, Any] = {
        "config": {**asdict(cfg), "out": str(folder)},
        "team": settings.describe(),
        "agent_cpus": cpus[:1],
        "viewer_cpus": cpus[1:],
        "load_before": [round(x, 2) for x in os.getloadavg()],
    }
    rows: list[dict[str, Any]] = []
    with ExitStack() as stack:
        team = Team(team_cfg, settings.threads)
        stack.callback(team.close)
        os.sched_setaffinity(0, cpus[:1])  # the agents inherit the first CPU ...
        team.start()
        os.sched_setaffinity(0, cpus[1:])  # ... and this process, the collector and the browser get the rest
        pinner = Pinner(cpus[1:], set(team.pids().values()))
        pinner.start()
        stack.callback(pinner.stop)
        mon = stack.enter_context(Monitor(team_cfg, dataset))
        n = cfg.agents
        mon.wait(
            lambda: mon.alive() == set(range(n)) and all(mon.applied(i) > 0 for i in range(n)),
            cfg.startup_timeout_s,
            f"all {n} agents alive and applying maps",
            team.check,
        )
        for phase in range(cfg.phases):
            kind = "on" if phase % 2 else "off"
            say(f"phase {phase + 1}/{cfg.phases}: viewer {kind} for {cfg.phase_s:g} s")
            if kind == "off":
                rows.append({"phase": phase, "kind": kind, **measure(mon, team, cfg.phase_s, cpus[0])})
                continue
            with watching(folder, Path(team_cfg.file), cfg, phase) as log:  # the clock starts once the page is open
                row = {"phase": phase, "kind": kind, **measure(mon, team, cfg.phase_s, cpus[0])}
            row["collector_refreshes"] = refreshes(log) - 2  # fetches that began during the phase
            rows.append(row)
        codes = team.stop(60.0)
    out.update(
        {
            "phases": rows,
            "summary": summary(rows),
            "threads_moved_off_the_agents_cpu": pinner.moved,
            "exit_codes": {str(a): c for a, c in codes.items()},
            "load_after": [round(x, 2) for x in os.getloadavg()],
            "run_folder": str(folder),
            "wall_s": round(time.monotonic() - began, 1),
        }
    )
    return out


@OPTIONS.command
def main(cfg: ViewerCostConfig) -> None:
    """What a live viewer costs the agents it watches (module doc)."""
    torch.set_num_threads(1)
    res = run(cfg)
    print(json.dumps({"command": " ".join(["python", *sys.argv]), **res}, indent=2))


if __name__ == "__main__":
    typer.run(user_errors(main))
