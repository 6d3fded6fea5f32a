"""The team configuration: the whole agents.toml parsed into typed dataclasses, and one daemon's run config.

Sections (full schema with every key, default and source: docs/agents-toml.md)::

    [team]        name, n_agents, method, seed, split        -> TeamSection
    [map.*]       grid, decoder, render, loss, mapper         -> udon_mesh.config.MapConfig (the same on every robot)
    [consensus]   rho, primal_steps (B), silent_edges, ...    -> udon_mesh.consensus.config.ConsensusConfig
    [codec]       quantize, zstd_level, limits, history       -> transport.codec.CodecConfig
    [checkpoint]  dir, every_rounds                           -> CheckpointSection
    [daemon]      threads, pacing, status/log periods, ...    -> DaemonSection
    [[agents]]    id, listen, connect, device, frame_rate     -> AgentEntry (one per robot, all optional)
    [datasets.*]  udon_mesh.data.registry.DatasetEntry
    [bounds]      udon_mesh.exchange.bounds.BoundsConfig (plausibility of received maps)
    [live]        keys, frames, bounds of a live stream       -> udon_mesh.data.live.LiveConfig (--source live)
    [transport]   transport.config.TransportConfig
    [links]       transport.link.LinkTable (initial link policy)

Unknown sections and keys and wrong types are :class:`ConfigError` naming the key and the file. Relative paths
written in agents.toml are relative to its folder; paths given on the command line to the current folder. The
reference (docs/agents-toml.md) is generated from these dataclasses: ``udon_mesh.agent.reference``.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from transport import keys
from transport.codec import CodecConfig
from transport.config import TransportConfig, load_link_table, transport_config_from_dict
from transport.link import LinkTable
from transport.messages import MapMessage
from udon_common.conf import parse_dataclass
from udon_mesh.agent.checkpoint import checkpoint_path
from udon_mesh.config import MapConfig
from udon_mesh.consensus.config import ConsensusConfig
from udon_mesh.consensus.factory import METHODS
from udon_mesh.data.frame import SceneBounds
from udon_mesh.data.live import LiveConfig, namespace_of
from udon_mesh.data.registry import DatasetEntry, load_dataset_entries
from udon_mesh.data.splits import SplitConfig
from udon_mesh.errors import ConfigError
from udon_mesh.exchange.bounds import BoundsConfig
from udon_mesh.exchange.initial import initial_map as team_initial_map

# sections read by other tools from the same file; parsed there, skipped here
FOREIGN_SECTIONS = ("collect",)
SILENT_METHODS = ("none", "centralized")  # methods whose agents never exchange maps
_DEVICE = re.compile(r"^(cpu|cuda(:[0-9]+)?)$")


@dataclass(frozen=True)
class TeamSection:
    """Who the team is and which algorithm it runs (the same on every robot)."""

    name: str | None = None  # team name in every Zenoh key; unset: transport.team (default "udon")
    n_agents: int = 3  # robots in the team, ids 0..n_agents-1 (UDON Table I: 3 agents)
    method: str = "udon"  # consensus method: udon, ramen, cadmm, macim, none or centralized
    seed: int = 0  # team seed: the common initial map Theta_initial (grid_seed) and ray sampling
    split: SplitConfig = field(default_factory=SplitConfig)  # how the trajectory is divided among the robots

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; choose one of: {', '.join(METHODS)}")
        if not 1 <= self.n_agents <= keys.MAX_AGENT_ID + 1:
            raise ValueError(f"n_agents must be at least 1, got {self.n_agents}")
        if self.name is not None:
            _value_error(keys.check_team, self.name)


@dataclass(frozen=True)
class CheckpointSection:
    """Where and how often each agent writes ``agent_<id>.ckpt`` (udon_mesh/agent/checkpoint.py)."""

    dir: str | None = None  # folder (relative to agents.toml); unset: runs/<team>/checkpoints in the current folder
    every_rounds: int = 25  # K: write every K rounds (and on SIGINT/SIGTERM); 0: only on exit

    def __post_init__(self) -> None:
        if self.every_rounds < 0:
            raise ValueError(f"every_rounds must be >= 0 (0: only on exit), got {self.every_rounds}")


@dataclass(frozen=True)
class DaemonSection:
    """How an udon-agent process paces itself and reports."""

    threads: int = 2  # torch CPU threads (as udon map / udon sim)
    round_period_s: float = 0.0  # minimum seconds per round (0: rounds back to back, as fast as it maps)
    status_period_s: float = 1.0  # seconds between status messages on udon/<team>/status/<id>
    log_period_s: float = 1.0  # at most one round line per this many seconds (every round when rounds are slower)
    snapshot_every_rounds: int = 5  # re-encode the snapshot served on udon/<team>/snapshot/<id> every k rounds
    rounds: int | None = None  # stop once the agent has completed this many rounds (unset: run until stopped)
    duration_s: float | None = None  # stop after this many seconds of this process (unset: run until stopped)

    def __post_init__(self) -> None:
        if self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")
        for name in ("round_period_s", "status_period_s", "log_period_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0 seconds, got {getattr(self, name)}")
        if self.snapshot_every_rounds < 1:
            raise ValueError(f"snapshot_every_rounds must be >= 1, got {self.snapshot_every_rounds}")
        if self.rounds is not None and self.rounds < 0:
            raise ValueError(f"rounds must be >= 0, got {self.rounds}")
        if self.duration_s is not None and not self.duration_s > 0:
            raise ValueError(f"duration_s must be > 0 seconds, got {self.duration_s}")


@dataclass(frozen=True)
class AgentEntry:
    """One ``[[agents]]`` table: what differs per robot. A robot without an entry uses the defaults."""

    id: int  # agent id, 0..team.n_agents-1
    listen: tuple[str, ...] = ()  # endpoints it listens on; () = transport.listen
    connect: tuple[str, ...] = ()  # endpoints it connects to; () = transport.connect
    device: str = "cpu"  # "cpu", "cuda" or "cuda:N"
    frame_rate: float | None = None  # camera frames per second; None: one new frame per round (as fast as it maps)
    namespace: str | None = None  # --source live: this robot's key namespace; None: [live].namespace, {id} filled in

    def __post_init__(self) -> None:
        _value_error(keys.check_id, self.id)
        _value_error(check_device, self.device)
        if self.frame_rate is not None and not self.frame_rate > 0:
            raise ValueError(f"frame_rate must be > 0 frames per second (or left out), got {self.frame_rate}")


@dataclass(frozen=True)
class TeamConfig:
    """The whole agents.toml, parsed and checked."""

    team: TeamSection = field(default_factory=TeamSection)
    map: MapConfig = field(default_factory=MapConfig)  # the map and its training (ray seed and device per robot)
    consensus: ConsensusConfig = field(default_factory=ConsensusConfig)
    codec: CodecConfig = field(default_factory=CodecConfig)  # its team is the team name
    bounds: BoundsConfig = field(default_factory=BoundsConfig)  # what a received map may claim (docs/security.md)
    checkpoint: CheckpointSection = field(default_factory=CheckpointSection)
    daemon: DaemonSection = field(default_factory=DaemonSection)
    agents: tuple[AgentEntry, ...] = ()
    datasets: dict[str, DatasetEntry] = field(default_factory=dict)
    live: LiveConfig = field(default_factory=LiveConfig)  # the Zenoh keys of each robot's camera (--source live)
    transport: TransportConfig = field(default_factory=TransportConfig)  # its team is the team name
    links: LinkTable = field(default_factory=LinkTable)
    file: str | None = None  # the agents.toml it came from (None: built-in defaults)

    @property
    def name(self) -> str:
        """The team name (team.name, else transport.team)."""
        return self.transport.team

    def entry(self, agent_id: int) -> AgentEntry:
        """Agent ``agent_id``'s ``[[agents]]`` entry (defaults when it has none); ConfigError when out of range."""
        check_agent_id(agent_id, self)
        return next((a for a in self.agents if a.id == agent_id), AgentEntry(id=agent_id))

    def namespace(self, agent_id: int) -> str:
        """Agent ``agent_id``'s live-stream key namespace ([[agents]] namespace, else [live].namespace)."""
        return namespace_of(self.live, agent_id, self.entry(agent_id).namespace)

    def live_bounds(self) -> SceneBounds:
        """[live] bounds; ConfigError when absent (a live agent knows no trajectory to derive them from)."""
        bounds = self.live.scene_bounds()
        if bounds is None:
            raise ConfigError(
                f"{self.file or 'agents.toml'}: --source live needs `bounds = [[x_lo, y_lo, z_lo], "
                "[x_hi, y_hi, z_hi]]` (metres) in [live]: no trajectory is known in advance to derive "
                "them from; every agent of the team must use the same box"
            )
        return bounds

    def map_config(self, agent_id: int, device: str = "cpu") -> MapConfig:
        """Agent ``agent_id``'s MapConfig: [map] with the ray seed team.seed * 1000 + id (as the simulator) and
        ``device``."""
        return replace(self.map, mapper=replace(self.map.mapper, seed=self.team.seed * 1000 + agent_id, device=device))

    def consensus_config(self) -> ConsensusConfig:
        return self.consensus

    def initial_map(self, bounds: SceneBounds) -> MapMessage:
        """Theta_initial (version 0, counters 0): every agent of the team starts from it (Algorithm 1), and every
        reader of its map messages and snapshots (MapReceiver) needs it; drawn from the team seed and the grid."""
        return team_initial_map(self.map.grid, bounds, self.team.seed)

    def checkpoint_dir(self) -> Path:
        """[checkpoint].dir (relative to agents.toml), else runs/<team>/checkpoints in the current folder."""
        if self.checkpoint.dir is None:
            return Path("runs") / self.name / "checkpoints"
        return _relative_to_file(self.checkpoint.dir, self.file)

    def describe(self, agent_id: int, device: str = "cpu") -> dict[str, Any]:
        """Plain dict of what defines agent ``agent_id``'s map and team (stored in checkpoints and reports)."""
        return {
            "team": {**asdict(self.team), "name": self.name},
            "map": asdict(self.map_config(agent_id, device)),
            "consensus": asdict(self.consensus_config()),
            "codec": asdict(self.codec),
            "file": self.file,
        }


