"""`udon map`: train one agent's map on a frame range and write its mesh and metrics."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from udon_mesh.cli.common import ProgressLog
from udon_mesh.config import MapConfig
from udon_mesh.data.frame import RGBDDataset
from udon_mesh.errors import UdonError
from udon_mesh.evaluation.evaluate import EvalConfig, evaluate_field
from udon_mesh.evaluation.meshing import save_ply
from udon_mesh.optim.mapper import Mapper
from udon_mesh.optim.train import map_frames


@dataclass(frozen=True)
class MapRunConfig:
    """One single-agent mapping run."""

    dataset: str = "synthetic-room"  # dataset name (agents.toml), a folder, or the built-in synthetic-room
    out: str = "runs/map"  # output folder for mesh.ply, map.pt and metrics.json
    frames: str | None = None  # frame range A:B (B exclusive); unset: every frame
    stride: int = 1  # use every k-th frame of the range
    steps_per_frame: int = 10  # primal steps per streamed frame (the single-agent counterpart of B)
    final_steps: int = 0  # extra steps over the keyframe rays after the last frame
    threads: int = 2  # torch CPU threads
    config_path: str | None = None  # agents.toml
    kind: str | None = None  # layout of a dataset folder; unset: detected
    downscale: float | None = None  # shrink images and intrinsics by this factor (e.g. 4 for real data on CPU)
    map: MapConfig = field(default_factory=MapConfig)  # the map and its training
    eval: EvalConfig = field(default_factory=EvalConfig)  # how the map is meshed and scored


def parse_frames(spec: str | None, n: int, stride: int = 1) -> list[int]:
    """ "A:B" -> frame indices A..B-1 (clipped to the dataset), every ``stride``-th; None -> all frames."""
    if stride < 1:
        raise UdonError(f"--stride must be >= 1, got {stride}")
    if spec is None:
        idx = list(range(n))
    else:
        parts = spec.split(":")
        if len(parts) != 2:
            raise UdonError(f"--frames must look like A:B (e.g. 0:100), got {spec!r}")
        try:
            a = int(parts[0]) if parts[0] else 0
            b = int(parts[1]) if parts[1] else n
        except ValueError:
            raise UdonError(f"--frames must look like A:B with integers, got {spec!r}") from None
        idx = list(range(n))[a:b]
    idx = idx[::stride]
    if not idx:
        raise UdonError(f"frame range {spec!r} selects no frames (the dataset has {n}); pick A:B with A < B <= {n}")
    return idx


def run(cfg: MapRunConfig, dataset: RGBDDataset, progress: bool = True) -> dict:
    """Map ``dataset`` frames per ``cfg``; write mesh.ply, map.pt (theta, counters), metrics.json, config.json."""
    torch.set_num_threads(cfg.threads)
    indices = parse_frames(cfg.frames, len(dataset), cfg.stride)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    mapper = Mapper(cfg.map, dataset.bounds)
    start = time.time()
    with ProgressLog("mapping") as bar:

        def on_step(step: int, total: int, stats: dict[str, float]) -> None:
            if step % 10 == 0 or step == total:
                bar.update(step, total, f"loss {stats['reconstruction']:.4f}")

        map_frames(mapper, dataset, indices, cfg.steps_per_frame, cfg.final_steps, on_step if progress else None)
    train_s = time.time() - start
    mesh, metrics = evaluate_field(mapper.field, dataset, indices, cfg.eval)
    save_ply(mesh, out / "mesh.ply")
    torch.save({"theta": mapper.theta.detach().cpu(), "counters": mapper.counters.cpu()}, out / "map.pt")
    result = {
        **(metrics or {"artifacts_cm": None, "holes_cm": None, "completion_ratio": None}),
        "iterations": mapper.steps,
        "frames": len(indices),
        "wall_s": round(time.time() - start, 2),
        "train_s": round(train_s, 2),
        "ms_per_iteration": round(1000 * train_s / max(1, mapper.steps), 2),
        "has_ground_truth": metrics is not None,
        "protocol": cfg.eval.protocol,
    }
    (out / "metrics.json").write_text(json.dumps(result, indent=2) + "\n")
    (out / "config.json").write_text(json.dumps(asdict(cfg), indent=2) + "\n")
    return result
