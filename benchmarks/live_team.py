"""A team of real udon-agent processes on loopback, for the survival benchmarks (bench_soak, bench_recovery).

The run folder gets an agents.toml (one ``[[agents]]`` table per robot: an explicit ``tcp/127.0.0.1:<port>``
listen endpoint and a connect to every other robot's; multicast scouting off, the TransportConfig default), a
team key, ``logs/agent_<id>.log`` and ``checkpoints/``. Each agent runs udon demo's command line
(``udon-agent --id I --config agents.toml --dataset demo-room``) with ``--log-json``, as its own process group
with PR_SET_PDEATHSIG (udon_mesh.processes.Team), so a benchmark that dies takes its agents along; :class:`Team`
adds starting one agent again (the same command: it resumes from its checkpoint) and ``kill -9`` of one.
:class:`Monitor` is udon-collect's read-only observer (LiveSource): liveliness, status messages, snapshots;
:class:`Timeline` samples the consensus distance of the live agents and notes events.
"""

from __future__ import annotations

import math
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import psutil
import torch

from udon_mesh import demo, processes
from udon_mesh.agent.config import TeamConfig
from udon_mesh.agent.status import read_events
from udon_mesh.agent.team_file import write_team_file
from udon_mesh.collect.collector import TeamView, initial_map
from udon_mesh.collect.job import observer_transport
from udon_mesh.collect.sources import LiveSource
from udon_mesh.consensus.config import ConsensusConfig
from udon_mesh.data.frame import RGBDDataset
from udon_mesh.data.registry import open_dataset
from udon_mesh.kernels import prepare_cpu_kernels


@dataclass(frozen=True)
class TeamSettings:
    """The team, scene and map of a survival run (written into its agents.toml)."""

    n_agents: int = 3
    success: float = 1.0  # per-message delivery probability of every directed edge ([links.default])
    seed: int = 0  # team seed: initial map, ray sampling, link draws
    n_frames: int = 30  # frames of the synthetic room (split evenly: each agent streams n_frames / n_agents)
    width: int = 64  # image size in pixels (udon demo's "quick" profile)
    height: int = 48
    log2_table_size: int = 12  # hash-grid entries per level (4096; Co-SLAM: 16)
    rays_per_step: int = 128  # rays per primal step (Co-SLAM: 2048)
    primal_steps: int = 10  # B of Algorithm 1 (UDON: 10; with B = 2 at 100 % success the duals grow every round)
    round_period_s: float = 0.5  # minimum seconds per round: bounds the CPU the team takes from a shared machine
    checkpoint_every: int = 10  # K: rounds between periodic checkpoints
    status_period_s: float = 0.5  # seconds between status messages
    snapshot_every_rounds: int = 1  # the served snapshot is this many rounds old at most
    threads: int = 1  # torch threads per agent
    silent_edges: str = ConsensusConfig.silent_edges  # UDON's [consensus] silent_edges (anchor; the paper: drop)

    def describe(self) -> dict[str, Any]:
        """The settings as the JSON reports them."""
        return {
            "agents": self.n_agents,
            "success_rate": self.success,
            "scene": f"synthetic room, {self.n_frames} "
            f"frames of {self.width} x {self.height} ({self.n_frames // self.n_agents} per agent)",
            "grid_entries_per_level": 2**self.log2_table_size,
            "rays_per_step": self.rays_per_step,
            "primal_steps": self.primal_steps,
            "round_period_s": self.round_period_s,
            "checkpoint_every_rounds": self.checkpoint_every,
            "torch_threads_per_agent": self.threads,
            "silent_edges": self.silent_edges,
        }


def team_sections(s: TeamSettings, team: str) -> dict:
    """The run's agents.toml tables."""
    return {
        "team": {"name": team, "n_agents": s.n_agents, "method": "udon", "seed": s.seed},
        "map": {"mapper": {"rays_per_step": s.rays_per_step}, "grid": {"log2_table_size": s.log2_table_size}},
        "consensus": {"primal_steps": s.primal_steps, "silent_edges": s.silent_edges},
        "checkpoint": {"dir": "checkpoints", "every_rounds": s.checkpoint_every},
        "daemon": {
            "threads": s.threads,
            "round_period_s": s.round_period_s,
            "status_period_s": s.status_period_s,
            "log_period_s": 10.0,
            "snapshot_every_rounds": s.snapshot_every_rounds,
        },
        "links": {"default": {"success": s.success}},
        "datasets": {
            demo.DATASET: {"kind": "synthetic-room", "n_frames": s.n_frames, "width": s.width, "height": s.height}
        },
    }


def write_team(folder: Path, settings: TeamSettings, prefix: str) -> TeamConfig:
    """agents.toml (a run-unique team name ``<prefix>-<date>-<time>-<random>``, free loopback ports) and team.key
    in ``folder``; returns the parsed config."""
    team = demo.run_name().replace("demo", prefix, 1)
    listen = processes.endpoints(processes.free_ports(settings.n_agents))
    header = "Written by benchmarks/live_team.py. The maps again: udon-collect --config THIS_FILE --from-checkpoints checkpoints"
    return write_team_file(folder, team_sections(settings, team), listen=listen, header=header)