@dataclass(frozen=True)
class DaemonConfig:
    """Everything one udon-agent process runs with: the team config plus this robot's choices."""

    team: TeamConfig
    agent_id: int
    dataset: str  # a [datasets.NAME] of agents.toml, the built-in synthetic-room, or a folder (source "dataset")
    transport: TransportConfig  # team name and this robot's endpoints applied
    source: str = "dataset"  # "dataset": its share of `dataset`; "live": frames as they arrive on the [live] keys
    device: str = "cpu"
    frame_rate: float | None = None  # frames per second; None: one frame per round
    checkpoint_path: Path = Path("agent.ckpt")
    rounds: int | None = None  # stop once this many rounds are completed
    duration_s: float | None = None  # stop after this many seconds of this process
    log_json: bool = False  # one JSON object per line on stdout instead of human lines on stderr

    def check_map_budget(self, smallest: int) -> None:
        """ConfigError when [transport] map_budget cannot hold a map message of ``smallest`` bytes (the smallest)."""
        budget = self.transport.map_budget_bytes
        if budget is not None and budget < smallest:
            raise ConfigError(
                f"{self.team.file or 'agents.toml'}: [transport] map_budget = {self.transport.map_budget!r} holds "
                f"no map message; the smallest budget that works is {smallest} bytes"
            )


