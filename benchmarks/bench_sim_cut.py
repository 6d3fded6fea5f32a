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

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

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


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--method", default="udon", choices=METHODS)
    p.add_argument("--silent-edges", default=ConsensusConfig.silent_edges, choices=SILENT_EDGES)
    p.add_argument("--success-rate", type=float, default=TEAM.success)
    p.add_argument("--end", type=int, default=400, help="rounds every agent maps (>= 10: its frames come first)")
    p.add_argument("--cut", type=int, default=None, help="round from which the agent is cut off (default: never)")
    p.add_argument("--heal", type=int, default=None, help="round at which the cut heals (default: never)")
    p.add_argument("--agent", type=int, default=2, help="the agent cut off")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--symmetric-links", action="store_true",
                   help="an edge's two directions deliver or lose a round's maps together (SimConfig.symmetric_links)")
    p.add_argument("--schedule", default="asynchronous", choices=SCHEDULES,  # the daemons' rounds
                   help="rounds at the same simulated time: asynchronous or synchronous (SimConfig.schedule)")
    p.add_argument("--out", type=Path, required=True, help="run folder (metrics.json, meshes, losses.csv)")
    args = p.parse_args()
    if args.end < FRAMES_PER_AGENT or (args.cut is not None and not 0 <= args.cut < args.end):
        p.error(f"need --end >= {FRAMES_PER_AGENT} and 0 <= --cut < --end")
    if args.heal is not None and (args.cut is None or not args.cut < args.heal <= args.end):
        p.error("--heal needs --cut, and --cut < --heal <= --end")
    heal = float(args.end) + 1.0 if args.heal is None else float(args.heal)
    m = MapConfig()
    map_cfg = replace(m, grid=replace(m.grid, log2_table_size=TEAM.log2_table_size),
                      mapper=replace(m.mapper, rays_per_step=TEAM.rays_per_step))
    cuts = () if args.cut is None else (Partition(args.agent, float(args.cut), heal),)
    cfg = SimConfig(
        method=args.method, n_agents=TEAM.n_agents, success_rate=args.success_rate, seed=args.seed,
        symmetric_links=args.symmetric_links, schedule=args.schedule,
        extra_rounds=args.end - FRAMES_PER_AGENT, partitions=cuts,
        consensus=ConsensusConfig(primal_steps=TEAM.primal_steps, silent_edges=args.silent_edges), map=map_cfg,
        eval=EvalConfig(mesh_voxel=0.04, n_samples=200_000),
    )
    began = time.perf_counter()
    room = SyntheticRoom(n_frames=TEAM.n_frames, width=TEAM.width, height=TEAM.height)
    metrics = simulate(cfg, room, args.out, write_report=False)
    cut = None if args.cut is None else {"agent": args.agent, "from_round": args.cut, "heal_round": args.heal}
    print(json.dumps({
        "method": args.method, "silent_edges": args.silent_edges, "success_rate": args.success_rate,
        "symmetric_links": args.symmetric_links, "schedule": args.schedule,
        "end_round": args.end, "cut": cut,
        "per_agent": [{k: round(v, 2) for k, v in a.items() if isinstance(v, float)} for a in metrics["per_agent"]],
        "theta_norm": metrics["theta_norm"],
        "edge_duals": [{k: (round(v, 5) if isinstance(v, float) else v) for k, v in e.items()}
                       for e in metrics["edge_duals"]],
        "wall_s": round(time.perf_counter() - began, 1), "out": str(args.out),
    }, indent=2))


if __name__ == "__main__":
    main()
