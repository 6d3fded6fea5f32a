"""``udon demo``: a whole team on one machine. N udon-agent processes on loopback, a live collector, a report.

What a run does, in order:

1. picks a run-unique team name (``demo-<date>-<time>-<random>``) and free loopback ports, and writes the run's
   own ``agents.toml`` and ``team.key`` into the output folder (default ``runs/demo/<team>``), so two runs never
   share ports, Zenoh keys, checkpoints or files;
2. starts one ``udon-agent`` process per robot (its own process group and session, 1 torch thread, output in
   ``logs/agent_<id>.log``), each listening on its port and connecting to the others;
3. observes them read-only (``udon_mesh.collect.sources.LiveSource``): waits for their liveliness, then shows a
   live progress line (elapsed time, each agent's round and frames from its status messages) for ``duration_s``;
4. fetches every agent's snapshot, stops the agents (SIGTERM, which makes each write its final checkpoint; SIGKILL
   to the process group after a grace period), and scores the maps and their fusion (``udon_mesh.collect``):
   meshes, metrics.json and report.md in the output folder.

Ctrl-C, SIGTERM or SIGHUP of the demo, or any agent that exits on its own, stops every agent the same way; no
process is left behind (each agent also gets SIGTERM from the kernel if the demo itself dies, via
PR_SET_PDEATHSIG on Linux). :class:`DemoResult.exit_code` says what happened (``EXIT_*``).
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import os
import secrets
import signal
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from udon_mesh.agent.config import SILENT_METHODS, TeamConfig, load_team_config
from udon_mesh.agent.team_file import write_team_file
from udon_mesh.collect.collector import Collector, CollectResult, TeamView, idle_cores, initial_map
from udon_mesh.collect.job import HISTORY_FILE, load_collect_section, observer_transport
from udon_mesh.collect.sources import AgentMap, CheckpointSource, LiveSource, NoAgentsError, StatusBook
from udon_mesh.collect.viewer import MapViewer, ViewerConfig
from udon_mesh.consensus.factory import METHODS
from udon_mesh.data.frame import RGBDDataset
from udon_mesh.data.registry import open_dataset
from udon_mesh.data.splits import agent_frames
from udon_mesh.errors import ConfigError
from udon_mesh.evaluation.evaluate import EvalConfig
from udon_mesh.kernels import prepare_cpu_kernels
from udon_mesh.processes import AgentFailed, Team, endpoints, free_ports, handling_signals

EXIT_OK = 0  # the run finished and the report is written
EXIT_FAILED = 1  # an agent failed to start, crashed or exited early, or the collection failed
EXIT_INTERRUPTED = 130  # Ctrl-C (128 + SIGINT)
EXIT_TERMINATED = 143  # SIGTERM or SIGHUP of the demo (128 + SIGTERM)
DATASET = "demo-room"  # the [datasets.*] name the run's agents.toml gives the synthetic room
MAX_AGENTS = 16  # processes on one machine; beyond this a laptop only thrashes
VIEWER_FETCH_S = 1.0  # per snapshot query of a viewer refresh (an agent still starting is skipped, not awaited)


@dataclass(frozen=True)
class Profile:
    """Scene, map and scoring sizes of a demo run (the [datasets], [map], [consensus] and [collect] of its agents.toml)."""

    n_frames: int  # frames of the synthetic room's camera path (split evenly among the agents)
    width: int  # image size in pixels
    height: int
    log2_table_size: int  # hash-grid table size per level (Co-SLAM: 16)
    rays_per_step: int  # rays per primal step (Co-SLAM: 2048)
    primal_steps: int  # B of Algorithm 1 (UDON: 10)
    mesh_voxel: float  # marching-cubes voxel of the meshes, metres
    n_samples: int  # surface samples per mesh for the metrics (NICE-SLAM: 200000)
    duration_s: float  # default mapping time once every agent is up
    checkpoint_every: int  # rounds between checkpoints
    # evaluation protocol of the final collection: fast, labelled in the tables, so scoring stays within the
    # demo's minutes (coslam costs about 10x more per map on the synthetic room, docs/evaluation.md)
    protocol: str = "fast"


PROFILES = {
    # 3 agents x 1 torch thread, one new frame per round (10 steps of 2048 rays, 0.16 s each on a free core).
    # Measured on 2 cores shared with other jobs (load 12-15): 6-7 s per round, 35-39 of each agent's 50 frames
    # in 240 s, fused map 1.8 cm artifacts / 94 % completion, 5 min in all (start 11 s, scoring 46 s)
    "default": Profile(
        n_frames=150,
        width=160,
        height=120,
        log2_table_size=16,
        rays_per_step=2048,
        primal_steps=10,
        mesh_voxel=0.04,
        n_samples=200_000,
        duration_s=240.0,
        checkpoint_every=25,
    ),
    # seconds-long smoke runs (tests, CI): a tiny room and map
    "quick": Profile(
        n_frames=30,
        width=64,
        height=48,
        log2_table_size=12,
        rays_per_step=256,
        primal_steps=3,
        mesh_voxel=0.1,
        n_samples=20_000,
        duration_s=20.0,
        checkpoint_every=10,
    ),
}


@dataclass(frozen=True)
class DemoConfig:
    """One ``udon demo`` run."""

    n_agents: int = 3  # agent processes (UDON Table I: 3 robots)
    success_rate: float = 0.05  # per-message delivery probability of every directed edge
    method: str = "udon"  # consensus method, one of udon_mesh.consensus.factory.METHODS
    profile: str = "default"  # a key of PROFILES
    duration_s: float | None = None  # mapping time once all agents are up; None: the profile's
    out: Path | None = None  # output folder; None: runs/demo/<team>
    seed: int = 0  # team seed (initial map, ray sampling, link draws)
    threads: int = 1  # torch threads per agent process
    startup_timeout_s: float = 180.0  # seconds for every agent to come up (a first run on a machine compiles kernels)
    grace_s: float = 15.0  # after SIGTERM, before SIGKILL (an agent writes its final checkpoint meanwhile)
    snapshot_timeout_s: float = 10.0  # per snapshot query at the end
    viewer: ViewerConfig | None = None  # serve the live viewer page while the agents map; None: no page

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ConfigError(f"unknown method {self.method!r}; choose one of: {', '.join(METHODS)}")
        if not 1 <= self.n_agents <= MAX_AGENTS:
            raise ConfigError(f"--agents must be between 1 and {MAX_AGENTS}, got {self.n_agents}")
        if self.method not in SILENT_METHODS and self.n_agents < 2:
            raise ConfigError(f"method {self.method!r} needs at least 2 agents; use --agents 2 or --method none")
        if not 0.0 <= self.success_rate <= 1.0:
            raise ConfigError(f"--success-rate must be a probability in [0, 1] (0.05 = 5%), got {self.success_rate}")
        if self.profile not in PROFILES:
            raise ConfigError(f"unknown profile {self.profile!r}; choose one of: {', '.join(PROFILES)}")
        if self.duration_s is not None and not self.duration_s > 0:
            raise ConfigError(f"--duration must be a positive number of seconds, got {self.duration_s}")
        if self.threads < 1:
            raise ConfigError(f"--threads must be >= 1, got {self.threads}")

    @property
    def settings(self) -> Profile:
        return PROFILES[self.profile]

    @property
    def mapping_s(self) -> float:
        return self.duration_s if self.duration_s is not None else self.settings.duration_s


@dataclass(frozen=True)
class DemoResult:
    """How a run ended and where its results are."""

    exit_code: int  # one of the EXIT_* codes
    reason: str  # one line: what happened
    out: Path  # the run's folder
    team: str
    elapsed_s: float  # wall time of the whole run
    progress: dict[int, tuple[int, int]] = field(default_factory=dict)  # agent -> (round, frames) last reported
    collected: CollectResult | None = None  # None unless the run got to the report
    timings: dict[str, float] = field(default_factory=dict)  # seconds: startup_s, mapping_s, fetch_s, collect_s


class Interrupted(Exception):
    """The demo received SIGINT, SIGTERM or SIGHUP."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


