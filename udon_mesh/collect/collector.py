"""``udon-collect``'s job: fetch the team's maps, score each one and their fusion, write meshes, metrics, report.

Writes into ``out``::

    meshes/agent_<id>.ply, meshes/fused.ply   marching cubes of each map and of the fused map
    metrics.json                              per agent, mean and fused metrics, progress, per-edge counters
    report.md, figures/                       metrics table, communication table, loss curves, mesh pictures
    status.jsonl                              loss history from the status messages (live; kept across restarts)

Every file is replaced atomically, so a refresh never leaves a half-written mesh or report behind. The fused map
is the uncertainty-weighted fusion of every collected map (``consensus.fusion.fuse_maps``, the N-agent form of
the Eq. (7) consensus target). Maps are scored over the whole team trajectory (``evaluation.evaluate.Scorer``);
a dataset without a ground-truth mesh gets meshes and a report without metrics, and a live team's scene box
(``data.scene_box``: no frames) whole meshes over its bounds.
"""

from __future__ import annotations

import json
import os
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import psutil
import torch
import trimesh

from transport.codec import CodecConfig
from transport.messages import MapMessage
from udon_common.conf import parse_dataclass
from udon_mesh.agent.checkpoint import CheckpointMap
from udon_mesh.agent.config import TeamConfig
from udon_mesh.collect.sources import AgentMap, NoAgentsError
from udon_mesh.config import MapConfig
from udon_mesh.consensus.config import ConsensusConfig
from udon_mesh.consensus.fusion import fuse_maps
from udon_mesh.data.frame import RGBDDataset, SceneBounds
from udon_mesh.data.splits import SplitConfig, agent_frames
from udon_mesh.errors import ConfigError
from udon_mesh.evaluation.evaluate import EvalConfig, Scorer
from udon_mesh.evaluation.meshing import save_ply
from udon_mesh.evaluation.plots import atomic_output
from udon_mesh.evaluation.protocols import FAST_VOXEL, mesh_field
from udon_mesh.evaluation.report import write_report
from udon_mesh.evaluation.tables import mean_std
from udon_mesh.exchange import initial_map as team_initial_map
from udon_mesh.map.decoders import Decoders, load_decoders
from udon_mesh.map.field import NeuralField

METRICS = ("artifacts_cm", "holes_cm", "completion_ratio")
FUSED = "fused"


@dataclass(frozen=True)
class TeamView:
    """What the collector must know about the team it observes (the same for every agent of the team)."""

    name: str  # team name (Zenoh keys, checkpoint headers)
    method: str  # consensus method
    n_agents: int  # robots in the team, ids 0..n_agents-1
    seed: int  # team seed: the common initial map is the hash grid drawn from it
    split: SplitConfig  # how the trajectory is divided (the team trajectory is the union of the shares)
    map: MapConfig  # grid and decoders, to turn a table back into a field
    weight_bounds: tuple[float, float]  # (beta_l, beta_u) of Eq. (5), for the fusion
    codec: CodecConfig  # the team's codec settings (limits), to decode snapshots

    @staticmethod
    def from_team_config(team: TeamConfig) -> TeamView:
        return TeamView(
            team.name,
            team.team.method,
            team.team.n_agents,
            team.team.seed,
            team.team.split,
            team.map_config(0),
            team.consensus_config().weight_bounds,
            team.codec,
        )

    @staticmethod
    def from_checkpoint(ck: CheckpointMap) -> TeamView:
        """The view a checkpoint header describes (``TeamConfig.describe()``), for collecting without agents.toml."""
        d = ck.config
        try:
            t = d["team"]
            consensus = parse_dataclass(ConsensusConfig, d["consensus"], where="config.consensus")
            codec = parse_dataclass(CodecConfig, d["codec"], where="config.codec")
            return TeamView(
                t["name"],
                t["method"],
                int(t["n_agents"]),
                int(t["seed"]),
                parse_dataclass(SplitConfig, t["split"], where="config.team.split"),
                parse_dataclass(MapConfig, d["map"], where="config.map"),
                consensus.weight_bounds,
                codec,
            )
        except (KeyError, TypeError, ConfigError) as err:
            raise ConfigError(
                f"the checkpoint of agent {ck.agent_id} does not describe its team ({err}); pass "
                "--config with the agents.toml the agents ran with"
            ) from None

    def team_frames(self, n_frames: int) -> list[int]:
        """The whole team's trajectory: every frame some agent reads, in order."""
        return sorted({f for i in range(self.n_agents) for f in agent_frames(n_frames, self.n_agents, i, self.split)})


