"""Live input against disk: a team fed by udon-feed processes reaches the fused completion of the same team reading
its frames from disk, in the same wall time (issue 20's target: within 1 point, 3 agents, 5 frames/s).

Two runs of the same agents.toml (3 udon-agent processes on loopback, the synthetic room, UDON at 100 % success):

- disk: each agent streams its share from disk at ``--fps`` ([[agents]] frame_rate);
- live: each agent runs ``--source live`` and one ``udon-feed --id i --fps FPS`` per agent plays that share over
  Zenoh as ROS 2 CDR messages; the agents take the newest frame each round.

Each agent runs ``--duration SECONDS``, then udon-collect scores the checkpoints. Prints JSON: the fused (and mean)
completion of both runs, their difference in points, and each live agent's frames received, mapped, dropped and
its last lag (from its stop event).

    python benchmarks/bench_live.py --seconds 90 --frames 60 --fps 5
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import typer

from udon_mesh import processes
from udon_mesh.agent.status import read_events
from udon_mesh.agent.team_file import write_team_file
from udon_mesh.cli.common import user_errors
from udon_mesh.cli.options import ConfigOptions, Opt
from udon_mesh.data.registry import open_dataset
from udon_mesh.kernels import prepare_cpu_kernels

DATASET = "room"
TEAM = "benchlive"


@dataclass(frozen=True)
class LiveBenchConfig:
    """Both runs' team and scene (the field names are the keys of the printed "settings")."""

    agents: int = 3
    frames: int = 60  # frames of the synthetic room (split among the agents)
    width: int = 64
    height: int = 48
    fps: float = 5.0  # camera frames per second (disk: frame_rate; live: feeds)
    seconds: float = 90.0  # wall time of each agent (--duration)
    rays: int = 256
    log2_table_size: int = 12
    round_period: float = 0.2
    protocol: str = "fast"
    out: Path = Path("runs/bench_live")


OPTIONS = ConfigOptions(
    LiveBenchConfig,
    {
        name: Opt("--" + name.replace("_", "-"))
        for name in (
            "agents",
            "frames",
            "width",
            "height",
            "fps",
            "seconds",
            "rays",
            "log2_table_size",
            "round_period",
            "protocol",
            "out",
        )
    },
)


def sections(cfg: LiveBenchConfig, listen: list[str], bounds) -> dict:
    """The agents.toml of both runs (the live run reads [live]; the disk run ignores it)."""
    return {
        "team": {"name": TEAM, "n_agents": cfg.agents, "method": "udon", "seed": 0},
        "map": {"mapper": {"rays_per_step": cfg.rays}, "grid": {"log2_table_size": cfg.log2_table_size}},
        "consensus": {"primal_steps": 10},
        "checkpoint": {"dir": "checkpoints", "every_rounds": 0},
        "daemon": {"threads": 1, "round_period_s": cfg.round_period, "status_period_s": 1.0, "log_period_s": 10.0},
        "datasets": {
            DATASET: {"kind": "synthetic-room", "n_frames": cfg.frames, "width": cfg.width, "height": cfg.height}
        },
        "live": {"bounds": [list(bounds.lo), list(bounds.hi)], "wait_s": 120.0},
        "agents": [
            {"id": i, "listen": [ep], "connect": [e for e in listen if e != ep], "frame_rate": cfg.fps}
            for i, ep in enumerate(listen)
        ],
    }