# -- the run's files ---------------------------------------------------------------------------------------------
def run_name() -> str:
    """A team name no earlier or concurrent run uses: date, time and 24 random bits."""
    return f"demo-{dt.datetime.now():%Y%m%d-%H%M%S}-{secrets.token_hex(3)}"


def team_sections(cfg: DemoConfig, team: str) -> dict:
    """The run's agents.toml tables: the team, the profile's map and scene, the links, what udon-collect reads."""
    p = cfg.settings
    return {
        "team": {"name": team, "n_agents": cfg.n_agents, "method": cfg.method, "seed": cfg.seed},
        "map": {"mapper": {"rays_per_step": p.rays_per_step}, "grid": {"log2_table_size": p.log2_table_size}},
        "consensus": {"primal_steps": p.primal_steps},
        "checkpoint": {"dir": "checkpoints", "every_rounds": p.checkpoint_every},
        "daemon": {"threads": cfg.threads},
        "links": {"default": {"success": cfg.success_rate}},
        "datasets": {DATASET: {"kind": "synthetic-room", "n_frames": p.n_frames, "width": p.width, "height": p.height}},
        "collect": {
            "dataset": DATASET,
            "out": ".",
            "protocol": p.protocol,
            "mesh_voxel": p.mesh_voxel,
            "n_samples": p.n_samples,
        },
    }


