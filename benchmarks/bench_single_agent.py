#!/usr/bin/env python
"""Quality floor of one agent's map: the centralized agent over the whole default synthetic trajectory.

Target (issue 2): completion ratio >= 90 %, artifacts <= 3 cm, holes <= 3 cm within 10 minutes on 2 CPU cores.
Prints one JSON object (metrics, wall time, whether each target was met).

    python benchmarks/bench_single_agent.py [--steps-per-frame 10] [--final-steps 300] [--threads 2] [--out ...]
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace

from udon_mesh.cli.map import MapRunConfig, run
from udon_mesh.config import MapConfig
from udon_mesh.data.synthetic import SyntheticRoom


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps-per-frame", type=int, default=10)
    p.add_argument("--final-steps", type=int, default=300)
    p.add_argument("--rays", type=int, default=2048)
    p.add_argument("--stride", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2, help="torch threads (the target is for 2)")
    p.add_argument("--out", default="runs/bench_single")
    args = p.parse_args()
    base = MapConfig()
    cfg = MapRunConfig(
        dataset="synthetic-room", out=args.out, stride=args.stride, steps_per_frame=args.steps_per_frame,
        final_steps=args.final_steps, threads=args.threads,
        map=replace(base, mapper=replace(base.mapper, rays_per_step=args.rays, seed=args.seed)),
    )
    result = run(cfg, SyntheticRoom())  # progress lines on stderr
    result["targets"] = {
        "completion_ratio>=90": result["completion_ratio"] >= 90.0,
        "artifacts_cm<=3": result["artifacts_cm"] <= 3.0,
        "holes_cm<=3": result["holes_cm"] <= 3.0,
        "wall_s<=600": result["wall_s"] <= 600.0,
    }
    result["settings"] = vars(args)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
