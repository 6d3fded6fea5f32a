"""Soak: N udon-agent processes of one team for a long run; resident memory, crashes, final maps; prints one JSON.

Run: ``.venv/bin/python benchmarks/bench_soak.py`` (8 agents, 600 s; ~12 min on 2 cores) or a short check:
``--agents 3 --duration 60`` (~2 min).

The team (benchmarks/live_team.py: real processes, real Zenoh on loopback, explicit endpoints, multicast off):
``--agents`` robots on a 48-frame synthetic room of 64 x 48 (6 frames each with 8 agents, streamed in the first
rounds; then each maps its keyframes), a 4096-entry grid, 64 rays, B = 10, one round per ``--round-period``
seconds at most (1 s: 8 agents leave part of 2 cores free), 100 % success (every round each agent sends its map
to every other and applies theirs), a checkpoint every 25 rounds, 1 torch thread each.

Every ``--sample-period`` seconds this process reads every agent's resident memory (VmRSS, through psutil) and
CPU time. The soak clock starts once every agent is alive and has applied a map of every peer. After the
warm-up (``--warmup`` of the duration, 20 % by default) it reports per agent the RSS at the end of the warm-up,
the max after it, the growth in percent and a least-squares slope (MB/min), and the team-wide max growth. Then
every agent gets SIGTERM (it finishes its round and writes its final checkpoint).

Checks, each a true/false field of the JSON: every agent alive until the end (``all_alive``), exit 0 after SIGTERM
(``all_exit_zero``), each final checkpoint (written after the SIGTERM) readable with finite theta and non-negative
counters (``all_maps_finite``), and max growth under ``--growth-limit`` percent, 10 (``growth_under_10pct``). The
RSS samples go to ``rss.csv`` in the run folder, with a PNG. Exit status 0 when the soak ran to its end, whatever
the checks say; 1 when it stopped early (``failure``: an agent failed, or the team did not come up).
"""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import statistics
import sys
import tempfile
import time
from contextlib import ExitStack
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
import typer
from live_team import Monitor, Team, TeamSettings, prepare, say, usage, write_team

from udon_mesh.agent.checkpoint import checkpoint_path, read_checkpoint_map
from udon_mesh.cli.common import user_errors
from udon_mesh.cli.options import ConfigOptions, Opt
from udon_mesh.errors import CheckpointError, ConfigError
from udon_mesh.evaluation.plots import plot_consensus_distance
from udon_mesh.processes import AgentFailed

MB = 1e6


@dataclass(frozen=True)
class SoakConfig:
    """One soak run (the team's settings: live_team.TeamSettings, with the overrides in :func:`settings`)."""

    agents: int = 8
    duration_s: float = 600.0  # soak seconds, counted once every agent is up and has heard every peer
    warmup: float = 0.2  # fraction of the duration before the RSS reference is taken
    sample_period_s: float = 5.0  # seconds between RSS samples
    round_period_s: float = 1.0  # minimum seconds per agent round
    success_rate: float = 1.0  # link success rate of every edge
    growth_limit_pct: float = 10.0  # max RSS growth after the warm-up that passes (percent)
    startup_timeout_s: float = 600.0  # for every agent to come up and hear every peer (torch import on busy cores)
    out: Path | None = None  # run folder; None: a new temporary one (kept)

    def __post_init__(self) -> None:
        if self.agents < 2 or not 0 <= self.warmup < 1 or self.duration_s <= 0:
            raise ConfigError("--agents must be >= 2, --warmup in [0, 1), --duration > 0")

    def settings(self) -> TeamSettings:
        return TeamSettings(
            n_agents=self.agents,
            success=self.success_rate,
            n_frames=6 * self.agents,
            rays_per_step=64,
            round_period_s=self.round_period_s,
            checkpoint_every=25,
            status_period_s=1.0,
            snapshot_every_rounds=5,
        )


OPTIONS = ConfigOptions(
    SoakConfig,
    {
        "agents": Opt("--agents"),
        "duration_s": Opt("--duration"),
        "warmup": Opt("--warmup"),
        "sample_period_s": Opt("--sample-period"),
        "round_period_s": Opt("--round-period"),
        "success_rate": Opt("--success-rate"),
        "growth_limit_pct": Opt("--growth-limit"),
        "out": Opt("--out"),
    },
)


def wait_for_team(mon: Monitor, team: Team, n: int, timeout: float) -> float:
    """Every agent alive and applying maps of every peer; returns the seconds it took."""
    edges = [(i, j) for i in range(n) for j in range(n) if i != j]
    return mon.wait(
        lambda: mon.alive() == set(range(n)) and all(mon.applied(i, j) > 0 for i, j in edges),
        timeout,
        f"all {n} agents alive and applying maps of every peer",
        team.check,
    )