def write_run_files(cfg: DemoConfig, out: Path, team: str, listen: list[str]) -> Path:
    """agents.toml and team.key (a fresh random key, mode 0600) in ``out``; returns the agents.toml path."""
    header = (
        f"Written by `udon demo` for run {team} ({dt.datetime.now():%Y-%m-%d %H:%M:%S}). To look at the run "
        "again:\n  udon-collect --config THIS_FILE --from-checkpoints checkpoints"
    )
    return Path(write_team_file(out, team_sections(cfg, team), listen=listen, header=header).file)


def _raise_interrupted(signum: int, _frame) -> None:
    raise Interrupted(signum)


# -- progress ----------------------------------------------------------------------------------------------------
class ProgressLine:
    """One status line on stderr, redrawn in place on a terminal, printed every ``period_s`` otherwise."""

    def __init__(self, stream=None, period_s: float = 10.0):
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.period_s = period_s
        self._last = -float("inf")
        self._drawn = False

    def show(self, text: str, *, force: bool = False) -> None:
        now = time.monotonic()
        if self.tty:
            self.stream.write("\r\x1b[2K" + text)
            self._drawn = True
        elif force or now - self._last >= self.period_s:
            self.stream.write(text + "\n")
            self._last = now
        self.stream.flush()

    def say(self, text: str) -> None:
        """A message on its own line (the progress line is redrawn after it)."""
        self.done()
        self.stream.write(text + "\n")
        self.stream.flush()

    def done(self) -> None:
        if self._drawn:
            self.stream.write("\n")
            self._drawn = False


def progress_text(elapsed_s: float, total_s: float, book: StatusBook, shares: dict[int, int], alive: set[int]) -> str:
    parts = [f"demo {_clock(elapsed_s)} / {_clock(total_s)}"]
    progress = book.progress()
    for agent, share in sorted(shares.items()):
        if agent in progress:
            rnd, frames = progress[agent]
            parts.append(f"agent {agent}: round {rnd}, frames {frames}/{share}")
        else:
            parts.append(f"agent {agent}: {'starting' if agent in alive else 'not up'}")
    return " | ".join(parts)


def _clock(seconds: float) -> str:
    s = int(max(0.0, seconds))
    return f"{s // 60}:{s % 60:02d}"


# -- the run -----------------------------------------------------------------------------------------------------
def run_demo(cfg: DemoConfig, *, progress: ProgressLine | None = None) -> DemoResult:
    """Run the demo (see the module docstring); never leaves a process behind, whatever happens. With
    ``cfg.viewer`` a live viewer page shows the maps while the agents map, then the report's, until Ctrl-C."""
    if cfg.viewer is None:
        return _run_demo(cfg, progress, None)
    line = progress or ProgressLine()
    with MapViewer(cfg.viewer, title="udon demo") as viewer:
        line.say(f"udon demo: viewer at {viewer.url}")
        res = _run_demo(cfg, line, viewer)
        if res.collected is not None:
            viewer.show(res.collected)
        if res.exit_code == EXIT_OK:
            line.say(f"udon demo: the viewer stays open at {viewer.url}; Ctrl-C closes it")
            with contextlib.suppress(KeyboardInterrupt):
                while True:
                    time.sleep(1.0)
        return res


