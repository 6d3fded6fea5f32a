"""A quick-profile team on disk for the collector's and the viewer's tests: its agents.toml and checkpoints of
maps trained in-process (the demo's "quick" profile: a 30-frame 64 x 48 synthetic room, a 4096-entry grid)."""

from __future__ import annotations

import secrets
import time
from pathlib import Path

import torch

from udon_mesh.agent.checkpoint import checkpoint_path, save_checkpoint
from udon_mesh.agent.config import load_team_config
from udon_mesh.data.registry import open_dataset
from udon_mesh.data.splits import agent_frames
from udon_mesh.demo import DATASET, DemoConfig, write_run_files
from udon_mesh.optim.mapper import Mapper
from udon_mesh.processes import endpoints, free_ports

N_AGENTS = 2


def write_team(folder: Path, n_agents: int = N_AGENTS) -> Path:
    """A quick-profile agents.toml (team name unique per call, free loopback ports) and its team.key."""
    cfg = DemoConfig(n_agents=n_agents, profile="quick")
    return write_run_files(cfg, folder, f"collect-{secrets.token_hex(3)}", endpoints(free_ports(n_agents)))


def train_checkpoints(config: Path, steps_per_frame: int = 3) -> None:
    """Map each agent's share of the tiny room in-process and save it as the daemon would (checkpoint header)."""
    team = load_team_config(config)
    ds = open_dataset(DATASET, config_path=config)
    torch.manual_seed(0)
    for i in range(team.team.n_agents):
        mapper = Mapper(team.map_config(i), ds.bounds, grid_seed=team.team.seed)
        frames = agent_frames(len(ds), team.team.n_agents, i, team.team.split)
        for f in frames:
            mapper.add_frame(ds[f])
            for _ in range(steps_per_frame):
                mapper.primal_step()
        save_checkpoint(
            checkpoint_path(team.checkpoint_dir(), i),
            {
                "agent_id": i,
                "team": team.name,
                "method": team.team.method,
                "dataset": DATASET,
                "round": len(frames),
                "frames_mapped": len(frames),
                "written_at": time.time(),
                "theta": mapper.theta.detach().clone(),
                "counters": mapper.counters.clone(),
                "config": team.describe(i),
            },
        )
