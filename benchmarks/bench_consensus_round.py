#!/usr/bin/env python
"""What UDON's consensus terms add to a round: ms per round on the default map, by silent_edges and peers.

    python benchmarks/bench_consensus_round.py [--peers 2,7] [--rounds 5] [--threads 2]

One agent (the default map and batch, a few keyframes of the default scene) runs rounds of B = 1 primal step:
with nobody heard under "drop" (no consensus term: the step alone), with every peer's message fresh (the dual
updates of Eq. 6 and the Eq. 7 term, the same under both settings), and under "anchor" with every peer silent
(the Eq. 7 quadratic terms rebuilt each round from the peers' last messages). The overhead of a term is its
round time minus the step alone; a round of UDON's B = 10 steps pays it once. Prints JSON.
"""

from __future__ import annotations

import json
import os
import statistics
import time

import torch
import typer

from transport.messages import MapMessage
from udon_mesh.config import MapConfig
from udon_mesh.consensus.config import ConsensusConfig
from udon_mesh.consensus.factory import make_agent
from udon_mesh.data.synthetic import SyntheticRoom
from udon_mesh.optim.mapper import Mapper


def main(
    peers: str = typer.Option("2,7", "--peers", help="peer counts to time (3 and 8 agents: 2,7)"),
    rounds: int = typer.Option(5, "--rounds", help="timed rounds per case (median reported)"),
    threads: int = typer.Option(2, "--threads"),
) -> None:
    """Milliseconds per round of UDON's consensus terms, by silent_edges and peers (module doc)."""
    try:
        peer_counts = [int(x) for x in peers.split(",")]
    except ValueError:
        raise typer.BadParameter(
            f"comma-separated peer counts, e.g. 2,7; got {peers!r}", param_hint="--peers"
        ) from None
    torch.set_num_threads(threads)
    ds = SyntheticRoom()
    cfg = MapConfig()
    mapper = Mapper(cfg, ds.bounds)
    for i in range(0, 50, 5):  # a few keyframes, as mid-run
        mapper.add_frame(ds[i])
    for _ in range(5):  # warm-up: kernel load, allocator; the counters get non-zero entries
        mapper.primal_step(None)
    g = torch.Generator().manual_seed(0)
    theta0, u0 = mapper.theta.detach().clone(), mapper.counters.clone()

    def peer_message(j: int, version: int) -> MapMessage:  # a plausible peer map: ours, perturbed
        theta = theta0 + 0.01 * torch.randn(theta0.shape, generator=g)
        return MapMessage(j, version, theta, u0 + torch.randint(0, 3, u0.shape, generator=g, dtype=u0.dtype))

    def timed(agent, deliver) -> float:
        times = []
        for _ in range(rounds):
            deliver(agent)
            t = time.perf_counter()
            agent.local_step()
            times.append(1000 * (time.perf_counter() - t))
        return statistics.median(times)

    out: dict = {
        "rows": [],
        "grid_rows": int(theta0.shape[0]),
        "rays_per_step": cfg.mapper.rays_per_step,
        "threads": threads,
    }
    alone = timed(make_agent("udon", 0, mapper, ConsensusConfig(primal_steps=1, silent_edges="drop")), lambda a: None)
    out["step_alone_ms"] = round(alone, 1)
    for n in peer_counts:
        msgs = [peer_message(j, 1) for j in range(1, n + 1)]
        row = {"peers": n}
        for mode in ("drop", "anchor"):
            agent = make_agent("udon", 0, mapper, ConsensusConfig(primal_steps=1, silent_edges=mode))
            version = iter(range(1, 10**6))

            def fresh(a, msgs=msgs, version=version) -> None:
                v = next(version)
                for m in msgs:
                    a.receive(m.sender, MapMessage(m.sender, v, m.theta, m.counters))

            row[f"{mode}_all_heard_ms"] = round(timed(agent, fresh), 1)
            if mode == "anchor":
                row["anchor_all_silent_ms"] = round(timed(agent, lambda a: None), 1)
        row["anchor_silent_overhead_ms"] = round(row["anchor_all_silent_ms"] - alone, 1)
        row["heard_overhead_ms"] = round(row["drop_all_heard_ms"] - alone, 1)
        out["rows"].append(row)
    out["load_average_1min"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    typer.run(main)