def _run_demo(cfg: DemoConfig, progress: ProgressLine | None, viewer: MapViewer | None) -> DemoResult:
    line = progress or ProgressLine()
    began = time.monotonic()
    team_name = run_name()
    out = Path(cfg.out) if cfg.out is not None else Path("runs") / "demo" / team_name
    ports = free_ports(cfg.n_agents)
    config = write_run_files(cfg, out, team_name, endpoints(ports)).resolve()
    team_cfg = load_team_config(config)  # the file we wrote must parse (a bug here is ours, not the user's)
    _prepare_kernel(line)
    team = Team(config, cfg.n_agents, out / "logs", cfg.threads, dataset=DATASET)
    book = StatusBook(out / HISTORY_FILE, team_name)
    timings: dict[str, float] = {}

    def result(code: int, reason: str, collected: CollectResult | None = None) -> DemoResult:
        res = DemoResult(
            code,
            reason,
            out,
            team_name,
            round(time.monotonic() - began, 1),
            book.progress(),
            collected,
            {k: round(v, 1) for k, v in timings.items()},
        )
        _write_summary(out, cfg, res, team.pids())
        return res

    # Ctrl-C must stop the demo even when SIGINT was ignored in the parent (e.g. a shell's background job):
    # Python leaves an inherited SIG_IGN in place, so install the KeyboardInterrupt handler explicitly.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    with handling_signals((signal.SIGTERM, signal.SIGHUP), _raise_interrupted):  # SIGINT: KeyboardInterrupt
        try:
            try:
                team.start()
                _write_summary(out, cfg, None, team.pids())
                dataset = open_dataset(DATASET, config_path=config)
                maps = _observe(cfg, team_cfg, dataset, team, book, line, timings, viewer)
            finally:
                codes = _stop(team, cfg.grace_s)  # every way out of the block stops the agents first
                line.done()
            line.say(f"udon demo: agents stopped (exit status {', '.join(f'{a}: {c}' for a, c in codes.items())})")
            if team.interrupted is not None:
                raise Interrupted(team.interrupted)
            began_collect = time.monotonic()
            collected = _collect(cfg, team_cfg, config, dataset, maps, book, line)
            timings["collect_s"] = time.monotonic() - began_collect
        except AgentFailed as err:
            return result(EXIT_FAILED, str(err))
        except NoAgentsError as err:
            return result(EXIT_FAILED, f"collection failed: {err}")
        except KeyboardInterrupt:
            return result(EXIT_INTERRUPTED, "interrupted (Ctrl-C); every agent was stopped")
        except Interrupted as sig:
            if sig.signum == signal.SIGINT:
                return result(EXIT_INTERRUPTED, "interrupted (Ctrl-C); every agent was stopped")
            return result(EXIT_TERMINATED, f"terminated ({sig}); every agent was stopped")
    return result(EXIT_OK, f"finished: {cfg.n_agents} agents mapped for {cfg.mapping_s:g} s", collected)


def _stop(team: Team, grace_s: float) -> dict[int, int]:
    """``team.stop``, even when a signal lands in the moment before it defers signals itself."""
    while True:
        try:
            return team.stop(grace_s)
        except (KeyboardInterrupt, Interrupted) as err:
            team.interrupted = err.signum if isinstance(err, Interrupted) else signal.SIGINT


def _prepare_kernel(line: ProgressLine) -> None:
    """Build the map's CPU kernels once here, so that N agents do not all compile them on a fresh machine."""
    line.say("udon demo: loading the map's CPU kernels (compiled once per machine, ~1 min the first time)")
    began = time.monotonic()
    for reason in prepare_cpu_kernels():
        line.say(f"udon demo: {reason}; the agents use the slower pure-PyTorch or numpy path there")
    if time.monotonic() - began > 5:
        line.say(f"udon demo: kernels built in {time.monotonic() - began:.0f} s")