def prepare(team: TeamConfig) -> RGBDDataset:
    """Build the map's kernels and render the room once here, so that N agents starting together do neither."""
    for reason in prepare_cpu_kernels():
        say(f"{reason}; the agents use the slower pure-PyTorch path there")
    return open_dataset(demo.DATASET, config_path=Path(team.file))


class Team(processes.Team):
    """udon demo's agent processes (start, restart or kill one, stop with SIGTERM then SIGKILL) with --log-json,
    plus the events of their logs."""

    def __init__(self, team: TeamConfig, threads: int):
        config = Path(team.file).resolve()
        super().__init__(
            config,
            team.team.n_agents,
            config.parent / "logs",
            threads,
            dataset=demo.DATASET,
            extra_args=("--log-json",),
        )

    def events(self, agent_id: int, name: str) -> list[dict]:
        """The JSON events ``name`` of agent ``agent_id``'s log so far (every run of it: the log is appended)."""
        return read_events(self.logs / f"agent_{agent_id}.log", name)

    def close(self) -> None:
        """Stop whatever still runs (SIGTERM, 15 s, SIGKILL of every group): the ExitStack callback."""
        if any(a.proc.poll() is None for a in self.agents):
            self.stop(15.0)


def usage(pid: int) -> tuple[int, float] | None:
    """(resident memory in bytes, CPU seconds user + system) of process ``pid`` (psutil; the RSS is VmRSS on
    Linux); None when it is gone."""
    try:
        proc = psutil.Process(pid)
        with proc.oneshot():
            cpu = proc.cpu_times()
            return proc.memory_info().rss, cpu.user + cpu.system
    except psutil.Error:
        return None


class Monitor:
    """The benchmark's read-only observer of the team: liveliness, status messages and snapshots (LiveSource,
    as udon-collect). Use in a ``with`` block."""

    def __init__(self, team: TeamConfig, dataset: RGBDDataset):
        transport = observer_transport(team)  # connects to every [[agents]] listen endpoint
        view = TeamView.from_team_config(team)
        self.live = LiveSource(transport, view.codec, transport.team_key(), initial=initial_map(view, dataset))

    def __enter__(self) -> Monitor:
        self.live.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.live.__exit__(*exc)

    def alive(self) -> set[int]:
        return self.live.agents()

    def pump(self, timeout: float) -> None:
        self.live.pump(timeout)

    def status(self, agent: int) -> dict[str, Any]:
        """The newest status body of ``agent`` ({} before the first)."""
        entry = self.live.book.latest.get(agent)
        return {} if entry is None else entry.body

    def round(self, agent: int) -> int:
        return int(self.status(agent).get("round", -1))

    def applied(self, agent: int, peer: int | None = None) -> int:
        """Maps ``agent`` applied from ``peer`` (None: from everyone), as its status reports."""
        got = self.status(agent).get("maps_applied", {})
        return sum(got.values()) if peer is None else int(got.get(str(peer), 0))

    def loss(self, agent: int, after_round: int, last_round: int) -> dict[str, Any]:
        """Mean reconstruction loss of ``agent`` over its rounds in (after_round, last_round] that a status
        message reported (one per status period: about one per round here)."""
        rows = [
            v["reconstruction"]
            for r, v in self.live.book.history.get(agent, {}).items()
            if after_round < r <= last_round and "reconstruction" in v
        ]
        return {
            "mean": statistics.fmean(rows) if rows else None,
            "rounds": len(rows),
            "from_round": after_round + 1,
            "to_round": last_round,
        }

    def forget(self, agent: int) -> None:
        """Drop ``agent``'s newest status (it restarts: wait for the new process's)."""
        self.live.book.latest.pop(agent, None)

    def wait(self, cond: Callable[[], Any], timeout: float, what: str, check: Callable[[], None]) -> float:
        """Pump status messages until ``cond()`` is true; ``check()`` runs in between (it raises when an agent
        died). Returns the seconds waited; TimeoutError naming ``what`` after ``timeout``."""
        began = time.monotonic()
        while not cond():
            check()
            if time.monotonic() - began > timeout:
                raise TimeoutError(f"timed out after {timeout:g} s waiting for {what}")
            self.pump(0.2)
        return time.monotonic() - began

    def thetas(self, agents: set[int], timeout: float = 5.0) -> dict[int, torch.Tensor]:
        """The snapshot map Theta_i (float32 [P, F]) of each of ``agents`` that answers."""
        return {m.agent_id: m.theta for m in self.live.fetch(timeout, agents=agents)}