def soak(mon: Monitor, team: Team, cfg: SoakConfig) -> tuple[list[dict[str, Any]], str | None]:
    """Sample every agent's RSS and CPU time for the duration; (samples, the failure that ended it early)."""
    samples: list[dict[str, Any]] = []  # {"t", "rss": {agent: bytes}, "cpu": {agent: seconds}}
    began = time.monotonic()
    next_report = began
    while True:
        t = time.monotonic() - began
        row: dict[str, Any] = {"t": round(t, 1), "rss": {}, "cpu": {}}
        for a in team.agents:
            got = usage(a.proc.pid)
            if got is not None:
                row["rss"][a.agent_id], row["cpu"][a.agent_id] = got
        samples.append(row)
        if time.monotonic() >= next_report:
            rounds = [mon.round(i) for i in range(cfg.agents)]
            say(
                f"soak {t:.0f}/{cfg.duration_s:g} s | rounds {min(rounds)}..{max(rounds)} | RSS "
                f"{min(row['rss'].values(), default=0) / MB:.0f}..{max(row['rss'].values(), default=0) / MB:.0f} MB"
            )
            next_report += 60.0
        if t >= cfg.duration_s:
            return samples, None
        deadline = min(began + cfg.duration_s, time.monotonic() + cfg.sample_period_s)
        while (left := deadline - time.monotonic()) > 0:
            try:
                team.check()
            except AgentFailed as err:
                return samples, str(err)
            mon.pump(min(left, 1.0))


def rss_summary(samples: list[dict[str, Any]], agent: int, warmup_s: float) -> dict[str, Any]:
    """Agent ``agent``'s RSS: at the end of the warm-up (first sample at or after it), max after it, growth."""
    series = [(s["t"], s["rss"][agent] / MB) for s in samples if agent in s["rss"]]
    after = [(t, mb) for t, mb in series if t >= warmup_s]
    if not after:
        return {"samples": len(series), "at_warmup_mb": None, "max_after_mb": None, "growth_pct": None}
    ref, peak = after[0][1], max(mb for _, mb in after)
    slope = None
    if len(after) > 2:
        ts, ms = [t for t, _ in after], [mb for _, mb in after]
        slope = statistics.linear_regression(ts, ms).slope * 60.0
    return {
        "samples": len(series),
        "first_mb": round(series[0][1], 1),
        "at_warmup_mb": round(ref, 1),
        "max_after_mb": round(peak, 1),
        "last_mb": round(series[-1][1], 1),
        "growth_pct": round(100.0 * (peak - ref) / ref, 2),
        "slope_mb_per_min": None if slope is None else round(slope, 3),
    }


def final_maps(ckpt_dir: Path, n: int, signalled: float) -> dict[str, dict[str, Any]]:
    """Each agent's final checkpoint: round, written after the SIGTERM, theta finite, counters >= 0."""
    out = {}
    for i in range(n):
        try:
            ck = read_checkpoint_map(checkpoint_path(ckpt_dir, i))
        except (FileNotFoundError, CheckpointError) as err:  # a NaN theta is a CheckpointError
            out[str(i)] = {"finite": False, "error": str(err)}
            continue
        finite = bool(torch.isfinite(ck.theta).all()) and bool((ck.counters >= 0).all())
        out[str(i)] = {
            "round": ck.round,
            "frames": ck.frames_mapped,
            "written_after_sigterm": ck.written_at >= signalled,
            "finite": finite,
            "theta_rms": round(math.sqrt(float(ck.theta.double().pow(2).mean())), 5),
            "counters_max": int(ck.counters.max()),
        }
    return out


def write_series(folder: Path, samples: list[dict[str, Any]], n: int, warmup_s: float) -> tuple[Path, Path]:
    """rss.csv (t_s, agent, rss_mb, cpu_s) and rss.png (RSS per agent over time, the warm-up end marked)."""
    path = folder / "rss.csv"
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t_s", "agent", "rss_mb", "cpu_s"])
        for s in samples:
            for a in sorted(s["rss"]):
                w.writerow([s["t"], a, round(s["rss"][a] / MB, 2), round(s["cpu"][a], 2)])
    lines = {f"agent {a}": [s["rss"][a] / MB if a in s["rss"] else None for s in samples] for a in range(n)}
    png = plot_consensus_distance(
        [s["t"] for s in samples],
        lines,
        folder / "rss.png",
        events=[(warmup_s, "warm-up end")],
        ylabel="resident memory (MB)",
        title="bench_soak: RSS per agent",
        log_y="linear",
    )
    return path, png