def daemon_config(
    team: TeamConfig,
    agent_id: int,
    dataset: str,
    *,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    device: str | None = None,
    frame_rate: float | None = None,
    rounds: int | None = None,
    duration_s: float | None = None,
    checkpoint_dir: str | Path | None = None,
    log_json: bool = False,
    source: str = "dataset",
) -> DaemonConfig:
    """Agent ``agent_id``'s run config; command-line values (not None) override agents.toml."""
    entry = team.entry(agent_id)
    if source not in SOURCES:
        raise ConfigError(f"--source must be one of {', '.join(SOURCES)}, got {source!r}")
    if source == "live":
        team.live_bounds()
    transport = team.transport.with_endpoints(
        listen=listen if listen else (entry.listen or None), connect=connect if connect else (entry.connect or None)
    )
    device = check_device(device) if device is not None else entry.device
    if frame_rate is not None and not frame_rate > 0:
        raise ConfigError(f"--frame-rate must be > 0 frames per second, got {frame_rate}")
    if rounds is not None and rounds < 0:
        raise ConfigError(f"--rounds must be >= 0, got {rounds}")
    if duration_s is not None and not duration_s > 0:
        raise ConfigError(f"--duration must be > 0 seconds, got {duration_s}")
    folder = Path(checkpoint_dir) if checkpoint_dir is not None else team.checkpoint_dir()
    return DaemonConfig(
        team=team,
        agent_id=agent_id,
        dataset=dataset,
        transport=transport,
        device=device,
        frame_rate=frame_rate if frame_rate is not None else entry.frame_rate,
        checkpoint_path=checkpoint_path(folder, agent_id),
        rounds=rounds if rounds is not None else team.daemon.rounds,
        duration_s=duration_s if duration_s is not None else team.daemon.duration_s,
        log_json=log_json,
        source=source,
    )


