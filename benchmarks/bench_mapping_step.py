#!/usr/bin/env python
"""Mapping iteration time: ms per primal step of one agent at the default ray batch on the default scene.

    python benchmarks/bench_mapping_step.py [--rays 2048] [--steps 30] [--threads 2] [--variants cpp,grid-cpp,torch]
    python benchmarks/bench_mapping_step.py --device cuda --variants torch    # on a machine with a GPU

Variants (the field's backends): ``cpp`` = compiled grid and fused decoder kernels (the default config),
``grid-cpp`` = compiled grid, PyTorch decoders, ``torch`` = pure PyTorch (the reference, and the only one on a
GPU: ``--device cuda`` times it there, synchronising the device around each step, and names the GPU). Every
variant maps the same frames with the same seeds in this one process, one step each in turn, so bursts of load
from other processes hit them alike. Prints JSON: ms per step (median over steps) per variant, each variant's ratio to
every slower one, and the machine's load average before and after.
"""

from __future__ import annotations

import json
import os
import statistics
import time
from dataclasses import replace

import torch
import typer

from udon_mesh.config import MapConfig
from udon_mesh.data.synthetic import SyntheticRoom
from udon_mesh.optim.mapper import Mapper

VARIANTS = {"cpp": ("cpp", "cpp"), "grid-cpp": ("cpp", "torch"), "torch": ("torch", "torch")}  # (grid, decoders)


def make_mapper(variant: str, rays: int, ds: SyntheticRoom, device: str = "cpu") -> Mapper:
    grid_backend, decoder_backend = VARIANTS[variant]
    base = MapConfig()
    cfg = replace(
        base,
        grid=replace(base.grid, backend=grid_backend),
        decoder=replace(base.decoder, backend=decoder_backend),
        mapper=replace(base.mapper, rays_per_step=rays, device=device),
    )
    mapper = Mapper(cfg, ds.bounds)
    for i in range(0, 50, 5):  # a few keyframes, as mid-run
        mapper.add_frame(ds[i])
    for _ in range(5):  # warm-up (kernel load, allocator)
        mapper.primal_step(None)
    return mapper


def main(
    rays: int = typer.Option(2048, "--rays"),
    steps: int = typer.Option(30, "--steps", help="timed steps per variant"),
    threads: int = typer.Option(2, "--threads"),
    variants: str = typer.Option("cpp,grid-cpp,torch", "--variants", help=f"comma-separated, of {', '.join(VARIANTS)}"),
    device: str = typer.Option("cpu", "--device", help="cpu, or cuda (variant torch only)"),
) -> None:
    """Milliseconds per primal step of one agent, per backend variant (module doc)."""
    names = variants.split(",")
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        raise typer.BadParameter(
            f"unknown variant(s) {', '.join(unknown)}; choose from {', '.join(VARIANTS)}", param_hint="--variants"
        )
    if device not in ("cpu", "cuda"):
        raise typer.BadParameter(f"unknown device {device!r}; choose cpu or cuda", param_hint="--device")
    if device == "cuda" and not torch.cuda.is_available():
        raise typer.BadParameter("no CUDA device here (torch.cuda.is_available() is False)", param_hint="--device")
    if device == "cuda" and names != ["torch"]:
        raise typer.BadParameter("on a GPU only the torch variant runs: --variants torch", param_hint="--variants")
    torch.set_num_threads(threads)
    load_before = os.getloadavg()[0]
    ds = SyntheticRoom()
    mappers = {v: make_mapper(v, rays, ds, device) for v in names}
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    times: dict[str, list[float]] = {v: [] for v in names}
    for _ in range(steps):
        for v, mapper in mappers.items():
            sync()
            t = time.perf_counter()
            mapper.primal_step(None)
            sync()
            times[v].append(1000 * (time.perf_counter() - t))
    ms = {v: statistics.median(t) for v, t in times.items()}
    render = MapConfig().render
    batch = len(next(iter(mappers.values())).sample_batch())  # keyframe rays + the current frame's (after timing)
    print(
        json.dumps(
            {
                "ms_per_step": {v: round(x, 1) for v, x in ms.items()},
                "ms_per_step_quartiles": {
                    v: [round(q, 1) for q in statistics.quantiles(t, n=4)] for v, t in times.items()
                },
                "ratio": {f"{a}/{b}": round(ms[a] / ms[b], 3) for a in ms for b in ms if ms[a] < ms[b]},
                "rays_per_step": rays,
                "batch_rays": batch,
                "samples_per_step": batch * (render.n_stratified + render.n_surface),  # before those left out
                "threads": threads,
                "device": torch.cuda.get_device_name() if device == "cuda" else "cpu",
                "grid_rows": next(iter(mappers.values())).theta.shape[0],
                "load_average_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)],
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    typer.run(main)