def _observe(
    cfg: DemoConfig,
    team_cfg: TeamConfig,
    dataset: RGBDDataset,
    team: Team,
    book: StatusBook,
    line: ProgressLine,
    timings: dict[str, float],
    viewer: MapViewer | None,
) -> list[AgentMap]:
    """Wait for the agents, show progress for the mapping time (and the maps in ``viewer`` every refresh_s),
    fetch their snapshots; AgentFailed on an exit.

    ``timings`` gets "startup_s" (spawn to every agent alive), "mapping_s" and "fetch_s"."""
    n = cfg.n_agents
    shares = {i: len(agent_frames(cfg.settings.n_frames, n, i, team_cfg.team.split)) for i in range(n)}
    transport = observer_transport(team_cfg)
    view = TeamView.from_team_config(team_cfg)
    with LiveSource(transport, view.codec, transport.team_key(), book=book) as live:
        line.say(
            f"udon demo: team {team_cfg.name}, {n} agents ({cfg.method}, {100 * cfg.success_rate:g}% success), "
            f"logs in {team.logs}"
        )
        start = time.monotonic()
        while live.agents() != set(range(n)):  # 1. every agent up (liveliness)
            team.check()
            if time.monotonic() - start > cfg.startup_timeout_s:
                missing = sorted(set(range(n)) - live.agents())
                raise AgentFailed(
                    f"agent(s) {missing} did not come up within {cfg.startup_timeout_s:g} s; see {team.logs}"
                )
            live.pump(0.5)
            line.show(f"demo starting {_clock(time.monotonic() - start)} | {len(live.agents())}/{n} agents up")
        timings["startup_s"] = time.monotonic() - start
        line.say(f"udon demo: all {n} agents up after {timings['startup_s']:.1f} s; mapping for {cfg.mapping_s:g} s")
        start = shown = time.monotonic()
        live.initial = initial_map(view, dataset)
        collector = (
            None
            if viewer is None
            else Collector(view, dataset, team.logs.parent / "live", _eval_config(team_cfg.file), report=False)
        )
        while (elapsed := time.monotonic() - start) < cfg.mapping_s:  # 2. map, showing progress
            team.check()
            live.pump(min(1.0, max(0.0, cfg.mapping_s - elapsed)))
            line.show(progress_text(elapsed, cfg.mapping_s, book, shares, live.agents()))
            if viewer is not None and time.monotonic() - shown >= cfg.viewer.refresh_s:
                shown = time.monotonic()
                if snapshots := live.fetch(VIEWER_FETCH_S):  # none until the agents' first rounds
                    viewer.show(collector.write(snapshots, source="live", edges=book.edges(), notes=book.link_notes()))
        team.check()
        line.show(progress_text(cfg.mapping_s, cfg.mapping_s, book, shares, live.agents()), force=True)
        timings["mapping_s"] = time.monotonic() - start
        line.say("udon demo: fetching the agents' snapshots")  # 3. their maps, while they still run
        start = time.monotonic()
        maps = live.fetch(cfg.snapshot_timeout_s, agents=set(range(n)))
        timings["fetch_s"] = time.monotonic() - start
        for note in live.notes:
            line.say(f"udon demo: {note}")
        return maps


def _collect(
    cfg: DemoConfig,
    team_cfg: TeamConfig,
    config: Path,
    dataset: RGBDDataset,
    maps: list[AgentMap],
    book: StatusBook,
    line: ProgressLine,
) -> CollectResult:
    """Score the fetched maps (an agent without a live snapshot is read from its final checkpoint)."""
    torch.set_num_threads(idle_cores())  # the agents are gone: use the cores nobody else uses
    have = {m.agent_id for m in maps}
    notes = []
    if len(have) < cfg.n_agents:
        source = CheckpointSource(team_cfg.checkpoint_dir(), team=team_cfg.name)
        try:
            extra = [m for m in source.fetch() if m.agent_id not in have]
        except NoAgentsError:
            extra = []
        maps = maps + extra
        notes += [f"agent {m.agent_id}: no live snapshot at the end; using its final checkpoint" for m in extra]
    if not maps:
        raise NoAgentsError("no agent served a snapshot or wrote a checkpoint; see the agents' logs")
    collector = Collector(TeamView.from_team_config(team_cfg), dataset, config.parent, _eval_config(config))
    line.say("udon demo: scoring the maps and writing the report")
    title = (
        f"udon demo: {cfg.n_agents} agents, {cfg.method}, {100 * cfg.success_rate:g}% success, "
        f"{cfg.mapping_s:g} s (team {team_cfg.name})"
    )
    return collector.write(
        maps,
        source="live",
        edges=book.edges(),
        losses=book.losses(),
        notes=notes + book.link_notes(),
        title=title,
        progress=lambda msg: line.say(f"udon demo: {msg}"),
    )


def _eval_config(config: Path) -> EvalConfig:
    """Meshing and scoring sizes of the run's [collect] table."""
    section = load_collect_section(config)
    return EvalConfig(
        protocol=section.protocol or EvalConfig.protocol,
        mesh_voxel=section.mesh_voxel,
        n_samples=section.n_samples or EvalConfig.n_samples,
    )


def _write_summary(out: Path, cfg: DemoConfig, res: DemoResult | None, pids: dict[int, int]) -> None:
    """``demo.json``: the run's config, process ids and (at the end) how it ended."""
    summary = {
        "config": {**asdict(cfg), "out": str(cfg.out) if cfg.out else None},
        "pid": os.getpid(),
        "agents": {str(a): p for a, p in pids.items()},
    }
    if res is not None:
        summary.update(
            exit_code=res.exit_code,
            reason=res.reason,
            team=res.team,
            elapsed_s=res.elapsed_s,
            progress={str(a): {"round": r, "frames": f} for a, (r, f) in res.progress.items()},
            timings=res.timings,
            report=str(res.collected.report_path) if res.collected and res.collected.report_path else None,
        )
    tmp = out / ".demo.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2) + "\n")
    os.replace(tmp, out / "demo.json")
