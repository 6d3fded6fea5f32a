"""`udon sim`: N agents in one process over a simulated lossy network (deterministic for a seed)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from udon_mesh.cli.common import CONFIG_OPTION, ProgressLog, default_config_path, user_errors
from udon_mesh.cli.map import parse_frames
from udon_mesh.config import map_config_with
from udon_mesh.consensus.config import ConsensusConfig
from udon_mesh.consensus.factory import METHODS
from udon_mesh.data.registry import open_dataset
from udon_mesh.data.splits import FrameSubset
from udon_mesh.errors import UdonError
from udon_mesh.evaluation.evaluate import EvalConfig
from udon_mesh.evaluation.tables import metrics_rich_table
from udon_mesh.sim.config import Partition, SimConfig
from udon_mesh.sim.run import simulate
from transport.link import parse_duration, parse_rate


def parse_edges(text: str | None) -> tuple[tuple[int, int], ...]:
    """ "0-1,1-2" -> ((0, 1), (1, 2))."""
    if not text:
        return ()
    try:
        return tuple(tuple(int(x) for x in pair.split("-")) for pair in text.split(","))  # type: ignore[misc]
    except ValueError:
        raise UdonError(f"--edges must look like 0-1,1-2, got {text!r}") from None


def parse_partitions(text: str | None) -> tuple[Partition, ...]:
    """ "2@100:200" -> agent 2 cut off from t=100 s to t=200 s (simulated); comma-separated."""
    if not text:
        return ()
    out = []
    for item in text.split(","):
        try:
            agent, span = item.split("@")
            a, b = span.split(":")
            out.append(Partition(int(agent), float(a), float(b)))
        except ValueError:
            raise UdonError(f"--partition must look like AGENT@START:END (e.g. 2@100:200), got {item!r}") from None
    return tuple(out)


def sim_command(
    method: str = typer.Option("udon", "--method", "-m", help=f"One of: {', '.join(METHODS)}."),
    agents: int = typer.Option(3, "--agents", "-n", help="Number of agents."),
    success_rate: float = typer.Option(0.01, "--success-rate", "-s", help="Per-attempt delivery probability of every edge (0.01 = 1%)."),
    rate: str = typer.Option(None, "--rate", help="Bandwidth cap per edge in bytes per simulated second, e.g. 200kB/s."),
    latency: str = typer.Option("0ms", "--latency", help="Added latency per message, e.g. 50ms."),
    symmetric_links: bool = typer.Option(False, "--symmetric-links", help="An edge's two directions deliver or "
                                         "lose a round's maps together (shared success draws; equal speeds, no "
                                         "--rate)."),
    schedule: str = typer.Option("sequential", "--schedule", help="Rounds at the same simulated time: sequential "
                                 "(one after the other by agent id, as the authors' driver: agent 1 already hears "
                                 "agent 0's map of this round) or synchronous (all send, then each receives and "
                                 "steps, Algorithm 1 read literally: both ends of an edge pair the same two maps)."),
    graph: str = typer.Option("complete", "--graph", help="complete, ring, line or edges (with --edges)."),
    edges: str = typer.Option(None, "--edges", help="Explicit undirected edges, e.g. 0-1,1-2."),
    partition: str = typer.Option(None, "--partition", help="Scheduled cut-offs AGENT@START:END in simulated seconds (1 round = 1 s)."),
    speeds: str = typer.Option(None, "--speeds", help="Rounds per simulated second per agent, e.g. 1,1,0.5."),
    extra_rounds: int = typer.Option(0, "--extra-rounds", help="Rounds after an agent's last frame."),
    dataset: str = typer.Option("synthetic-room", "--dataset", "-d", help="Dataset name (agents.toml), folder, or synthetic-room."),
    frames: str = typer.Option(None, "--frames", help="Frame range A:B of the dataset (B exclusive) that the team "
                               "shares out and is scored on. Default: every frame."),
    stride: int = typer.Option(1, "--stride", help="Use every k-th frame of the range."),
    downscale: float = typer.Option(None, "--downscale", help="Shrink images (e.g. 4 for real data on CPU)."),
    seed: int = typer.Option(0, "--seed", help="Seed of links, sampling and the initial map."),
    quantize: str = typer.Option("none", "--quantize", help="Map value coding on the wire: none (exact float32), "
                                  "fp16 (float16 of the change since the initial map) or lattice (initial map + 0.2 x integer, counters in steps of 32: the 20x setting; "
                                  "error bounds in docs/wire-format.md)."),
    rho: float = typer.Option(1e-4, "--rho", help="Consensus step size rho (UDON/RAMEN configs: 1e-4)."),
    primal_steps: int = typer.Option(10, "--primal-steps", "-B", help="Primal steps per round (B in Algorithm 1)."),
    silent_edges: str = typer.Option(ConsensusConfig.silent_edges, "--silent-edges", help="UDON only: anchor (ours) "
                                     "keeps an edge not heard this round in the primal objective by its quadratic "
                                     "term, built from the peer's last received map (in such a round every dual, the "
                                     "live edges' too, stays frozen and out of it); "
                                     "drop (the paper's Eq. 7) leaves it out."),
    matched_steps: bool = typer.Option(False, "--matched-steps", help="UDON only: an edge's dual step counts only "
                                       "when both ends took it for the same two maps (each end tells the other "
                                       "which steps it took; a step the peer did not take is undone). Needs "
                                       "--schedule synchronous."),
    rays: int = typer.Option(None, "--rays", help="Rays per primal step (default 2048)."),
    protocol: str = typer.Option("coslam", "--protocol", help="Evaluation protocol: coslam, nice-slam or fast "
                                 "(docs/evaluation.md)."),
    mesh_voxel: float = typer.Option(None, "--mesh-voxel", help="Marching-cubes voxel size in metres (default: the protocol's)."),
    decoders: Path = typer.Option(None, "--decoders", help="Decoder file (default: packaged)."),
    out: Path = typer.Option(Path("runs/sim"), "--out", "-o", help="Output folder."),
    no_report: bool = typer.Option(False, "--no-report", help="Skip report.md and its pictures."),
    config: Path = CONFIG_OPTION,
) -> None:
    """Simulate a team: per-edge lossy links, real codec bytes; writes metrics.json, losses.csv, meshes, report."""
    config_path = default_config_path(config)
    map_cfg = map_config_with(str(decoders) if decoders else None, rays)
    try:
        speed_values = tuple(float(s) for s in speeds.split(",")) if speeds else ()
    except ValueError:
        raise UdonError(f"--speeds must be comma-separated numbers, got {speeds!r}") from None
    cfg = SimConfig(
        method=method, n_agents=agents, success_rate=success_rate,
        rate_bytes_per_s=parse_rate(rate) if rate else None, latency_s=parse_duration(latency),
        symmetric_links=symmetric_links, schedule=schedule, graph=graph,
        edges=parse_edges(edges), partitions=parse_partitions(partition), speeds=speed_values,
        extra_rounds=extra_rounds, seed=seed, quantize=quantize,
        consensus=ConsensusConfig(rho=rho, primal_steps=primal_steps, silent_edges=silent_edges,
                                  matched_steps=matched_steps), map=map_cfg,
        eval=EvalConfig(protocol=protocol, mesh_voxel=mesh_voxel),
    )
    ds = open_dataset(dataset, config_path=config_path, downscale=downscale)
    if frames is not None or stride != 1:
        ds = FrameSubset(ds, parse_frames(frames, len(ds), stride))
    with ProgressLog(f"sim {method}") as bar:
        metrics = simulate(cfg, ds, out, progress=lambda d, t: bar.update(d, t, "rounds"), write_report=not no_report)
    rows = {f"agent {i}": m for i, m in enumerate(metrics["per_agent"])}
    rows["mean"] = metrics["mean"]
    if agents > 1 and method != "centralized":
        rows["fused"] = metrics["fused"]
    Console().print(metrics_rich_table(rows, name_header="Map", title=f"{method}, {agents} agents, {100 * success_rate:g}% success",
                                       protocol=cfg.eval.protocol))
    Console().print(
        f"messages {metrics['messages_delivered']}/{metrics['messages_sent']} delivered, "
        f"{metrics['bytes_sent'] / 1e6:.2f} MB sent ({metrics['compression_vs_raw_fp32']}x smaller than raw fp32)\n"
        f"results: {out / 'metrics.json'}"
    )


def register(app: typer.Typer) -> None:
    app.command("sim")(user_errors(sim_command))