@dataclass(frozen=True)
class CollectResult:
    """What one collection wrote."""

    metrics: dict[str, Any]  # the content of metrics.json
    rows: dict[str, dict[str, Any]]  # metrics table rows ("agent <i>", "mean", "fused"); {} without ground truth
    meshes: dict[str, Path]  # name ("agent <i>", "fused") -> PLY file
    metrics_path: Path
    report_path: Path | None
    notes: list[str]
    surfaces: dict[str, trimesh.Trimesh]  # name -> the mesh itself (what the PLY files hold), for the viewer
    trajectories: dict[int, np.ndarray]  # agent -> [n, 4, 4] camera-to-world of the frames it has mapped
    bounds: SceneBounds  # the world box the maps cover


def idle_cores(sample_s: float = 0.5) -> int:
    """CPU cores idle right now (sampled over ``sample_s``), at least 1: the torch threads for scoring.

    More OpenMP threads than free cores spin against the other processes: on 2 cores at load 12 (agents and
    other jobs), a collection took 17 s with 2 threads and 7 s with 1.
    """
    n = os.cpu_count() or 1
    busy = psutil.cpu_percent(interval=sample_s) / 100.0 * n
    return max(1, min(n, int(n - busy + 0.5)))


def initial_map(view: TeamView, dataset: RGBDDataset) -> MapMessage:
    """The team's common Theta_initial (version 0): the hash grid drawn from the team seed, zero counters."""
    return team_initial_map(view.map.grid, dataset.bounds, view.seed)