# -- parsing ---------------------------------------------------------------------------------------------------
_SECTIONS = (
    "team",
    "map",
    "consensus",
    "codec",
    "bounds",
    "checkpoint",
    "daemon",
    "agents",
    "datasets",
    "live",
    "transport",
    "links",
)
SOURCES = ("dataset", "live")  # where an agent's frames come from (udon-agent --source)
DRIVER_SET = {"seed": "the ray seed is team.seed * 1000 + the agent id", "device": "set [[agents]] device or --device"}


def load_team_config(path: str | Path | None) -> TeamConfig:
    """Parse the agents.toml at ``path`` (None: built-in defaults) strictly; ConfigError names key and file."""
    if path is None:
        return TeamConfig()
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist; pass --config PATH to an agents.toml") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"cannot read config file {path} ({err})") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path} is not valid TOML ({err})") from None
    return team_config_from_dict(doc, file=path)


def team_config_from_dict(doc: dict[str, Any], *, file: str | Path) -> TeamConfig:
    """:func:`load_team_config` for a document already read (``file`` names it in errors, anchors paths)."""
    unknown = sorted(set(doc) - set(_SECTIONS) - set(FOREIGN_SECTIONS))
    if "mapping" in unknown:
        raise ConfigError(
            f"{file}: [mapping] is now [map.mapper] (rays_per_step, lr, keyframes...), [map.grid] and "
            "[consensus] (rho, primal_steps, silent_edges); see docs/agents-toml.md"
        )
    if unknown:
        raise ConfigError(
            f"{file}: unknown section [{unknown[0]}]; known sections are: {', '.join(_SECTIONS)} (docs/agents-toml.md)"
        )
    team = parse_dataclass(TeamSection, doc.get("team", {}), where="team", file=file)
    map_cfg = _map_section(doc.get("map", {}), file)
    consensus = parse_dataclass(ConsensusConfig, doc.get("consensus", {}), where="consensus", file=file)
    codec_table = doc.get("codec", {})
    if isinstance(codec_table, dict) and "team" in codec_table:
        raise ConfigError(
            f"{file}: 'codec.team' is not a setting: the codec signs with the team name "
            "(team.name or transport.team); remove it"
        )
    codec = parse_dataclass(CodecConfig, codec_table, where="codec", file=file)
    bounds = parse_dataclass(BoundsConfig, doc.get("bounds", {}), where="bounds", file=file)
    checkpoint = parse_dataclass(CheckpointSection, doc.get("checkpoint", {}), where="checkpoint", file=file)
    daemon = parse_dataclass(DaemonSection, doc.get("daemon", {}), where="daemon", file=file)
    agents = _agent_entries(doc.get("agents", []), team, file)
    transport_table = doc.get("transport", {})
    transport = transport_config_from_dict(transport_table, file=file)
    if team.name is not None:
        if isinstance(transport_table, dict) and "team" in transport_table and transport.team != team.name:
            raise ConfigError(
                f"{file}: team.name = {team.name!r} but transport.team = {transport.team!r}; "
                "they name the same thing: keep one of them (or make them equal)"
            )
        transport = replace(transport, team=team.name)
    return TeamConfig(
        team=team,
        map=map_cfg,
        consensus=consensus,
        codec=replace(codec, team=transport.team),
        bounds=bounds,
        checkpoint=checkpoint,
        daemon=daemon,
        agents=agents,
        datasets=load_dataset_entries(doc, Path(file)),
        live=parse_dataclass(LiveConfig, doc.get("live", {}), where="live", file=file),
        transport=transport,
        links=load_link_table(file),
        file=str(file),
    )


