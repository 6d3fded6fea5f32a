"""`udon demo`: a team of udon-agent processes on this machine, a live collector, metrics and a report."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from udon_mesh.cli.common import eprint, user_errors
from udon_mesh.consensus.factory import METHODS
from udon_mesh.demo import EXIT_OK, PROFILES, DemoConfig, run_demo
from udon_mesh.evaluation.tables import metrics_rich_table


def demo_command(
    agents: int = typer.Option(3, "--agents", "-n", help="Agent processes to start."),
    success_rate: float = typer.Option(0.05, "--success-rate", "-s",
                                       help="Delivery probability of every message on every edge (0.05 = 5%)."),
    method: str = typer.Option("udon", "--method", "-m", help=f"One of: {', '.join(METHODS)}."),
    duration: float = typer.Option(None, "--duration", "-t", help="Seconds of mapping once every agent is up "
                                   f"(default: {', '.join(f'{k} {p.duration_s:g}' for k, p in PROFILES.items())})."),
    out: Path = typer.Option(None, "--out", "-o", help="Output folder (default: runs/demo/<run name>)."),
    profile: str = typer.Option("default", "--profile", "-p", help=f"Scene and map sizes: {', '.join(PROFILES)} "
                                "(quick: a tiny room and map, seconds per run)."),
    seed: int = typer.Option(0, "--seed", help="Team seed (initial map, ray sampling, link draws)."),
    threads: int = typer.Option(1, "--threads", help="torch threads per agent process."),
    startup_timeout: float = typer.Option(180.0, "--startup-timeout", help="Seconds for every agent to come up."),
) -> None:
    """Start a team of agents on loopback (the built-in synthetic room, lossy links), map, then score and report.

    Exit status: 0 done, 1 an agent failed or the collection failed, 130 Ctrl-C, 143 SIGTERM/SIGHUP, 2 bad options.
    """
    cfg = DemoConfig(n_agents=agents, success_rate=success_rate, method=method, profile=profile, duration_s=duration,
                     out=out, seed=seed, threads=threads, startup_timeout_s=startup_timeout)
    result = run_demo(cfg)
    console = Console()
    if result.collected is not None:
        c = result.collected
        if c.rows:
            console.print(metrics_rich_table(c.rows, name_header="Map", title=f"udon demo: {agents} agents, {method}, "
                                             f"{100 * success_rate:g}% success, {cfg.mapping_s:g} s",
                                             protocol=c.metrics["protocol"]))
        for note in c.notes:
            eprint(f"note: {note}")
        console.print("meshes: " + ", ".join(str(p) for p in c.meshes.values()))
        console.print(f"metrics: {c.metrics_path}")
        if c.report_path is not None:
            console.print(f"report: {c.report_path}")
    eprint(f"udon demo: {result.reason} ({result.elapsed_s:.0f} s in all; run folder {result.out})")
    if result.exit_code != EXIT_OK:
        raise typer.Exit(result.exit_code)


def register(app: typer.Typer) -> None:
    app.command("demo")(user_errors(demo_command))


def main() -> None:
    """``python -m udon_mesh.cli.demo [OPTIONS]``: the same command as ``udon demo``, on its own."""
    app = typer.Typer(add_completion=False)
    app.command()(user_errors(demo_command))
    app()


if __name__ == "__main__":
    main()
