#!/usr/bin/env python
"""bench_recovery's team in the deterministic simulator: one agent cut off for a while, maps scored at the end.

    python benchmarks/bench_sim_cut.py --silent-edges anchor --end 400 --cut 300 --out runs/sim_cut/anchor
    python benchmarks/bench_sim_cut.py --silent-edges drop --end 400 --cut 300 --out runs/sim_cut/drop
    python benchmarks/bench_sim_cut.py --end 300 --out runs/sim_cut/at_cut          # never cut: the maps at the cut
    python benchmarks/bench_sim_cut.py --end 500 --cut 300 --heal 400 --out runs/sim_cut/healed  # scored after heal

The team of ``benchmarks/bench_recovery.py`` (3 agents, a 30-frame 64 x 48 synthetic room, 10 frames each, a
4096-entry grid, 128 rays, B = 10, every edge at ``--success-rate``, 100 % by default) in the simulator: every
agent maps for ``--end`` rounds, and agent ``--agent`` is cut off from round ``--cut`` to round ``--heal``
(default: the end; simulated seconds = rounds). Each agent's map is scored against the room's ground truth at
the end (the simulator's metrics.json, 200k samples, 4 cm marching cubes). A run without ``--cut`` to the cut's
round gives the maps at the cut, one without ``--cut`` to ``--end`` the never-cut control. Prints one JSON
object; ~4 min per run on 1 core.
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path
from typing import Literal

import typer
from live_team import TeamSettings

from udon_mesh.config import MapConfig
from udon_mesh.consensus.config import SILENT_EDGES, ConsensusConfig
from udon_mesh.consensus.factory import METHODS
from udon_mesh.data.synthetic import SyntheticRoom
from udon_mesh.evaluation.evaluate import EvalConfig
from udon_mesh.sim.config import SCHEDULES, Partition, SimConfig
from udon_mesh.sim.run import simulate

TEAM = TeamSettings()  # bench_recovery's team (3 agents, 30 frames, 4096-entry grid, 128 rays, B = 10)
FRAMES_PER_AGENT = TEAM.n_frames // TEAM.n_agents
Method = Literal[METHODS]
SilentEdges = Literal[SILENT_EDGES]
Schedule = Literal[SCHEDULES]


def main(
    method: Method = typer.Option("udon", "--method"),
    silent_edges: SilentEdges = typer.Option(ConsensusConfig.silent_edges, "--silent-edges"),
    success_rate: float = typer.Option(TEAM.success, "--success-rate"),
    end: int = typer.Option(400, "--end", help="rounds every agent maps (>= 10: its frames come first)"),
    cut: int | None = typer.Option(None, "--cut", help="round from which the agent is cut off (default: never)"),
    heal: int | None = typer.Option(None, "--heal", help="round at which the cut heals (default: never)"),
    agent: int = typer.Option(2, "--agent", help="the agent cut off"),
    seed: int = typer.Option(0, "--seed"),
    symmetric_links: bool = typer.Option(
        False,
        "--symmetric-links",
        help="an edge's two directions deliver or lose a round's maps together (SimConfig.symmetric_links)",
    ),
    schedule: Schedule = typer.Option(
        "asynchronous",
        "--schedule",  # the daemons' rounds
        help="rounds at the same simulated time: asynchronous or synchronous (SimConfig.schedule)",
    ),
    out: Path = typer.Option(..., "--out", help="run folder (metrics.json, meshes, losses.csv)"),
) -> None:
    """bench_recovery's team in the simulator, one agent cut off for a while (module doc)."""
    if end < FRAMES_PER_AGENT or (cut is not None and not 0 <= cut < end):
        raise typer.BadParameter(f"need --end >= {FRAMES_PER_AGENT} and 0 <= --cut < --end")
    if heal is not None and (cut is None or not cut < heal <= end):
        raise typer.BadParameter("--heal needs --cut, and --cut < --heal <= --end")
    heal_at = float(end) + 1.0 if heal is None else float(heal)
    m = MapConfig()
    map_cfg = replace(
        m,
        grid=replace(m.grid, log2_table_size=TEAM.log2_table_size),
        mapper=replace(m.mapper, rays_per_step=TEAM.rays_per_step),
    )
    cuts = () if cut is None else (Partition(agent, float(cut), heal_at),)
    cfg = SimConfig(
        method=method,
        n_agents=TEAM.n_agents,
        success_rate=success_rate,
        seed=seed,
        symmetric_links=symmetric_links,
        schedule=schedule,
        extra_rounds=end - FRAMES_PER_AGENT,
        partitions=cuts,
        consensus=ConsensusConfig(primal_steps=TEAM.primal_steps, silent_edges=silent_edges),
        map=map_cfg,
        eval=EvalConfig(mesh_voxel=0.04, n_samples=200_000),
    )
    began = time.perf_counter()
    room = SyntheticRoom(n_frames=TEAM.n_frames, width=TEAM.width, height=TEAM.height)
    metrics = simulate(cfg, room, out, write_report=False)
    print(
        json.dumps(
            {
                "method": method,
                "silent_edges": silent_edges,
                "success_rate": success_rate,
                "symmetric_links": symmetric_links,
                "schedule": schedule,
                "end_round": end,
                "cut": None if cut is None else {"agent": agent, "from_round": cut, "heal_round": heal},
                "per_agent": [
                    {k: round(v, 2) for k, v in a.items() if isinstance(v, float)} for a in metrics["per_agent"]
                ],
                "theta_norm": metrics["theta_norm"],
                "edge_duals": [
                    {k: (round(v, 5) if isinstance(v, float) else v) for k, v in e.items()}
                    for e in metrics["edge_duals"]
                ],
                "wall_s": round(time.perf_counter() - began, 1),
                "out": str(out),
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    typer.run(main)
