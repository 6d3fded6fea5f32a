#!/usr/bin/env python
"""Pretrain the frozen decoders F_tau, F_phi (and a throwaway grid) on procedurally generated rooms.

UDON pretrains its decoders on NICE-SLAM's apartment scene and freezes them. We have no download here, so we
train on synthetic rooms whose seeds are never used for evaluation (evaluation uses seed 0 and the seeds
listed in benchmarks). Each training scene gets a fresh grid; the decoders are shared and carried across
scenes. Writes ``udon_mesh/assets/decoders.pt`` and a provenance record ``decoders.json`` beside it.

    python tools/pretrain_decoders.py --out udon_mesh/assets/decoders.pt
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import torch
import typer

from udon_mesh.config import MapConfig
from udon_mesh.data.synthetic import SyntheticRoom
from udon_mesh.map.decoders import Decoders, save_decoders
from udon_mesh.optim.mapper import Mapper
from udon_mesh.optim.train import map_frames

# (seed, room size in metres): training scenes only, never evaluation scenes.
TRAIN_SCENES = [(1001, (5.0, 4.0, 2.6)), (1002, (6.5, 5.5, 2.8)), (1003, (4.5, 6.0, 2.5))]


def main(
    out: Path = typer.Option(Path("udon_mesh/assets/decoders.pt"), help="Where to write the decoders."),
    passes: int = typer.Option(2, help="Passes over the list of training scenes."),
    stride: int = typer.Option(2, help="Use every k-th frame of each training trajectory."),
    steps_per_frame: int = typer.Option(10, help="Primal steps per streamed frame."),
    seed: int = typer.Option(1234, help="Seed of the decoder initialisation and ray sampling."),
    threads: int = typer.Option(2, help="torch CPU threads."),
    rays: int = typer.Option(1024, help="Rays per step (the decoders do not depend on it)."),
    log2_table: int = typer.Option(14, help="Throwaway grid's log2 table size (the decoders only see its features)."),
) -> None:
    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    base = MapConfig()
    cfg = replace(
        base,
        mapper=replace(base.mapper, seed=seed, rays_per_step=rays),
        grid=replace(base.grid, log2_table_size=log2_table),
    )
    decoders = Decoders(cfg.decoder, cfg.grid.n_levels * cfg.grid.n_features)
    start = time.time()
    log = []
    for p in range(passes):
        for scene_seed, size in TRAIN_SCENES:
            ds = SyntheticRoom(seed=scene_seed, size=size)
            mapper = Mapper(cfg, ds.bounds, decoders, grid_seed=scene_seed + 100 * p, train_decoders=True)
            indices = list(range(0, len(ds), stride))

            def progress(step: int, total: int, stats: dict[str, float]) -> None:
                if step % 200 == 0 or step == total:
                    print(
                        f"pass {p} scene {scene_seed}: step {step}/{total} loss {stats['reconstruction']:.4f} "
                        f"({time.time() - start:.0f} s)",
                        file=sys.stderr,
                        flush=True,
                    )

            stats = map_frames(mapper, ds, indices, steps_per_frame, on_step=progress)
            log.append({"pass": p, "scene_seed": scene_seed, "size": size, "final_loss": stats["reconstruction"]})
    meta = {
        "command": "python " + " ".join(sys.argv),
        "train_scenes": [{"seed": s, "size": list(sz)} for s, sz in TRAIN_SCENES],
        "passes": passes,
        "stride": stride,
        "steps_per_frame": steps_per_frame,
        "seed": seed,
        "rays": rays,
        "log2_table": log2_table,
        "wall_s": round(time.time() - start, 1),
        "torch": torch.__version__,
        "map_config": asdict(cfg),
        "log": log,
    }
    save_decoders(decoders, out, meta=meta)
    out.with_suffix(".json").write_text(json.dumps(meta, indent=2, default=str) + "\n")
    print(f"wrote {out} ({out.stat().st_size} bytes) in {meta['wall_s']} s", file=sys.stderr)


if __name__ == "__main__":
    typer.run(main)