def env() -> dict[str, str]:
    out = dict(os.environ)
    root = str(Path(__file__).resolve().parents[1])
    out["PYTHONPATH"] = os.pathsep.join(p for p in (root, out.get("PYTHONPATH")) if p)
    out.update(PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1", COLUMNS="200")
    return out


def start(cmd: list[str], log: Path, cwd: Path) -> subprocess.Popen:
    """An agent or feed process of the run (its own process group, dies with this one), one torch thread."""
    return processes.spawn(cmd, log, cwd, threads=1)


def run_team(folder: Path, cfg: LiveBenchConfig, live: bool) -> dict:
    """One run: the agents (and feeds) until their --duration, then udon-collect on the checkpoints."""
    codes, wall = run_agents(folder, cfg, live)
    if any(codes):
        raise SystemExit(f"an agent failed ({codes}); see {folder / 'logs'}")
    metrics = collect(folder, cfg.protocol)
    stops = [read_events(folder / "logs" / f"agent_{i}.log", "stop")[-1] for i in range(cfg.agents)]
    keep = (
        "frames",
        "round",
        "frames_received",
        "frames_dropped",
        "frames_unpaired",
        "source_lag_s",
        "source_age_s",
        "messages_bad",
        "stream_restarts",
    )
    return {
        "wall_s": round(wall, 1),
        "fused": metrics["fused"],
        "mean": metrics["mean"],
        "agents": [{k: s[k] for k in keep if k in s} for s in stops],
    }


def run_agents(folder: Path, cfg: LiveBenchConfig, live: bool) -> tuple[list[int], float]:
    """The team's udon-agent processes (live: and one udon-feed each) until the agents end; (their exit codes,
    the seconds they ran)."""
    config, n, py = folder / "agents.toml", cfg.agents, sys.executable
    agents = []
    for i in range(n):
        source = ["--source", "live"] if live else ["--dataset", DATASET]
        agents.append(
            start(
                [
                    py,
                    "-m",
                    "udon_mesh.cli.agent",
                    "--id",
                    str(i),
                    "--config",
                    str(config),
                    *source,
                    "--duration",
                    str(cfg.seconds),
                    "--log-json",
                ],
                folder / "logs" / f"agent_{i}.log",
                folder,
            )
        )
    feeds = (
        [
            start(
                [
                    py,
                    "-m",
                    "udon_mesh.cli.feed",
                    "--id",
                    str(i),
                    "--dataset",
                    DATASET,
                    "--config",
                    str(config),
                    "--fps",
                    str(cfg.fps),
                    "--wait",
                    "300",
                ],
                folder / "logs" / f"feed_{i}.log",
                folder,
            )
            for i in range(n)
        ]
        if live
        else []
    )
    began = time.monotonic()
    codes = [p.wait(timeout=cfg.seconds + 600) for p in agents]
    wall = time.monotonic() - began
    for f in feeds:
        if f.poll() is None:
            f.terminate()
        f.wait(timeout=30)
    return codes, wall


def collect(folder: Path, protocol: str) -> dict:
    """udon-collect's metrics of the team's final checkpoints in ``folder``."""
    out = folder / "collect"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "udon_mesh.cli.collect",
            "--config",
            str(folder / "agents.toml"),
            "--from-checkpoints",
            str(folder / "checkpoints"),
            "--dataset",
            DATASET,
            "--out",
            str(out),
            "--no-report",
            "--protocol",
            protocol,
        ],
        check=True,
        env=env(),
        cwd=folder,
        stdout=subprocess.DEVNULL,
    )
    return json.loads((out / "metrics.json").read_text())


@OPTIONS.command
def main(cfg: LiveBenchConfig) -> None:
    """Live input against disk: the fused completion of a team fed by udon-feed and of one reading disk."""
    prepare_cpu_kernels()  # built once here, not by every agent
    results = {}
    for name, live in (("disk", False), ("live", True)):
        folder = (cfg.out / f"{time.strftime('%Y%m%d-%H%M%S')}-{name}").resolve()
        listen = processes.endpoints(processes.free_ports(cfg.agents))
        bounds = open_dataset(
            "synthetic-room", synthetic_kwargs={"n_frames": cfg.frames, "width": cfg.width, "height": cfg.height}
        ).bounds
        write_team_file(folder, sections(cfg, listen, bounds), key=True)
        results[name] = run_team(folder, cfg, live)
    fused = {k: results[k]["fused"]["completion_ratio"] for k in results}
    print(
        json.dumps(
            {
                "settings": asdict(cfg) | {"out": str(cfg.out)},
                "fused_completion_ratio": fused,
                "difference_points": round(fused["live"] - fused["disk"], 2),  # both in percent
                "runs": results,
            },
            indent=2,
            default=str,
        )
    )


if __name__ == "__main__":
    typer.run(user_errors(main))
