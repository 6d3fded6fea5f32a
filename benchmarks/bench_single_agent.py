#!/usr/bin/env python
"""Quality floor of one agent's map: the centralized agent over the whole default synthetic trajectory.

Target (issue 2): completion ratio >= 90 %, artifacts <= 3 cm, holes <= 3 cm within 10 minutes on 2 CPU cores.
Prints one JSON object (metrics, wall time, whether each target was met).

    python benchmarks/bench_single_agent.py [--steps-per-frame 10] [--final-steps 300] [--threads 2] [--out ...]
"""

from __future__ import annotations

import json
from dataclasses import replace

import typer

from udon_mesh.cli.map import MapRunConfig, run
from udon_mesh.config import MapConfig
from udon_mesh.data.synthetic import SyntheticRoom


def main(
    steps_per_frame: int = typer.Option(10, "--steps-per-frame"),
    final_steps: int = typer.Option(300, "--final-steps"),
    rays: int = typer.Option(2048, "--rays"),
    stride: int = typer.Option(1, "--stride"),
    seed: int = typer.Option(0, "--seed"),
    threads: int = typer.Option(2, "--threads", help="torch threads (the target is for 2)"),
    out: str = typer.Option("runs/bench_single", "--out"),
) -> None:
    """The centralized agent over the whole default synthetic trajectory, against the targets (module doc)."""
    settings = {
        "steps_per_frame": steps_per_frame,
        "final_steps": final_steps,
        "rays": rays,
        "stride": stride,
        "seed": seed,
        "threads": threads,
        "out": out,
    }
    base = MapConfig()
    cfg = MapRunConfig(
        dataset="synthetic-room",
        out=out,
        stride=stride,
        steps_per_frame=steps_per_frame,
        final_steps=final_steps,
        threads=threads,
        map=replace(base, mapper=replace(base.mapper, rays_per_step=rays, seed=seed)),
    )
    result = run(cfg, SyntheticRoom())  # progress lines on stderr
    result["targets"] = {
        "completion_ratio>=90": result["completion_ratio"] >= 90.0,
        "artifacts_cm<=3": result["artifacts_cm"] <= 3.0,
        "holes_cm<=3": result["holes_cm"] <= 3.0,
        "wall_s<=600": result["wall_s"] <= 600.0,
    }
    result["settings"] = settings
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    typer.run(main)
