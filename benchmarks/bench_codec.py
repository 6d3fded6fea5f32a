"""Map-message sizes and codec speed on a synthetic hash grid of realistic size; prints one JSON object.

Run: ``.venv/bin/python benchmarks/bench_codec.py`` (defaults: 1.9M rows x 2 features laid out like the map's
HashGrid for the ScanNet scene0000 bounds at 0.02 m with 2^17-row levels, padded with hashed rows to --rows).
Each round a "camera box" touches the grid the way rendering does: a spatially coherent block of every dense
level and, through the hash, scattered rows of every hashed level (about --touch of all rows); touched values
move by N(0, 1e-2) and their counters grow by 1..8. Per coding (quantize none / fp16 / lattice): the message
of each version to a peer that acked the one before (what changed since), to a peer that acks every --lag versions,
and the snapshot (every entry that differs from the initial map); encode (owed entries + encode) and decode times
are medians over rounds after --warmup rounds, as wall-clock and as this process's CPU time (the second is steadier
on a shared machine). The loss simulation drops every map and every ack with the given probability.
``raw`` is theta + counters as plain float32 + int32 (P * F * 8 bytes); every ratio is raw / message bytes.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import time

import numpy as np
import torch
import typer
import zstandard

from transport.codec import Codec, CodecConfig, MapReceiver, MapSender
from transport.messages import MapMessage
from udon_mesh.config import GridConfig
from udon_mesh.data.frame import SceneBounds
from udon_mesh.map.hashgrid import HashGrid

SCANNET = SceneBounds(lo=(-0.1, -0.1, -0.3), hi=(8.6, 8.9, 3.3))  # agents.toml, ScanNet scene0000
KEY = b"benchmark-team-key-0123456789abcdef"


class SyntheticGrid:
    """Rows of a hash grid, level by level, and a touch pattern per round (see the module docstring)."""

    def __init__(self, rows: int, log2_table_size: int, seed: int):
        grid = HashGrid(GridConfig(log2_table_size=log2_table_size, backend="torch"), SCANNET, seed=seed)
        self.theta0 = grid.table.detach().numpy().copy()  # [P0, 2] the real initial map layout
        offsets = grid.level_offsets.tolist()
        self.levels = [(r, offsets[i], offsets[i + 1], i < grid.n_dense) for i, r in enumerate(grid.resolutions)]
        if rows > offsets[-1]:  # pad with hashed rows (more or finer levels) up to the requested size
            extra = np.random.default_rng(seed).uniform(-1e-4, 1e-4, (rows - offsets[-1], 2)).astype(np.float32)
            self.theta0 = np.concatenate([self.theta0, extra])
            self.levels.append((grid.resolutions[-1], offsets[-1], rows, False))
        self.rng = np.random.default_rng(seed + 1)

    @property
    def rows(self) -> int:
        return self.theta0.shape[0]

    def _touched(self, box_lo: np.ndarray, side: float) -> np.ndarray:
        """Rows touched by a box [box_lo, box_lo + side] (fractions of the scene extent, per axis)."""
        parts = []
        for res, start, end, dense in self.levels:
            lo = np.floor(box_lo * res).astype(int)
            hi = np.minimum(np.ceil((box_lo + side) * res).astype(int), res) + 1  # corners [lo, hi)
            if dense:
                s = res + 1
                x, y, z = np.meshgrid(*(np.arange(a, b) for a, b in zip(lo, hi)), indexing="ij")
                parts.append(start + (x + y * s + z * s * s).reshape(-1))
            else:  # hashed: the corners land on uniformly spread rows, with collisions
                corners = float(np.prod(hi - lo))
                share = 1.0 - np.exp(-corners / (end - start))
                parts.append(start + np.flatnonzero(self.rng.random(end - start) < share))
        return np.unique(np.concatenate(parts))

    def side_for(self, touch: float) -> float:
        """The box side (fraction of the extent) that touches about ``touch`` of all rows."""
        lo, hi = 0.01, 1.0
        for _ in range(20):
            mid = (lo + hi) / 2
            frac = self._touched(np.zeros(3), mid).size / self.rows
            lo, hi = (mid, hi) if frac < touch else (lo, mid)
        return (lo + hi) / 2

    def rounds(self, n: int, side: float):
        """Yield (version, theta [P, 2], counters [P, 2]) for versions 1..n."""
        theta, counters = self.theta0.copy(), np.zeros_like(self.theta0, dtype=np.int32)
        for version in range(1, n + 1):
            rows = self._touched(self.rng.uniform(0, 1 - side, 3), side)
            theta[rows] += self.rng.normal(0, 1e-2, (rows.size, 2)).astype(np.float32)
            counters[rows] += self.rng.integers(1, 9, (rows.size, 1), dtype=np.int32)
            yield version, theta.copy(), counters.copy(), rows.size / self.rows


def message(version: int, theta: np.ndarray, counters: np.ndarray) -> MapMessage:
    return MapMessage(1, version, torch.from_numpy(theta), torch.from_numpy(counters))


def timed(fn):
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn()
    return out, (time.perf_counter() - wall) * 1e3, (time.process_time() - cpu) * 1e3


def median(xs: list[float]) -> float:
    return round(statistics.median(xs), 2) if xs else float("nan")


def pair(cfg: CodecConfig, grid: SyntheticGrid) -> tuple[Codec, MapSender, MapMessage]:
    """Agent 1's codec and MapSender for the grid's initial map."""
    cs = Codec(cfg, KEY, 1)
    initial = message(0, grid.theta0, np.zeros_like(grid.theta0, dtype=np.int32))
    return cs, MapSender(cs, initial), initial


def measure_messages(grid: SyntheticGrid, versions: list, quantize: str, warmup: int, lag: int) -> dict:
    """Each version to a peer that acked the one before, to a peer that acks every ``lag`` versions, snapshot."""
    cfg = CodecConfig(quantize=quantize)
    cs, sender, initial = pair(cfg, grid)
    receiver = MapReceiver(Codec(cfg, KEY, 2), initial)
    lagging = MapReceiver(Codec(cfg, KEY, 3), initial)  # acks only every `lag` versions
    sizes, entries, lag_sizes, enc, dec, enc_cpu, dec_cpu = [], [], [], [], [], [], []
    for i, (version, theta, counters, _) in enumerate(versions):
        sender.advance(message(version, theta, counters))  # coded once per version, for every peer
        data, e_ms, e_cpu = timed(lambda: sender.encode(2))
        k = sender.last_entries
        _, d_ms, d_cpu = timed(lambda: receiver.decode(data, sender=1))
        sender.on_ack(cs.open(receiver.ack_for(1), sender=2))
        lag_data = sender.encode(3)
        lagging.decode(lag_data, sender=1)
        if version % lag == 0:
            sender.on_ack(cs.open(lagging.ack_for(1), sender=3))
        if i >= warmup:
            sizes.append(len(data))
            entries.append(k)
            enc.append(e_ms), dec.append(d_ms), enc_cpu.append(e_cpu), dec_cpu.append(d_cpu)
            if version % lag == 0:  # the shadow is at version - lag: everything since
                lag_sizes.append(len(lag_data))
    snap, s_enc, s_enc_cpu = timed(sender.encode_snapshot)
    fresh = MapReceiver(Codec(cfg, KEY, 4), initial)  # a receiver that holds only the initial map
    _, s_dec, s_dec_cpu = timed(lambda: fresh.decode(snap, sender=1))
    return {
        "message": {
            "bytes": int(statistics.median(sizes)),
            "entries": int(statistics.median(entries)),
            "encode_ms": median(enc),
            "decode_ms": median(dec),
            "encode_cpu_ms": median(enc_cpu),
            "decode_cpu_ms": median(dec_cpu),
        },
        f"message_{lag}_versions_since_ack": {"bytes": int(statistics.median(lag_sizes))} if lag_sizes else None,
        "snapshot": {
            "bytes": len(snap),
            "encode_ms": round(s_enc, 2),
            "decode_ms": round(s_dec, 2),
            "encode_cpu_ms": round(s_enc_cpu, 2),
            "decode_cpu_ms": round(s_dec_cpu, 2),
        },
    }


def measure_loss(grid: SyntheticGrid, versions: list, loss: float, seed: int) -> dict:
    """One sender, one receiver (default codec); every map and every ack is lost with probability ``loss``; the
    receiver acks every round. Then one more version crosses, and its ack: what is still owed after that."""
    cfg = CodecConfig()
    cs, sender, initial = pair(cfg, grid)
    receiver = MapReceiver(Codec(cfg, KEY, 2), initial)
    rng = np.random.default_rng(seed)
    sent = entries = delivered = 0
    for version, theta, counters, _ in versions:
        sender.advance(message(version, theta, counters))
        data = sender.encode(2)
        sent, entries = sent + len(data), entries + sender.last_entries
        if rng.random() >= loss:
            receiver.decode(data, sender=1)
            delivered += 1
        ack = receiver.ack_for(1)
        if ack is not None and rng.random() >= loss:
            sender.on_ack(cs.open(ack, sender=2))
    sender.advance(message(versions[-1][0] + 1, *versions[-1][1:3]))
    receiver.decode(sender.encode(2), sender=1)
    sender.on_ack(cs.open(receiver.ack_for(1), sender=2))
    n = len(versions)
    return {
        "loss": loss,
        "rounds": n,
        "delivered": delivered,
        "mean_bytes_sent": int(sent / n),
        "mean_entries_sent": int(entries / n),
        "owed_after_one_delivered_round": int(sender.owed(2).idx.size),
        "replica_equals_map_then": bool(np.array_equal(receiver.replica(1).theta.numpy().reshape(-1), sender.theta)),
    }


def main(
    rows: int = typer.Option(1_900_000, "--rows", help="P, rows of the table (x 2 features)"),
    log2_table_size: int = typer.Option(17, "--log2-table-size", help="rows of each hashed level, log2"),
    touch: float = typer.Option(0.10, "--touch", help="share of rows one round touches"),
    rounds: int = typer.Option(10, "--rounds", help="rounds measured after the warm-up"),
    warmup: int = typer.Option(3, "--warmup"),
    lag: int = typer.Option(5, "--lag", help="the lagging peer acks every this many versions"),
    loss: list[float] = typer.Option([0.0, 0.5, 0.9], "--loss", help="loss rates to simulate (repeatable)"),
    seed: int = typer.Option(0, "--seed"),
) -> None:
    """Map-message sizes and codec speed on a synthetic hash grid (module doc)."""
    grid = SyntheticGrid(rows, log2_table_size, seed)
    side = grid.side_for(touch)
    versions = list(grid.rounds(warmup + rounds, side))
    raw = grid.rows * 2 * 8
    _, theta, counters, _ = versions[-1]
    dense = np.concatenate(
        [
            theta.reshape(-1).view(np.uint8).reshape(-1, 4).T.reshape(-1),
            counters.reshape(-1).view(np.uint8).reshape(-1, 4).T.reshape(-1),
        ]
    ).tobytes()
    dense_zstd, z_ms, _ = timed(lambda: zstandard.ZstdCompressor(level=1).compress(dense))
    schemes: dict[str, dict] = {
        "raw": {"bytes": raw},
        "dense_zstd": {
            "bytes": len(dense_zstd),
            "encode_ms": round(z_ms, 2),
            "what": "theta + counters, byte planes, zstd level 1, every entry",
        },
    }
    for quantize, tag in (("none", "fp32"), ("fp16", "fp16"), ("lattice", "lattice")):
        for name, result in measure_messages(grid, versions, quantize, warmup, lag).items():
            if result is not None:
                schemes[f"{name}_{tag}"] = result
    for result in schemes.values():
        result["ratio"] = round(raw / result["bytes"], 1)
    simulated = [measure_loss(grid, versions, p, seed) for p in loss]
    print(
        json.dumps(
            {
                "rows": grid.rows,
                "features": 2,
                "levels": len(grid.levels),
                "touched_share_per_round": round(statistics.mean(v[3] for v in versions), 3),
                "schemes": schemes,
                "loss_simulation": simulated,
                "machine": {
                    "cpu_count": os.cpu_count(),
                    "platform": platform.platform(),
                    "load_1min": os.getloadavg()[0],
                },
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    typer.run(main)
