"""The codec's share of an agent's iteration, next to the real mapping round; prints one JSON object.

Run: ``.venv/bin/python benchmarks/bench_codec_share.py`` (cpu profile: ``--rays 512 -B 5``, the default; the
issue's defaults: ``--rays 2048 -B 10``). About 30 s at the defaults on a 2-core machine (8 settings, 50 rounds).

Share (issue 5), per agent per round::

    share = CPU(encode every map message the agent sends + decode every map message it receives + its acks)
            / CPU(the agent's mapping round: UdonAgent.local_step, B primal steps)

Agent 0 of a 3-agent team (complete graph, 2 peers) maps its share of the default synthetic room with the real
:class:`Mapper` and :class:`UdonAgent` (default map: 16 levels, 2^16-row tables, 818688 x 2 parameters). Every
round, as in ``udon sim``, through the peer protocol both drivers run (``udon_mesh.exchange.PeerProtocol``): its
map is coded once and each peer gets the entries it is owed (with ``--budget``: the highest-priority ones that fit,
Eq. 5 shares as for UDON), each message crosses a link that delivers a share ``--success`` of what it is offered
and the peer decodes it through the plausibility screen both drivers apply (``Bounds``, the default ``[bounds]``);
each peer acks every round over a link of the same success rate. Deliveries are evenly spaced (every
1/success-th offer, the four links staggered) rather than drawn, so a window of a few dozen rounds already holds
the long-run number of deliveries. By symmetry the peers' decodes of agent 0's messages stand for what agent 0
decodes from them (same map sizes, same link), so "decode" sums the decodes of that round's delivered messages and
"ack" the peers' two acks plus agent 0 taking the delivered ones. Rounds before ``--warmup`` are not counted
(early maps change few entries); shares are sums over the counted rounds (a round with a delivery costs more than
the median round). CPU time is this process's (``time.process_time``) with ``--threads`` torch threads (default 1,
so mapping and codec are each one core's work); wall times and the load average are printed alongside.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import torch
import typer

from transport.codec import Codec, CodecConfig
from transport.messages import MapMessage
from udon_mesh.config import MapConfig
from udon_mesh.consensus.config import ConsensusConfig
from udon_mesh.consensus.factory import make_agent
from udon_mesh.data.registry import open_dataset
from udon_mesh.data.splits import SplitConfig, agent_frames
from udon_mesh.exchange import CONTROL, MAP, Bounds, PeerProtocol, Weights
from udon_mesh.exchange.bounds import BoundsConfig
from udon_mesh.optim.mapper import Mapper

KEY = b"benchmark-team-key-0123456789abcdef"
PEERS = (1, 2)
# link -> phase: at 5% peer 1 gets maps in rounds 5, 25, 45, ... and its acks arrive 5 rounds later; peer 2: 15, 35, ...
PHASES = {("map", 1): 0.75, ("ack", 1): 0.5, ("map", 2): 0.25, ("ack", 2): 0.0}


def delivers(success: float, r: int, phase: float) -> bool:
    """Whether the link's offer of round ``r`` arrives: evenly spaced, a share ``success`` of all offers."""
    return success > 0 and np.floor(r * success + phase) > np.floor((r - 1) * success + phase)


def timed(fn):
    """(result, CPU ms of this process, wall ms)."""
    cpu, wall = time.process_time(), time.perf_counter()
    out = fn()
    return out, (time.process_time() - cpu) * 1e3, (time.perf_counter() - wall) * 1e3


