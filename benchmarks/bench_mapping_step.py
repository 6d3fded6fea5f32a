#!/usr/bin/env python
"""Mapping iteration time: ms per primal step of one agent at the default ray batch on the default scene.

    python benchmarks/bench_mapping_step.py [--rays 2048] [--steps 30] [--threads 2]

Prints JSON: ms per step (median of repeats), the grid backend and size, and the machine's load average.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from dataclasses import replace

import torch

from udon_mesh.config import MapConfig
from udon_mesh.data.synthetic import SyntheticRoom
from udon_mesh.optim.mapper import Mapper


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rays", type=int, default=2048)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    base = MapConfig()
    cfg = replace(base, mapper=replace(base.mapper, rays_per_step=args.rays))
    ds = SyntheticRoom()
    mapper = Mapper(cfg, ds.bounds)
    for i in range(0, 50, 5):  # a few keyframes, as mid-run
        mapper.add_frame(ds[i])
    for _ in range(5):  # warm-up (kernel load, allocator)
        mapper.primal_step(None)
    times = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        for _ in range(args.steps):
            mapper.primal_step(None)
        times.append(1000 * (time.perf_counter() - t) / args.steps)
    print(json.dumps({
        "ms_per_step": round(statistics.median(times), 1), "ms_per_step_all": [round(x, 1) for x in times],
        "rays_per_step": args.rays, "points_per_step": args.rays * (cfg.render.n_stratified + cfg.render.n_surface),
        "threads": args.threads, "grid_rows": mapper.theta.shape[0], "backend": mapper.field.grid.backend_for("cpu"),
        "load_average_1min": round(os.getloadavg()[0], 2),
    }, indent=2))


if __name__ == "__main__":
    main()
