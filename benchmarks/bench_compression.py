"""Map-message sizes of every codec scheme on real maps, and what the lossy schemes do to the map; prints JSON.

Run: ``.venv/bin/python benchmarks/bench_compression.py`` (about 10 minutes on one busy core; the smallest run,
``--frames 6 --steps-per-frame 1 --targets 6 --distances 1 --distances 5 --schemes none --schemes lattice:0.2:32
--eval-samples 20000``, takes about two; the list options take one value each and repeat).

1. Train: one agent's share of the default synthetic room (agent 0 of 3, its first ``--frames`` frames) with the
   real :class:`Mapper`, ``--steps-per-frame`` primal steps per frame (one round = one frame, as in ``udon sim``),
   ``--rays`` rays per step, default grid. theta/counters are saved at the rounds the measurements need
   (cached in ``--cache``; a second run skips the training).
2. Sizes: for every scheme, the encoded bytes of version T's unbudgeted message to a peer that holds version
   T - k and acked it (the entries whose codes changed since), for k in ``--distances``, and of the whole-map
   message to a peer that holds only the initial map (``vs_version_0``: no ack ever arrived); encode and decode
   CPU ms. ``raw`` = P * F * 4 bytes of theta + P * F * 4 bytes of counters (what RAMEN/UDON's code sends);
   every ratio is raw / message bytes.
3. Quality: the map of the last round decoded through each lossy scheme, its error against the exact map (max,
   RMS, the documented bound), and the map meshed and scored like ``udon sim`` (Scorer on the agent's frames,
   mesh voxel 0.04 m, ``--eval-samples`` samples) next to the exact map: ``completion_ratio_change``.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import statistics
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch
import typer

from transport.codec import Codec, CodecConfig, MapReceiver, MapSender
from transport.messages import MapMessage
from udon_mesh.config import MapConfig
from udon_mesh.data.registry import open_dataset
from udon_mesh.data.splits import SplitConfig, agent_frames
from udon_mesh.evaluation.evaluate import EvalConfig, Scorer
from udon_mesh.map.decoders import default_decoder_path, load_decoders
from udon_mesh.map.field import NeuralField
from udon_mesh.optim.mapper import Mapper

KEY = b"benchmark-team-key-0123456789abcdef"
METRICS = ("artifacts_cm", "holes_cm", "completion_ratio")
SCHEMES = [  # the default --schemes: codings, lattice steps and counter steps
    "none",
    "fp16",
    "lattice:0.05:1",
    "lattice:0.1:1",
    "lattice:0.1:16",
    "lattice:0.2:16",
    "lattice:0.2:32",
    "lattice:0.3:32",
]


def map_config(rays: int) -> MapConfig:
    base = MapConfig()
    return replace(base, mapper=replace(base.mapper, rays_per_step=rays))


def train(dataset, frames: list[int], rounds: list[int], steps_per_frame: int, rays: int, cache: Path) -> dict:
    """Train and return ``{"snapshots": {round: (theta, counters)}, "theta0", "step_ms", ...}`` (cached)."""
    key = json.dumps(
        {
            "frames": frames,
            "B": steps_per_frame,
            "rays": rays,
            "decoders": hashlib.sha1(default_decoder_path().read_bytes()).hexdigest(),
        },
        sort_keys=True,
    )
    path = Path(cache) / f"maps-{hashlib.sha1(key.encode()).hexdigest()[:12]}.npz"
    if path.is_file():
        z = np.load(path)
        if all(f"theta_{r}" in z for r in rounds):
            snaps = {r: (z[f"theta_{r}"], z[f"counters_{r}"]) for r in rounds}
            return {"snapshots": snaps, "theta0": z["theta0"], "step_ms": float(z["step_ms"]), "cached": str(path)}
    mapper = Mapper(map_config(rays), dataset.bounds, grid_seed=0)  # the team's common initial map
    theta0 = mapper.theta.detach().numpy().copy()
    snaps, spent, steps = {}, 0.0, 0
    for r, frame in enumerate(frames, start=1):
        mapper.add_frame(dataset[frame])
        start = time.perf_counter()
        for _ in range(steps_per_frame):
            mapper.primal_step(None)
        spent += time.perf_counter() - start
        steps += steps_per_frame
        if r in rounds:
            snaps[r] = (mapper.theta.detach().numpy().copy(), mapper.counters.numpy().copy())
    step_ms = 1e3 * spent / steps
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {f"{n}_{r}": a for r, (t, c) in snaps.items() for n, a in (("theta", t), ("counters", c))}
    np.savez(path, theta0=theta0, step_ms=step_ms, **arrays)
    return {"snapshots": snaps, "theta0": theta0, "step_ms": step_ms, "cached": None}


def parse_scheme(text: str) -> tuple[str, CodecConfig]:
    """ "none" | "fp16" | "lattice:STEP[:COUNTER_STEP]" (counter step 1 = exact counters)."""
    mode, *params = text.split(":")
    if mode != "lattice":
        return text, CodecConfig(quantize=mode)
    step, cstep = float(params[0]), int(params[1]) if len(params) > 1 else 1
    return text, CodecConfig(quantize="lattice", lattice_step=step, counter_step=cstep)


def message(version: int, theta: np.ndarray, counters: np.ndarray) -> MapMessage:
    return MapMessage(1, version, torch.from_numpy(theta.copy()), torch.from_numpy(counters.copy()))


def cpu_ms(fn):
    """(result, CPU ms of this process, wall ms): CPU time is the steadier number on a shared machine."""
    cpu, wall = time.process_time(), time.perf_counter()
    out = fn()
    return out, (time.process_time() - cpu) * 1e3, (time.perf_counter() - wall) * 1e3


def measure_message(cfg: CodecConfig, initial: MapMessage, held: tuple | None, target: tuple) -> dict:
    """Bytes of ``target``'s (version, theta, counters) unbudgeted message to a peer that holds ``held`` and acked
    it (None: it holds only the initial map), the entries sent, CPU ms, and the map the peer then holds."""
    cs = Codec(cfg, KEY, 1)
    sender, receiver = MapSender(cs, initial), MapReceiver(Codec(cfg, KEY, 2), initial)
    if held is not None:
        sender.advance(message(*held))
        receiver.decode(sender.encode(2), sender=1)
        sender.on_ack(cs.open(receiver.ack_for(1), sender=2))
    data, enc, _ = cpu_ms(lambda: (sender.advance(message(*target)), sender.encode(2))[1])
    decoded, dec, _ = cpu_ms(lambda: receiver.decode(data, sender=1))
    return {
        "bytes": len(data),
        "nnz": sender.last_entries,
        "encode_cpu_ms": enc,
        "decode_cpu_ms": dec,
        "decoded": decoded,
    }


def error_stats(name: str, cfg: CodecConfig, theta0: np.ndarray, exact: tuple, decoded: MapMessage) -> dict:
    """How far the decoded map is from the exact one, next to the documented bound (docs/wire-format.md)."""
    t, c = exact
    q, qc = decoded.theta.numpy().astype(np.float64), decoded.counters.numpy().astype(np.int64)
    err = np.abs(q - t)
    out = {
        "theta_max_abs_error": float(err.max()),
        "theta_rms_error": float(np.sqrt(np.mean(err**2))),
        "counters_max_abs_error": int(np.abs(qc - c).max()),
    }
    d, t0 = np.abs(t.astype(np.float64) - theta0), np.abs(theta0.astype(np.float64))
    if cfg.quantize == "lattice":
        s = float(np.float32(cfg.lattice_step))
        bound = s / 2 + 2.0**-22 * (d + t0 + s)
        out.update(theta_bound=f"step/2 = {s / 2:g} (+ float32 rounding)", counters_bound=cfg.counter_step // 2)
    elif cfg.quantize == "fp16":
        bound = (2.0**-11 + 2.0**-23) * d + 2.0**-23 * np.abs(t) + 2.0**-24
        out.update(theta_bound="(2^-11 + 2^-23)|theta - theta0| + 2^-23|theta| + 2^-24", counters_bound=0)
    else:
        bound = np.zeros_like(err)
    out["worst_error_over_bound"] = float(np.max(err / np.maximum(bound, 1e-30))) if bound.any() else 0.0
    return out


def score(scorer: Scorer, field: NeuralField, theta: np.ndarray) -> dict:
    with torch.no_grad():
        field.grid.table.copy_(torch.from_numpy(np.ascontiguousarray(theta, np.float32)))
    _, m = scorer.score(field)
    return {k: round(float(m[k]), 3) for k in METRICS}


def message_sizes(
    cfg: CodecConfig, initial: MapMessage, snaps: dict, targets: list[int], distances: list[int], raw: int
) -> tuple[dict, MapMessage]:
    """Per distance ("k=K", and "vs_version_0" for the whole-map message) the bytes, ratio, changed share and CPU
    ms of each target version's message; and the last target's whole map as the peer decodes it."""
    size, last = snaps[max(targets)][0].size, max(targets)
    rows, decoded = {}, None
    for k in [*distances, 0]:
        per_target = []
        for t in targets:
            if 0 < t - k:
                r = measure_message(cfg, initial, None if k == 0 else (t - k, *snaps[t - k]), (t, *snaps[t]))
                per_target.append(r)
                if k == 0 and t == last:
                    decoded = r["decoded"]
        if not per_target:
            continue
        mean_bytes = statistics.mean(r["bytes"] for r in per_target)
        rows["vs_version_0" if k == 0 else f"k={k}"] = {
            "bytes": [r["bytes"] for r in per_target],
            "ratio": round(raw / mean_bytes, 1),
            "changed_share": [round(r["nnz"] / size, 3) for r in per_target],
            "encode_cpu_ms": [round(r["encode_cpu_ms"], 1) for r in per_target],
            "decode_cpu_ms": [round(r["decode_cpu_ms"], 1) for r in per_target],
        }
    return rows, decoded


def main(
    frames: int = typer.Option(100, "--frames", help="frames (= rounds) of agent 0's share to train on"),
    agents: int = typer.Option(3, "--agents", help="the team size whose share of the room is used"),
    steps_per_frame: int = typer.Option(10, "--steps-per-frame", help="B, primal steps per round"),
    rays: int = typer.Option(512, "--rays"),
    distances: list[int] = typer.Option(
        [1, 5, 20, 60], "--distances", help="k: the peer holds (and acked) version T - k (repeatable)"
    ),
    targets: list[int] = typer.Option([70, 100], "--targets", help="versions T measured (repeatable)"),
    scheme_texts: list[str] = typer.Option(
        SCHEMES, "--schemes", help='"none", "fp16", "lattice:STEP[:COUNTER_STEP]" (repeatable)'
    ),
    eval_samples: int = typer.Option(100_000, "--eval-samples", help="Scorer samples of the meshed maps"),
    cache: Path = typer.Option(Path("/tmp/udon-bench-compression"), "--cache", help="folder for the trained maps"),
    threads: int = typer.Option(1, "--threads"),
) -> None:
    """Map-message sizes of every codec scheme on real maps, and what the lossy schemes do (module doc)."""
    torch.set_num_threads(threads)
    dataset = open_dataset("synthetic-room")
    share = agent_frames(len(dataset), agents, 0, SplitConfig())[:frames]
    last = max(targets)
    held = {t - k for t in targets for k in distances if t - k > 0}
    start = time.perf_counter()
    trained = train(dataset, share, sorted(held | set(targets)), steps_per_frame, rays, cache)
    train_s = time.perf_counter() - start
    snaps, theta0 = trained["snapshots"], trained["theta0"]
    initial = MapMessage(1, 0, torch.from_numpy(theta0.copy()), torch.zeros(theta0.shape, dtype=torch.int32))
    raw = theta0.size * 8

    cfg_eval = EvalConfig(mesh_voxel=0.04, n_samples=eval_samples)
    scorer = Scorer(dataset, share, cfg_eval)
    cfg_map = map_config(rays)
    grid_dim = cfg_map.grid.n_levels * cfg_map.grid.n_features
    field = NeuralField(cfg_map, dataset.bounds, load_decoders(cfg_map.decoder, grid_dim))
    exact_scores = score(scorer, field, snaps[last][0])

    schemes = {}
    for text in scheme_texts:
        name, cfg = parse_scheme(text)
        rows, decoded = message_sizes(cfg, initial, snaps, targets, distances, raw)
        entry = {"messages": rows}
        if cfg.quantize != "none":
            entry["error"] = error_stats(name, cfg, theta0, snaps[last], decoded)
            entry["scores"] = score(scorer, field, decoded.theta.numpy())
            change = entry["scores"]["completion_ratio"] - exact_scores["completion_ratio"]
            entry["completion_ratio_change"] = round(change, 3)
        schemes[name] = entry
        print(json.dumps({name: {k: v["ratio"] for k, v in rows.items()}}), flush=True)

    print(
        json.dumps(
            {
                "map": {"rows": int(theta0.shape[0]), "features": int(theta0.shape[1]), "raw_bytes": raw},
                "training": {
                    "frames": len(share),
                    "steps_per_frame": steps_per_frame,
                    "rays": rays,
                    "wall_ms_per_primal_step": round(trained["step_ms"], 1),
                    "wall_s": round(train_s, 1),
                    "cached": trained["cached"],
                },
                "targets": targets,
                "exact_map_scores": exact_scores,
                "schemes": schemes,
                "machine": {
                    "cpu_count": os.cpu_count(),
                    "platform": platform.platform(),
                    "load_1min": os.getloadavg()[0],
                    "threads": threads,
                },
                "config": {"eval": asdict(cfg_eval)},
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    typer.run(main)