class Team:
    """Agent 0's peer protocol and its two peers' for one quantize mode, link success rate and budget."""

    def __init__(
        self,
        quantize: str,
        success: float,
        budget: int | None,
        initial: MapMessage,
        weights: Weights,
        bounds: Callable[[], Bounds],
    ):
        cfg = CodecConfig(quantize=quantize)
        self.quantize, self.success, self.budget = quantize, success, budget
        self.me = PeerProtocol(Codec(cfg, KEY, 0), initial, lambda peer: budget, weights, bounds())
        self.peers = {j: PeerProtocol(Codec(cfg, KEY, j), initial, bounds=bounds()) for j in PEERS}
        self.rows: list[dict] = []  # one per counted round

    def round(self, msg: MapMessage, delivered: dict, count: bool) -> None:
        """Send ``msg`` to both peers, deliver and decode, ack; ``delivered[(kind, j)]``: link draws."""
        row = {
            "encode_cpu": 0.0,
            "decode_cpu": 0.0,
            "ack_cpu": 0.0,
            "encode_wall": 0.0,
            "decode_wall": 0.0,
            "decoded": 0,
            "bytes": [],
            "entries": [],
            "owed": [],
        }
        before = {j: self.me.peer(j).entries_sent for j in PEERS}
        out, row["encode_cpu"], row["encode_wall"] = timed(lambda: self.me.maps(msg, PEERS))
        for item in out:
            stats = self.me.peer(item.peer)
            row["bytes"].append(len(item.data))
            row["entries"].append(stats.entries_sent - before[item.peer])
            row["owed"].append(stats.entries_owed)
            if delivered[("map", item.peer)]:
                got, cpu, wall = timed(lambda: self.peers[item.peer].receive(0, MAP, item.data, 0.0))
                assert got.message is not None, got.rejection
                row["decode_cpu"] += cpu
                row["decode_wall"] += wall
                row["decoded"] += 1
        for j in PEERS:  # every peer acks what it holds, every round
            acks, cpu, _ = timed(lambda: self.peers[j].acks([0]))
            row["ack_cpu"] += cpu
            for ack in acks:
                if delivered[("ack", j)]:
                    _, cpu, _ = timed(lambda: self.me.receive(j, CONTROL, ack.data, 0.0))
                    row["ack_cpu"] += cpu
        if count:
            self.rows.append(row)

    def summary(self, mapping_cpu: list[float]) -> dict:
        rows = self.rows
        codec = [r["encode_cpu"] + r["decode_cpu"] + r["ack_cpu"] for r in rows]
        decodes = [r["decode_cpu"] / r["decoded"] for r in rows if r["decoded"]]
        return {
            "quantize": self.quantize,
            "success": self.success,
            "budget_bytes": self.budget,
            "share": round(sum(codec) / sum(mapping_cpu), 4),
            "share_of_median_round": round(statistics.median(codec) / statistics.median(mapping_cpu), 4),
            "encode_cpu_ms_per_round": round(statistics.mean(r["encode_cpu"] for r in rows), 2),
            "decode_cpu_ms_per_round": round(statistics.mean(r["decode_cpu"] for r in rows), 2),
            "ack_cpu_ms_per_round": round(statistics.mean(r["ack_cpu"] for r in rows), 2),
            "encode_wall_ms_per_round": round(statistics.mean(r["encode_wall"] for r in rows), 2),
            "decode_cpu_ms_per_message": round(statistics.median(decodes), 2) if decodes else None,
            "decoded_per_round": round(statistics.mean(r["decoded"] for r in rows), 2),
            "median_message_bytes": int(statistics.median(b for r in rows for b in r["bytes"])),
            "median_entries_owed": int(statistics.median(o for r in rows for o in r["owed"])),
            "median_entries_sent": int(statistics.median(e for r in rows for e in r["entries"])),
        }


def main(
    rays: int = typer.Option(512, "--rays", help="rays per primal step (cpu profile; the default: 2048)"),
    primal_steps: int = typer.Option(5, "-B", "--primal-steps", help="B, primal steps per round"),
    rounds: int = typer.Option(50, "--rounds", help="rounds run (agent 0 has 100 frames)"),
    warmup: int = typer.Option(30, "--warmup", help="first rounds not counted"),
    success: list[float] = typer.Option([0.05, 1.0], "--success", help="link success rates (repeatable)"),
    modes: list[str] = typer.Option(["lattice", "none"], "--modes", help="quantize modes (repeatable)"),
    budget: list[int] = typer.Option([0, 64_000], "--budget", help="bytes per map message (0: unlimited; repeatable)"),
    threads: int = typer.Option(1, "--threads", help="torch threads of the mapping round"),
) -> None:
    """The codec's share of an agent's iteration, next to the real mapping round (module doc)."""
    torch.set_num_threads(threads)

    dataset = open_dataset("synthetic-room")
    frames = agent_frames(len(dataset), 3, 0, SplitConfig())
    mapper = Mapper(
        replace(MapConfig(), mapper=replace(MapConfig().mapper, rays_per_step=rays)), dataset.bounds, grid_seed=0
    )
    agent = make_agent("udon", 0, mapper, ConsensusConfig(primal_steps=primal_steps))
    initial = MapMessage(0, 0, mapper.theta.detach().clone(), mapper.counters.clone())
    weights = Weights(*agent.cfg.weight_bounds)  # UDON weighs by uncertainty: the budget's Eq. (5) priority

    def bounds() -> Bounds:  # what both drivers screen every arriving map with (udon sim, udon-agent)
        return Bounds.for_optimiser(BoundsConfig(), mapper.cfg.mapper, primal_steps)

    teams = [Team(q, p, b or None, initial, weights, bounds) for p in success for b in budget for q in modes]
    mapping_cpu, mapping_wall = [], []
    for r in range(rounds):
        count = r >= warmup
        if r > 0:  # round 0: the map is still the initial one, which every peer holds (as udon sim)
            msg = agent.make_message(PEERS[0])
            for team in teams:
                team.round(
                    msg, {(kind, j): delivers(team.success, r, phase) for (kind, j), phase in PHASES.items()}, count
                )
        mapper.add_frame(dataset[frames[r % len(frames)]])
        _, cpu, wall = timed(agent.local_step)
        if count:
            mapping_cpu.append(cpu)
            mapping_wall.append(wall)
    print(
        json.dumps(
            {
                "definition": "per agent per round: CPU(encode sent + decode received + acks) / CPU(local_step, B steps)",
                "map": {"rows": int(mapper.theta.shape[0]), "features": int(mapper.theta.shape[1])},
                "rays": rays,
                "B": primal_steps,
                "rounds": rounds,
                "warmup": warmup,
                "mapping_cpu_ms_per_round": round(statistics.median(mapping_cpu), 1),
                "mapping_wall_ms_per_round": round(statistics.median(mapping_wall), 1),
                "results": [team.summary(mapping_cpu) for team in teams],
                "machine": {
                    "cpu_count": os.cpu_count(),
                    "platform": platform.platform(),
                    "load_average": [round(x, 2) for x in os.getloadavg()],
                    "threads": threads,
                },
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    typer.run(main)