def run(cfg: SoakConfig) -> dict[str, Any]:
    """Start the team, soak, stop it with SIGTERM, read the final checkpoints (module doc)."""
    began = time.monotonic()
    folder = Path(cfg.out) if cfg.out else Path(tempfile.mkdtemp(prefix="bench_soak_"))
    settings = cfg.settings()
    team_cfg = write_team(folder, settings, "soak")
    dataset = prepare(team_cfg)
    n, warmup_s = cfg.agents, cfg.warmup * cfg.duration_s
    load_before = os.getloadavg()
    out: dict[str, Any] = {
        "agents": n,
        "duration_s": cfg.duration_s,
        "warmup_s": warmup_s,
        "config": {**asdict(cfg), "out": str(folder)},
        "team": settings.describe(),
    }
    samples: list[dict[str, Any]] = []
    failure = None
    with ExitStack() as stack:  # the agents are stopped and the observer closed, whatever happens
        mon = stack.enter_context(Monitor(team_cfg, dataset))
        team = Team(team_cfg, settings.threads)
        stack.callback(team.close)
        team.start()
        out["agent_command"] = " ".join(team.command(0))
        try:
            out["startup_s"] = round(wait_for_team(mon, team, n, cfg.startup_timeout_s), 1)
            say(f"all {n} agents up after {out['startup_s']} s; soaking for {cfg.duration_s:g} s")
            samples, failure = soak(mon, team, cfg)
        except (TimeoutError, AgentFailed) as err:
            failure = str(err)
        alive = {a.agent_id for a in team.agents if a.proc.poll() is None}
        mon.pump(1.0)
        out["rounds"] = {str(i): mon.round(i) for i in range(n)}
        out["maps_applied"] = {str(i): mon.applied(i) for i in range(n)}
        out["min_maps_applied_per_edge"] = min(
            (mon.applied(i, j) for i in range(n) for j in range(n) if i != j), default=0
        )
        out["rejected"] = {str(i): mon.status(i).get("rejected", 0) for i in range(n)}
        say("stopping the agents (SIGTERM: final checkpoints)")
        signalled = time.time()
        codes = team.stop(60.0)
    rss = {str(i): rss_summary(samples, i, warmup_s) for i in range(n)}
    growth = [r["growth_pct"] for r in rss.values() if r["growth_pct"] is not None]
    maps = final_maps(team_cfg.checkpoint_dir(), n, signalled)
    csv_path, png = write_series(folder, samples, n, warmup_s) if samples else (None, None)
    last = samples[-1] if samples else {"cpu": {}, "t": 0}
    out.update(
        {
            "rss_mb": rss,
            "max_growth_pct": max(growth, default=None),
            "growth_under_10pct": bool(growth) and len(growth) == n and max(growth) < cfg.growth_limit_pct,
            "growth_limit_pct": cfg.growth_limit_pct,  # the limit "growth_under_10pct" checks (--growth-limit)
            "all_alive": failure is None and alive == set(range(n)),
            "exit_codes": {str(a): c for a, c in codes.items()},
            "all_exit_zero": len(codes) == n and all(c == 0 for c in codes.values()),
            "all_maps_finite": all(m["finite"] for m in maps.values()),
            "final_checkpoints": maps,
            "cpu_share": {str(a): round(c / last["t"], 3) for a, c in sorted(last["cpu"].items())} if last["t"] else {},
            "soaked_s": last["t"],
            "failure": failure,
            "load_before": [round(x, 2) for x in load_before],
            "load_after": [round(x, 2) for x in os.getloadavg()],
            "rss_csv": str(csv_path) if csv_path else None,
            "rss_png": str(png) if png else None,
            "run_folder": str(folder),
            "wall_s": round(time.monotonic() - began, 1),
        }
    )
    return out


@OPTIONS.command
def main(cfg: SoakConfig) -> None:
    """Soak: N udon-agent processes of one team for a long run (module doc)."""
    torch.set_num_threads(1)  # the agents have the cores
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # through the ExitStack: the agents are stopped
    res = run(cfg)
    print(json.dumps({"command": " ".join(["python", *sys.argv]), **res}, indent=2))
    if res["failure"] is not None:
        raise SystemExit(f"bench_soak: the soak stopped early: {res['failure']}")


if __name__ == "__main__":
    typer.run(user_errors(main))
