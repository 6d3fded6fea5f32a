"""One ``udon-collect`` invocation: its config (options over agents.toml's ``[collect]``) and the run.

The maps come from the agents' checkpoints on disk or, live, from a read-only observer of the team over Zenoh
(``sources``); each collection is meshed, scored and written by ``collector.Collector``, once or every
``watch_s`` seconds, optionally shown on the live viewer page.
"""

from __future__ import annotations

import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import torch

from transport.config import TransportConfig
from udon_common.conf import parse_dataclass
from udon_mesh.agent.config import TeamConfig, load_team_config
from udon_mesh.collect.collector import Collector, CollectResult, TeamView, idle_cores, initial_map
from udon_mesh.collect.sources import CheckpointSource, LiveSource, NoAgentsError, StatusBook
from udon_mesh.collect.viewer import MapViewer, ViewerConfig
from udon_mesh.data.frame import RGBDDataset
from udon_mesh.data.registry import open_dataset
from udon_mesh.data.scene_box import SceneBox
from udon_mesh.errors import ConfigError
from udon_mesh.evaluation.evaluate import EvalConfig
from udon_mesh.evaluation.protocols import PROTOCOLS, check_protocol

HISTORY_FILE = "status.jsonl"
OBSERVER_LISTEN = "tcp/127.0.0.1:0"  # the collector listens on loopback, any free port (override: --listen)
STATUS_WAIT_S = 5.0  # how long a collection waits for a status message of each live agent


@dataclass(frozen=True)
class CollectSection:
    """``[collect]`` of agents.toml: defaults of udon-collect (command-line options win)."""

    out: str | None = None  # output folder (relative to agents.toml); None: runs/<team>/collect
    dataset: str | None = None  # dataset the agents map; None: the checkpoints' dataset, else synthetic-room
    timeout_s: float = 10.0  # seconds to wait for agents and for each snapshot answer
    protocol: str | None = None  # evaluation protocol (docs/evaluation.md); None: EvalConfig's coslam
    mesh_voxel: float | None = None  # marching-cubes voxel in metres; None: the protocol's (coslam 0.02)
    n_samples: int | None = None  # surface samples per mesh for the metrics; None: EvalConfig's 200000

    def __post_init__(self) -> None:
        if not self.timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0 seconds, got {self.timeout_s}")
        if self.protocol is not None and self.protocol not in PROTOCOLS:
            raise ValueError(f"unknown protocol {self.protocol!r}; use one of: {', '.join(PROTOCOLS)}")
        if self.mesh_voxel is not None and not self.mesh_voxel > 0:
            raise ValueError(f"mesh_voxel must be > 0 metres, got {self.mesh_voxel}")
        if self.n_samples is not None and self.n_samples < 1:
            raise ValueError(f"n_samples must be >= 1, got {self.n_samples}")


def load_collect_section(path: str | Path | None) -> CollectSection:
    """The ``[collect]`` table of the agents.toml at ``path`` (defaults when None or absent); ``out`` is made
    relative to the file's folder."""
    if path is None:
        return CollectSection()
    try:
        doc = tomllib.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise ConfigError(f"cannot read {path} ({err})") from None
    section = parse_dataclass(CollectSection, doc.get("collect", {}), where="collect", file=path)
    if section.out is not None and not Path(section.out).expanduser().is_absolute():
        section = replace(section, out=str(Path(path).parent / Path(section.out).expanduser()))
    return section


@dataclass(frozen=True)
class CollectConfig:
    """One udon-collect invocation, built by the CLI. None: the ``[collect]`` value of the team's agents.toml,
    else the default."""

    team: TeamConfig  # the team's agents.toml, parsed (built-in defaults when none was given)
    dataset: str | None = None  # dataset the agents map; else [collect], the agents' own word, synthetic-room
    out: Path | None = None  # output folder; else [collect] out, else runs/<team>/collect
    checkpoints: Path | None = None  # read agent_<id>.ckpt files from this folder instead of collecting live
    listen: tuple[str, ...] = ()  # the observer's listen endpoints; () = tcp/127.0.0.1:0
    connect: tuple[str, ...] = ()  # endpoints of running agents; () = transport.connect + [[agents]] listen
    watch_s: float | None = None  # refresh every this many seconds until interrupted; None: collect once
    timeout_s: float | None = None  # seconds to wait for agents to appear and to answer a snapshot query
    protocol: str | None = None  # evaluation protocol; else [collect] protocol, else EvalConfig's coslam
    mesh_voxel: float | None = None  # marching-cubes voxel, metres (default: the protocol's)
    n_samples: int | None = None  # surface samples per mesh for the metrics (EvalConfig: 200000)
    report: bool = True  # write report.md and its pictures
    viewer: ViewerConfig | None = None  # serve the live viewer page (collection.viewer); None: no page

    def __post_init__(self) -> None:
        if self.watch_s is not None and not self.watch_s > 0:
            raise ConfigError(f"--watch must be a positive number of seconds, got {self.watch_s}")
        if self.protocol is not None:
            check_protocol(self.protocol)
        if self.timeout_s is not None and not self.timeout_s > 0:
            raise ConfigError(f"--timeout must be a positive number of seconds, got {self.timeout_s}")
        if self.mesh_voxel is not None and not self.mesh_voxel > 0:
            raise ConfigError(f"--mesh-voxel must be a positive number of metres, got {self.mesh_voxel}")
        if self.n_samples is not None and self.n_samples < 1:
            raise ConfigError(f"--samples must be >= 1, got {self.n_samples}")


@dataclass(frozen=True)
class _Resolved:
    """A CollectConfig with the [collect] section and the defaults applied."""

    team: TeamConfig
    dataset: str | None
    out: Path
    timeout_s: float
    eval: EvalConfig