class Collector:
    """Scores maps of one team on one dataset and writes the results into ``out`` (no network, no parsing).

    The culled ground truth, the observation mask and the decoders are prepared once and reused by every
    refresh.
    """

    def __init__(
        self,
        view: TeamView,
        dataset: RGBDDataset,
        out: str | Path,
        eval_cfg: EvalConfig = EvalConfig(),
        decoders: Decoders | None = None,
        report: bool = True,
    ):
        self.view, self.dataset, self.out, self.eval_cfg, self.report = view, dataset, Path(out), eval_cfg, report
        grid_dim = view.map.grid.n_levels * view.map.grid.n_features
        self.decoders = decoders if decoders is not None else load_decoders(view.map.decoder, grid_dim)
        self.frames = [] if self.frameless else view.team_frames(len(dataset))
        self._scorer: Scorer | None = None
        self._field: NeuralField | None = None

    @property
    def scorer(self) -> Scorer:
        if self._scorer is None:
            self._scorer = Scorer(self.dataset, self.frames, self.eval_cfg)  # culls the GT once
        return self._scorer

    @property
    def has_ground_truth(self) -> bool:
        return not self.frameless and self.scorer.gt is not None

    @property
    def frameless(self) -> bool:
        """The dataset is only a box (a live team's, data.scene_box): meshes over it, uncut and unscored."""
        return len(self.dataset) == 0

    def _field_of(self, theta: torch.Tensor) -> NeuralField:
        if self._field is None:
            self._field = NeuralField(self.view.map, self.dataset.bounds, self.decoders)
        table = self._field.grid.table
        if tuple(theta.shape) != tuple(table.shape):
            raise ConfigError(
                f"a collected map has shape {list(theta.shape)} but the config gives {list(table.shape)}; collect "
                "with the agents.toml the agents run with ([map.grid] and the dataset bounds must match)"
            )
        with torch.no_grad():
            table.copy_(theta)
        return self._field

    def fused_theta(self, maps: list[AgentMap]) -> torch.Tensor:
        """sum_k W_k Theta_k / sum_k W_k over the collected maps, float32 [P, F] (Eq. 7 target, N agents)."""
        beta_l, beta_u = self.view.weight_bounds
        return fuse_maps([m.theta for m in maps], [m.counters for m in maps], beta_l, beta_u)

    def write(
        self,
        maps: list[AgentMap],
        *,
        source: str,
        edges: list[dict] | None = None,
        losses: dict | None = None,
        notes: list[str] | None = None,
        title: str | None = None,
        progress: Callable[[str], None] | None = None,
    ) -> CollectResult:
        """Mesh and score ``maps`` (and their fusion when there are several), write every output file.

        ``source``: where the maps came from (metrics.json, report title); ``edges``: rows of the communication
        table (``StatusBook.edges``); ``losses``: loss curves (``StatusBook.losses``); ``notes``: report notes.
        """
        if not maps:
            raise NoAgentsError("no map to collect")
        say = progress or (lambda _msg: None)
        notes = list(notes or [])
        maps = sorted(maps, key=lambda m: m.agent_id)
        meshes, scores = self._mesh_and_score(maps, say)
        notes += self._gaps(maps)
        has_gt = self.has_ground_truth
        per_agent = {str(m.agent_id): _agent_row(m, scores[f"agent {m.agent_id}"]) for m in maps}
        stats = mean_std([scores[f"agent {m.agent_id}"] or {} for m in maps], METRICS)
        metrics = {
            "team": self.view.name,
            "method": self.view.method,
            "n_agents": self.view.n_agents,
            "dataset": self.dataset.name,
            "source": source,
            "collected_at": time.time(),
            "protocol": self.eval_cfg.protocol,
            "has_ground_truth": has_gt,
            "agents": per_agent,
            "mean": {k: stats[k].mean for k in METRICS} if has_gt else None,
            "std": {k: stats[k].std for k in METRICS} if has_gt else None,
            "fused": _pick(scores.get(FUSED)) if FUSED in scores else None,
            "edges": edges or [],
            "notes": notes,
        }
        paths, metrics_path = self._write_files(meshes, metrics)
        rows: dict[str, dict[str, Any]] = {}
        if has_gt:
            rows = {f"agent {m.agent_id}": _pick(scores[f"agent {m.agent_id}"]) for m in maps}
            if len(maps) > 1:
                rows["mean"] = {k: stats[k] for k in METRICS}
                rows[FUSED] = metrics["fused"]
        trajectories = self.trajectories(maps)
        report = None
        if self.report:
            say("writing the report")
            title = title or (
                f"udon-collect: team {self.view.name}, {self.view.method}, {len(maps)} of "
                f"{self.view.n_agents} agents ({source})"
            )
            report = write_report(
                self.out,
                title=title,
                metrics=rows,
                protocol=self.eval_cfg.protocol,
                edges=edges,
                losses=losses,
                meshes=meshes,
                trajectories=[p[:, :3, 3] for p in trajectories.values()],
                notes=[_progress_note(maps)] + notes,
            )
        return CollectResult(
            metrics, rows, paths, metrics_path, report, notes, meshes, trajectories, self.dataset.bounds
        )

    def _gaps(self, maps: list[AgentMap]) -> list[str]:
        """Report notes on what this collection lacks: agents without a map, a dataset without ground truth."""
        notes = []
        missing = sorted(set(range(self.view.n_agents)) - {m.agent_id for m in maps})
        if missing:
            notes.append(
                f"no map from agent(s) {', '.join(map(str, missing))} of {self.view.n_agents}; the fused map "
                "combines the others only"
            )
        if self.frameless:
            notes.append(
                f"{self.dataset.name}: the agents mapped live streams and no recording of the scene was given "
                "(--dataset): the meshes cover their [live] bounds, uncut and unscored"
            )
        elif not self.has_ground_truth:
            notes.append(
                f"dataset {self.dataset.name!r} has no ground-truth mesh: metrics skipped (meshes and "
                "this report are still written)"
            )
        return notes

    def _mesh_and_score(
        self, maps: list[AgentMap], say: Callable[[str], None]
    ) -> tuple[dict[str, trimesh.Trimesh], dict[str, dict | None]]:
        """The mesh and scores of every map ("agent <id>") and of their fusion (FUSED) when there are several."""
        meshes: dict[str, trimesh.Trimesh] = {}
        scores: dict[str, dict | None] = {}
        for m in maps:
            say(f"meshing agent {m.agent_id}")
            meshes[f"agent {m.agent_id}"], scores[f"agent {m.agent_id}"] = self.score(m.theta)
        if len(maps) > 1:
            say("meshing the fused map")
            meshes[FUSED], scores[FUSED] = self.score(self.fused_theta(maps))
        return meshes, scores

    def _write_files(self, meshes: dict[str, trimesh.Trimesh], metrics: dict) -> tuple[dict[str, Path], Path]:
        """meshes/*.ply and metrics.json (which lists the mesh files), each replaced atomically."""
        self.out.mkdir(parents=True, exist_ok=True)
        paths = {}
        for name, mesh in meshes.items():
            paths[name] = self.out / "meshes" / f"{name.replace(' ', '_')}.ply"
            with atomic_output(paths[name]) as tmp:
                save_ply(mesh, tmp)
        metrics["meshes"] = {name: str(p) for name, p in paths.items()}
        metrics_path = self.out / "metrics.json"
        with atomic_output(metrics_path) as tmp:
            tmp.write_text(json.dumps(metrics, indent=2, default=_plain) + "\n")
        return paths, metrics_path

    def score(self, theta: torch.Tensor) -> tuple[trimesh.Trimesh, dict | None]:
        """The mesh of map ``theta`` [P, F] and its metrics against the culled GT (None: the dataset has none)."""
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*empty mesh.*")  # an untrained map meshes to nothing
            if self.frameless:  # no frames to cull by: the whole box at the fast protocol's spacing
                voxel = self.eval_cfg.mesh_voxel or FAST_VOXEL
                return mesh_field(self._field_of(theta), self.dataset.bounds, voxel), None
            mesh = self.scorer.mesh(self._field_of(theta))
        return mesh, self.scorer.metrics(mesh)

    def trajectories(self, maps: list[AgentMap]) -> dict[int, np.ndarray]:
        """Agent -> camera poses [n, 4, 4] of the frames it has mapped so far (all of its share when unknown)."""
        if self.frameless:
            return {}
        poses, n = self.dataset.poses(), len(self.dataset)
        out = {}
        for m in maps:
            if m.agent_id >= self.view.n_agents:
                continue
            share = agent_frames(n, self.view.n_agents, m.agent_id, self.view.split)
            share = share[: m.frames] if m.frames is not None else share
            if share:
                out[m.agent_id] = poses[share]
        return out


def _pick(scores: dict | None) -> dict[str, float | None] | None:
    return None if scores is None else {k: scores.get(k) for k in METRICS}


def _agent_row(m: AgentMap, scores: dict | None) -> dict[str, Any]:
    return {
        "round": m.round,
        "frames": m.frames,
        "version": m.version,
        "source": m.source,
        "age_s": round(max(0.0, time.time() - m.time), 1),
        **(_pick(scores) or {}),
    }


def _progress_note(maps: list[AgentMap]) -> str:
    parts = [
        f"agent {m.agent_id}: round {m.round if m.round is not None else '?'}, "
        f"{m.frames if m.frames is not None else '?'} frames"
        for m in maps
    ]
    return "Collected " + "; ".join(parts) + "."


def _plain(value: Any) -> Any:
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "_asdict"):
        return value._asdict()
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")