def pairwise_rms(thetas: dict[int, torch.Tensor]) -> dict[tuple[int, int], float]:
    """RMS(Theta_i - Theta_j) = sqrt(mean over every [P, F] table entry of the squared difference), for each pair
    i < j of ``thetas`` (Simulator.consensus_distance's terms, here between live agents' snapshots)."""
    ids = sorted(thetas)
    return {
        (i, j): math.sqrt(float(((thetas[i].double() - thetas[j].double()) ** 2).mean()))
        for n, i in enumerate(ids)
        for j in ids[n + 1 :]
    }


def consensus_distance(pairs: dict[tuple[int, int], float]) -> float | None:
    """Mean of :func:`pairwise_rms` over the pairs; None with fewer than two maps."""
    return statistics.fmean(pairs.values()) if pairs else None


def distance_to_others(pairs: dict[tuple[int, int], float]) -> dict[int, float]:
    """Agent -> mean RMS distance of its map to every other map of ``pairs``."""
    out: dict[int, list[float]] = {}
    for (i, j), d in pairs.items():
        out.setdefault(i, []).append(d)
        out.setdefault(j, []).append(d)
    return {a: statistics.fmean(v) for a, v in sorted(out.items())}


def say(text: str) -> None:
    """A progress line on stderr (stdout carries only the JSON)."""
    print(f"[{time.strftime('%H:%M:%S')}] {text}", file=sys.stderr, flush=True)


class Timeline:
    """Distance samples and events of the run (t: seconds since the agents were started)."""

    def __init__(self, monitor: Monitor, team: Team, sample_period_s: float):
        self.monitor, self.team, self.sample_period_s = monitor, team, sample_period_s
        self.t0 = time.monotonic()
        self.samples: list[dict[str, Any]] = []  # {"t", "distance", "live", "event", "rounds", "pairs", "to_others"}
        self.events: list[dict[str, Any]] = []  # {"t", "event", "distance"}
        self._pending: list[str] = []  # events that the next sample carries

    def now(self) -> float:
        return round(time.monotonic() - self.t0, 2)

    def mark(self, event: str) -> float:
        """Note ``event`` now (the next sample carries it too); returns its t."""
        t = self.now()
        last = self.samples[-1]["distance"] if self.samples else None
        self.events.append({"t": t, "event": event, "distance": last})
        self._pending.append(event)
        say(f"t={t:.1f}s {event} (distance {_fmt(last)})")
        return t

    def sample(self) -> dict[str, Any]:
        """Fetch the live agents' snapshots and record their consensus distance."""
        live = self.monitor.alive()
        thetas = self.monitor.thetas(live, timeout=2.0) if live else {}
        pairs = pairwise_rms(thetas)
        row = {
            "t": self.now(),
            "distance": consensus_distance(pairs),
            "live": sorted(thetas),
            "event": ", ".join(self._pending) or None,
            "rounds": {str(a): self.monitor.round(a) for a in sorted(thetas)},
            "pairs": {f"{i}-{j}": round(d, 6) for (i, j), d in pairs.items()},
            "to_others": {str(a): round(d, 6) for a, d in distance_to_others(pairs).items()},
        }
        self._pending = []
        self.samples.append(row)
        return row

    def run_until(self, done: Callable[[dict[str, Any]], bool], bound_s: float) -> float | None:
        """Sample every sample period (status messages pumped meanwhile) until ``done(sample)``; the seconds it
        took, or None after ``bound_s``."""
        began = time.monotonic()
        while True:
            fresh = self.samples and not self._pending and self.now() - self.samples[-1]["t"] < 0.3
            row = self.samples[-1] if fresh else self.sample()
            if done(row):
                return round(time.monotonic() - began, 2)
            if time.monotonic() - began > bound_s:
                return None
            deadline = time.monotonic() + self.sample_period_s
            while (left := deadline - time.monotonic()) > 0:
                self.team.check()
                self.monitor.pump(min(left, 0.25))

    def run_for(self, seconds: float) -> None:
        began = time.monotonic()
        self.run_until(lambda _row: time.monotonic() - began >= seconds, seconds + 60)

    def run_process(self, cmd: list[str], log: Path) -> tuple[int, str]:
        """Run ``cmd`` (output into ``log``), sampling meanwhile; (exit status, output). Killed on any way out."""
        with open(log, "wb") as f:
            proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT, env=tool_env())
        try:
            self.run_until(lambda _row: proc.poll() is not None, 120)
            code = proc.wait(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        return code, log.read_text(errors="replace")


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.3g}"


def first_after(tl: Timeline, t0: float, done: Callable[[dict[str, Any]], bool]) -> float | None:
    """Seconds from ``t0`` to the first sample at or after it for which ``done(sample)``; None if none is."""
    return next((round(s["t"] - t0, 1) for s in tl.samples if s["t"] >= t0 and done(s)), None)


def tool_env() -> dict[str, str]:
    """The environment of udon-link: this repository on PYTHONPATH, wide lines (its edge list is parsed)."""
    return {
        **os.environ,
        "COLUMNS": "200",
        "PYTHONPATH": os.pathsep.join(
            filter(None, (str(Path(__file__).resolve().parents[1]), os.environ.get("PYTHONPATH")))
        ),
    }
