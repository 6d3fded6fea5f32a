#!/usr/bin/env python
"""CPU cost and scores of the evaluation protocols (coslam, nice-slam, fast) on one trained map of the synthetic
room: what choosing a protocol costs each command that scores.

Needs a ``udon map`` run folder (map.pt, config.json), e.g. ``udon map --out runs/map --steps-per-frame 5``.
Prints one JSON object per protocol: seconds to prepare the scorer (depth frames, virtual cameras, GT culling),
to mesh the field, to cull the reconstruction and to compute the metrics; face counts; the metrics.

    python benchmarks/bench_eval_protocols.py runs/map [--protocols coslam,fast] [--threads 2]
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import torch
import typer

from udon_common.conf import parse_dataclass
from udon_mesh.config import MapConfig
from udon_mesh.data.synthetic import SyntheticRoom
from udon_mesh.evaluation.evaluate import EvalConfig, Scorer
from udon_mesh.evaluation.protocols import FastProtocol, mesh_field
from udon_mesh.map.decoders import load_decoders
from udon_mesh.map.field import NeuralField


def load_field(run: Path, dataset: SyntheticRoom) -> NeuralField:
    cfg = parse_dataclass(MapConfig, json.loads((run / "config.json").read_text())["map"], where="map")
    decoders = load_decoders(cfg.decoder, cfg.grid.n_levels * cfg.grid.n_features)
    field = NeuralField(cfg, dataset.bounds, decoders)
    with torch.no_grad():
        field.grid.table.copy_(torch.load(run / "map.pt")["theta"])
    return field


def measure(protocol: str, field: NeuralField, dataset: SyntheticRoom) -> dict:
    t0 = time.perf_counter()
    scorer = Scorer(dataset, range(len(dataset)), EvalConfig(protocol=protocol))
    t1 = time.perf_counter()
    p = scorer.protocol
    raw = mesh_field(field, dataset.bounds, p.mesh_voxel, p.mask_fn if isinstance(p, FastProtocol) else None)
    t2 = time.perf_counter()
    mesh = raw if isinstance(p, FastProtocol) else scorer.cull(raw)  # fast masks at marching cubes instead
    t3 = time.perf_counter()
    metrics = scorer.metrics(mesh)
    t4 = time.perf_counter()
    return {
        "protocol": protocol,
        "mesh_voxel": p.mesh_voxel,
        "culling_frames": len(p.frames),
        "virtual_cameras": len(getattr(p, "virtual_poses", ())),
        "setup_s": round(t1 - t0, 1),
        "mesh_s": round(t2 - t1, 1),
        "cull_s": round(t3 - t2, 1),
        "metrics_s": round(t4 - t3, 1),
        "per_map_s": round(t4 - t1, 1),
        "faces_meshed": len(raw.faces),
        "faces_scored": len(mesh.faces),
        "gt_faces_scored": len(scorer.gt.faces),
        **{k: round(v, 3) for k, v in metrics.items()},
    }


def main(
    run: Path = typer.Argument(..., help="udon map output folder (map.pt, config.json)"),
    protocols: str = typer.Option("fast,nice-slam,coslam", "--protocols"),
    threads: int = typer.Option(2, "--threads"),
) -> None:
    """CPU cost and scores of the evaluation protocols on one trained map (module doc)."""
    torch.set_num_threads(threads)
    dataset = SyntheticRoom()
    field = load_field(run, dataset)
    for protocol in protocols.split(","):
        print(json.dumps(measure(protocol.strip(), field, dataset)), flush=True)


if __name__ == "__main__":
    typer.run(main)