def _map_section(table: Any, file: str | Path) -> MapConfig:
    """[map] and its sub-tables; the driver-set mapper keys are refused, a decoder path is relative to the file."""
    mapper = table.get("mapper", {}) if isinstance(table, dict) else {}
    for key, why in DRIVER_SET.items():
        if isinstance(mapper, dict) and key in mapper:
            raise ConfigError(f"{file}: 'map.mapper.{key}' is not a setting of the file: {why}")
    cfg = parse_dataclass(MapConfig, table, where="map", file=file)
    if cfg.decoder.path is not None:
        cfg = replace(cfg, decoder=replace(cfg.decoder, path=str(_relative_to_file(cfg.decoder.path, file))))
    return cfg


def _agent_entries(value: Any, team: TeamSection, file: str | Path) -> tuple[AgentEntry, ...]:
    if not isinstance(value, list):
        raise ConfigError(f"{file}: 'agents' must be an array of tables: write each robot as an [[agents]] table")
    entries = tuple(parse_dataclass(AgentEntry, t, where=f"agents[{i}]", file=file) for i, t in enumerate(value))
    seen: set[int] = set()
    for i, entry in enumerate(entries):
        if entry.id in seen:
            raise ConfigError(f"{file}: 'agents[{i}].id' = {entry.id} appears twice; give every robot its own id")
        seen.add(entry.id)
        if entry.id >= team.n_agents:
            raise ConfigError(
                f"{file}: 'agents[{i}].id' = {entry.id} is out of range for team.n_agents = "
                f"{team.n_agents} (ids 0..{team.n_agents - 1}); raise team.n_agents or fix the id"
            )
    return entries


def check_agent_id(agent_id: int, team: TeamConfig) -> int:
    """``agent_id`` if it is a valid id of ``team``, else ConfigError saying what to change."""
    keys.check_id(agent_id)
    n = team.team.n_agents
    if agent_id >= n:
        where = f"team.n_agents in {team.file}" if team.file else "the default team.n_agents (no agents.toml)"
        raise ConfigError(
            f"agent id {agent_id} is out of range: the team has {n} agents (ids 0..{n - 1}, "
            f"{where}); pick another --id or raise team.n_agents"
        )
    return agent_id


def check_device(device: str) -> str:
    """``device`` if it names a torch device this daemon supports ("cpu", "cuda", "cuda:N")."""
    if not isinstance(device, str) or not _DEVICE.match(device):
        raise ConfigError(f"device {device!r} is not supported; use cpu, cuda or cuda:N")
    return device


def check_device_available(device: str) -> None:
    """ConfigError when ``device`` asks for CUDA on a machine without it (or without that many devices)."""
    import torch  # only the daemon asks, after it has imported torch anyway

    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ConfigError(
                f"--device {device}: CUDA is not available here (torch {torch.__version__}, "
                f"built for CUDA {torch.version.cuda or 'none'}); use --device cpu"
            )
        index = torch.device(device).index
        if index is not None and index >= torch.cuda.device_count():
            raise ConfigError(
                f"--device {device}: this machine has {torch.cuda.device_count()} CUDA device(s); "
                "use cuda:0 .. cuda:N-1"
            )


def _value_error(check, value: Any) -> None:
    """Run a ConfigError-raising check inside __post_init__ as ValueError, so parse_dataclass names the key."""
    try:
        check(value)
    except ConfigError as err:
        raise ValueError(str(err)) from None


def _relative_to_file(value: str, file: str | Path | None) -> Path:
    path = Path(value).expanduser()
    return path if path.is_absolute() or file is None else Path(file).parent / path