def _resolve(cfg: CollectConfig, team: TeamConfig) -> _Resolved:
    section = load_collect_section(team.file)
    base = EvalConfig()
    out = cfg.out or (Path(section.out) if section.out else Path("runs") / team.name / "collect")
    return _Resolved(
        team,
        cfg.dataset or section.dataset,
        Path(out),
        cfg.timeout_s or section.timeout_s,
        replace(
            base,
            protocol=cfg.protocol or section.protocol or base.protocol,
            mesh_voxel=cfg.mesh_voxel or section.mesh_voxel or base.mesh_voxel,
            n_samples=cfg.n_samples or section.n_samples or base.n_samples,
        ),
    )


def observer_transport(team: TeamConfig) -> TransportConfig:
    """The collector's transport: the team's, listening on a free loopback port (never on an agent's port) and
    connecting to transport.connect plus every endpoint the [[agents]] tables listen on."""
    t = team.transport
    listed = [e for a in team.agents for e in a.listen if not e.endswith(":0") and e not in t.connect]
    return t.with_endpoints(listen=[OBSERVER_LISTEN], connect=[*t.connect, *dict.fromkeys(listed)])


def run(
    cfg: CollectConfig,
    on_result: Callable[[CollectResult], None] | None = None,
    say: Callable[[str], None] | None = None,
) -> CollectResult:
    """Collect once (or every ``watch_s`` seconds until KeyboardInterrupt); returns the last result.

    ``on_result`` is called with every result as it is written; ``say`` with one-line progress messages.
    """
    say = say or (lambda _msg: None)
    torch.set_num_threads(idle_cores())
    collect = _run_checkpoints if cfg.checkpoints is not None else _run_live
    if cfg.viewer is None:
        return collect(cfg, on_result, say)
    with MapViewer(cfg.viewer, title="udon-collect") as viewer:
        say(f"viewer at {viewer.url}")

        def show(result: CollectResult) -> None:
            viewer.show(result)
            if on_result:
                on_result(result)

        return collect(replace(cfg, watch_s=cfg.watch_s or cfg.viewer.refresh_s), show, say)


def _dataset(name: str, team: TeamConfig) -> RGBDDataset:
    """The dataset ``name`` as the agents open it (a [datasets.NAME] of their agents.toml, synthetic-room, a path)."""
    if name.startswith("live:"):  # what an agent on a live stream names as its dataset (docs/live.md)
        return SceneBox(name, team.live_bounds())  # meshes only; --dataset with the scene they saw scores them
    return open_dataset(name, config_path=None if team.file is None else Path(team.file))


def _run_checkpoints(cfg: CollectConfig, on_result, say) -> CollectResult:
    team = cfg.team
    source = CheckpointSource(cfg.checkpoints, team=None if team.file is None else team.name)
    maps = source.fetch()
    first = source.headers[maps[0].agent_id]
    view = None
    if team.file is None:  # no agents.toml given: the one the checkpoints were written with, else their headers
        written_with = first.config.get("file")
        if written_with and Path(written_with).is_file():
            team = load_team_config(written_with)
        else:
            view = TeamView.from_checkpoint(first)
    r = _resolve(cfg, team)
    collector = Collector(
        view or TeamView.from_team_config(team),
        _dataset(r.dataset or first.dataset, team),
        r.out,
        r.eval,
        report=cfg.report,
    )
    while True:
        result = collector.write(maps, source=f"checkpoints in {cfg.checkpoints}", notes=source.notes, progress=say)
        if on_result:
            on_result(result)
        if cfg.watch_s is None:
            return result
        _sleep_until(time.monotonic() + cfg.watch_s)
        maps = source.fetch()


def _run_live(cfg: CollectConfig, on_result, say) -> CollectResult:
    r = _resolve(cfg, cfg.team)
    view = TeamView.from_team_config(r.team)
    transport = observer_transport(r.team)
    if cfg.listen or cfg.connect:
        transport = transport.with_endpoints(listen=cfg.listen or None, connect=cfg.connect or None)
    book = StatusBook(r.out / HISTORY_FILE, r.team.name)
    with LiveSource(transport, view.codec, transport.team_key(), book=book) as live:
        say("waiting for agents")
        agents = live.wait_for_agents(r.timeout_s, expected=set(range(view.n_agents)))
        live.wait_for_status(min(r.timeout_s, STATUS_WAIT_S))  # progress and edges (about one a second each)
        name = r.dataset or book.common_value("dataset") or "synthetic-room"
        collector = Collector(view, _dataset(name, r.team), r.out, r.eval, report=cfg.report)
        live.initial = initial_map(view, collector.dataset)
        while True:
            say(f"fetching the snapshots of agents {', '.join(map(str, sorted(agents)))}")
            maps = live.fetch(r.timeout_s)
            if not maps:
                raise NoAgentsError(
                    f"agents {sorted(agents)} are alive but none answered the snapshot query within "
                    f"{r.timeout_s:g} s ({'; '.join(live.notes)}); an agent serves its snapshot "
                    "after its first round: retry in a moment or raise --timeout"
                )
            result = collector.write(
                maps,
                source="live",
                edges=book.edges(),
                losses=book.losses(),
                notes=live.notes + book.link_notes(),
                progress=say,
            )
            if on_result:
                on_result(result)
            if cfg.watch_s is None:
                return result
            deadline = time.monotonic() + cfg.watch_s
            while (left := deadline - time.monotonic()) > 0:
                live.pump(min(left, 1.0))
            agents = live.agents()


def _sleep_until(deadline: float) -> None:
    while (left := deadline - time.monotonic()) > 0:
        time.sleep(min(left, 1.0))
