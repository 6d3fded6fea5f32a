"""Hash-grid encoding speed: the map's HashGrid vs the per-level reference, forward + backward, on the CPU.

Run: ``.venv/bin/python benchmarks/bench_hashgrid.py`` (defaults: 2048 rays x 43 samples, 2 threads, a
6 x 5 x 2.7 m room at 0.02 m voxels, the default 16-level 2^16 grid). Prints one JSON object.
All timings are the median of ``--repeats`` interleaved runs after ``--warmup`` runs, so load from other
processes hits every variant alike.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch
import typer

sys.path.insert(0, str(Path(__file__).resolve().parent))

from reference_hashgrid import ReferenceHashGrid  # noqa: E402

from udon_mesh.config import GridConfig  # noqa: E402
from udon_mesh.data.frame import SceneBounds  # noqa: E402
from udon_mesh.map.hashgrid import HashGrid, KernelBuildError, load_cpu_kernel  # noqa: E402

ROOM = SceneBounds(lo=(0.0, 0.0, 0.0), hi=(6.0, 5.0, 2.7))  # the benchmark scene


def step(grid: torch.nn.Module, x: torch.Tensor, grad_out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """One forward + backward: features [N, L*F] and the table gradient [P, F]."""
    grid.table.grad = None
    feats = grid(x)
    feats.backward(grad_out)
    return feats.detach(), grid.table.grad


def seconds(grid: torch.nn.Module, x: torch.Tensor, grad_out: torch.Tensor) -> float:
    start = time.perf_counter()
    step(grid, x, grad_out)
    return time.perf_counter() - start


def main(
    rays: int = typer.Option(2048, "--rays"),
    samples: int = typer.Option(43, "--samples", help="samples per ray (32 stratified + 11 surface)"),
    threads: int = typer.Option(2, "--threads"),
    repeats: int = typer.Option(7, "--repeats"),
    warmup: int = typer.Option(2, "--warmup"),
    seed: int = typer.Option(0, "--seed"),
) -> None:
    """Hash-grid encoding speed: the map's HashGrid vs the per-level reference (module doc)."""
    torch.set_num_threads(threads)

    start = time.perf_counter()
    try:
        load_cpu_kernel()
    except KernelBuildError as err:
        print(f"note: {err}", file=sys.stderr)
    kernel_load_s = time.perf_counter() - start  # the compile time when this run built the kernel

    cfg = GridConfig()
    fast = HashGrid(cfg, ROOM, seed=seed)  # backend "auto"
    torch_grid = HashGrid(replace(cfg, backend="torch"), ROOM, seed=seed)
    ref = ReferenceHashGrid(cfg, ROOM, seed=seed)
    ref.load_state_dict(fast.state_dict())
    torch_grid.load_state_dict(fast.state_dict())

    gen = torch.Generator().manual_seed(seed)
    n = rays * samples
    lo, hi = torch.tensor(ROOM.lo), torch.tensor(ROOM.hi)
    x = lo + torch.rand(n, 3, generator=gen) * (hi - lo)  # [N, 3] world points in the room
    grad_out = torch.randn(n, fast.output_dim, generator=gen)  # [N, L*F] upstream gradient

    feats_ref, grad_ref = step(ref, x, grad_out)
    feats_fast, grad_fast = step(fast, x, grad_out)

    grids = {"reference": ref, "fast": fast, "torch": torch_grid}
    times: dict[str, list[float]] = {name: [] for name in grids}
    for rep in range(warmup + repeats):
        for name, grid in grids.items():
            t = seconds(grid, x, grad_out)
            if rep >= warmup:
                times[name].append(t)
    pts = {name: n / statistics.median(ts) for name, ts in times.items()}

    print(
        json.dumps(
            {
                "points": n,
                "threads": threads,
                "backend": fast.backend_for(x.device),
                "reference_pts_per_s": round(pts["reference"]),
                "fast_pts_per_s": round(pts["fast"]),
                "speedup": round(pts["fast"] / pts["reference"], 2),
                "max_abs_err_forward": (feats_fast - feats_ref).abs().max().item(),
                "max_abs_err_grad": (grad_fast - grad_ref).abs().max().item(),
                "max_abs_grad": grad_ref.abs().max().item(),
                "same_nonzero_grad_entries": bool(torch.equal(grad_fast != 0, grad_ref != 0)),
                "torch_backend_pts_per_s": round(pts["torch"]),
                "kernel_load_s": round(kernel_load_s, 2),
            }
        )
    )


if __name__ == "__main__":
    typer.run(main)
