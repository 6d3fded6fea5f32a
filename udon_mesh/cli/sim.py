"""`udon sim`: N agents in one process over a simulated lossy network (deterministic for a seed)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.markup import escape

from transport.link import parse_duration, parse_rate, parse_size
from udon_mesh.cli.common import CONFIG_OPTION, ProgressLog, default_config_path, user_errors
from udon_mesh.cli.map import parse_frames
from udon_mesh.cli.options import ConfigOptions, Opt
from udon_mesh.consensus.factory import METHODS
from udon_mesh.data.registry import open_dataset
from udon_mesh.data.splits import FrameSubset
from udon_mesh.errors import UdonError
from udon_mesh.evaluation.tables import metrics_rich_table
from udon_mesh.exchange.carried import budget_warning
from udon_mesh.sim.config import Partition, SimConfig
from udon_mesh.sim.run import simulate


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


def parse_speeds(text: str) -> tuple[float, ...]:
    """ "1,1,0.5" -> (1.0, 1.0, 0.5)."""
    try:
        return tuple(float(x) for x in text.split(","))
    except ValueError:
        raise UdonError(f"--speeds must be comma-separated numbers, got {text!r}") from None


SIM_OPTIONS = ConfigOptions(
    SimConfig,
    {
        "method": Opt("--method", "-m", help=f"Consensus method: {', '.join(METHODS)}."),
        "n_agents": Opt("--agents", "-n"),
        "success_rate": Opt("--success-rate", "-s"),
        "rate_bytes_per_s": Opt(
            "--rate",
            parse=parse_rate,
            help="Bandwidth cap per edge, e.g. 200kB/s (per simulated second; default unlimited).",
        ),
        "latency_s": Opt("--latency", parse=parse_duration, help="Added latency per message, e.g. 50ms."),
        "map_budget": Opt(
            "--budget",
            parse=parse_size,
            help="Bytes per map message on every edge, e.g. 64kB, filled with "
            "the most useful entries first (default: 80 % of what --rate carries in a round, else "
            "unlimited).",
        ),
        "symmetric_links": Opt("--symmetric-links"),
        "schedule": Opt("--schedule"),
        "graph": Opt("--graph"),
        "edges": Opt("--edges", parse=parse_edges, help="Undirected edges for --graph edges, e.g. 0-1,1-2."),
        "partitions": Opt(
            "--partition",
            parse=parse_partitions,
            help="Scheduled cut-offs AGENT@START:END in simulated seconds (1 round = 1 s), comma-separated.",
        ),
        "speeds": Opt("--speeds", parse=parse_speeds, help="Rounds per simulated second per agent, e.g. 1,1,0.5."),
        "extra_rounds": Opt("--extra-rounds"),
        "frames_per_round": Opt("--frames-per-round"),
        "first_round_steps": Opt("--first-round-steps"),
        "seed": Opt("--seed"),
        "quantize": Opt("--quantize"),
        "consensus.rho": Opt("--rho"),
        "consensus.primal_steps": Opt("--primal-steps", "-B"),
        "consensus.silent_edges": Opt("--silent-edges"),
        "map.mapper.rays_per_step": Opt("--rays"),
        "map.decoder.path": Opt("--decoders"),
        "eval.protocol": Opt("--protocol"),
        "eval.mesh_voxel": Opt("--mesh-voxel"),
    },
)


@SIM_OPTIONS.command
def sim_command(
    cfg: SimConfig,
    dataset: str = typer.Option(
        "synthetic-room", "--dataset", "-d", help="Dataset name (agents.toml), folder, or synthetic-room."
    ),
    frames: str = typer.Option(
        None,
        "--frames",
        help="Frame range A:B of the dataset (B exclusive) that the team "
        "shares out and is scored on. Default: every frame.",
    ),
    stride: int = typer.Option(1, "--stride", help="Use every k-th frame of the range."),
    downscale: float = typer.Option(None, "--downscale", help="Shrink images (e.g. 4 for real data on CPU)."),
    out: Path = typer.Option(Path("runs/sim"), "--out", "-o", help="Output folder."),
    no_report: bool = typer.Option(False, "--no-report", help="Skip report.md and its pictures."),
    config: Path = CONFIG_OPTION,
) -> None:
    """Simulate a team: per-edge lossy links, real codec bytes; writes metrics.json, losses.csv, meshes, report."""
    config_path = default_config_path(config)
    ds = open_dataset(dataset, config_path=config_path, downscale=downscale)
    if frames is not None or stride != 1:
        ds = FrameSubset(ds, parse_frames(frames, len(ds), stride))
    method, agents, success_rate = cfg.method, cfg.n_agents, cfg.success_rate
    fastest = max(cfg.speeds or (1.0,))  # the shortest round carries the least
    if warning := budget_warning(cfg.map_budget, cfg.rate_bytes_per_s, 1.0 / fastest):
        Console(stderr=True).print(f"[yellow]warning:[/] {escape(warning)}")
    with ProgressLog(f"sim {method}") as bar:
        metrics = simulate(cfg, ds, out, progress=lambda d, t: bar.update(d, t, "rounds"), write_report=not no_report)
    rows = {f"agent {i}": m for i, m in enumerate(metrics["per_agent"])}
    rows["mean"] = metrics["mean"]
    if agents > 1 and method != "centralized":
        rows["fused"] = metrics["fused"]
    Console().print(
        metrics_rich_table(
            rows,
            name_header="Map",
            title=f"{method}, {agents} agents, {100 * success_rate:g}% success",
            protocol=cfg.eval.protocol,
        )
    )
    Console().print(
        f"messages {metrics['messages_delivered']}/{metrics['messages_sent']} delivered, "
        f"{metrics['bytes_sent'] / 1e6:.2f} MB sent ({metrics['compression_vs_raw_fp32']}x smaller than raw fp32)\n"
        f"results: {out / 'metrics.json'}"
    )
    for note in metrics["link_notes"]:
        Console().print(f"[yellow]note:[/] {escape(note)}")


def register(app: typer.Typer) -> None:
    app.command("sim")(user_errors(sim_command))
