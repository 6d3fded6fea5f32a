"""`udon demo`: a team of udon-agent processes on this machine, a live collector, metrics and a report."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import typer

from udon_mesh.cli.collect import show
from udon_mesh.cli.common import eprint, user_errors
from udon_mesh.cli.options import ConfigOptions, Opt
from udon_mesh.collect.viewer import ViewerConfig
from udon_mesh.consensus.factory import METHODS
from udon_mesh.demo import EXIT_OK, PROFILES, DemoConfig, run_demo

DEMO_OPTIONS = ConfigOptions(
    DemoConfig,
    {
        "n_agents": Opt("--agents", "-n"),
        "success_rate": Opt("--success-rate", "-s"),
        "method": Opt("--method", "-m", help=f"Consensus method: {', '.join(METHODS)}."),
        "duration_s": Opt(
            "--duration",
            "-t",
            help="Seconds of mapping once every agent is up (default: "
            f"{', '.join(f'{k} {p.duration_s:g}' for k, p in PROFILES.items())}).",
        ),
        "out": Opt("--out", "-o", parse=Path, help="Output folder (default: runs/demo/<run name>)."),
        "profile": Opt(
            "--profile",
            "-p",
            help=f"Scene and map sizes: {', '.join(PROFILES)} (quick: a tiny room and map, seconds per run).",
        ),
        "seed": Opt("--seed"),
        "threads": Opt("--threads"),
        "startup_timeout_s": Opt("--startup-timeout"),
    },
)


@DEMO_OPTIONS.command
def demo_command(
    cfg: DemoConfig,
    viewer: bool = typer.Option(
        False,
        "--viewer",
        help="Serve a live web page of the maps at --viewer-port while "
        "the agents map; it stays open after the report until Ctrl-C.",
    ),
    viewer_port: int = typer.Option(8080, "--viewer-port", help="Port of the viewer page (on 127.0.0.1)."),
) -> None:
    """Start a team of agents on loopback (the built-in synthetic room, lossy links), map, then score and report.

    Exit status: 0 done, 1 an agent failed or the collection failed, 130 Ctrl-C, 143 SIGTERM/SIGHUP, 2 bad options.
    """
    agents, method, success_rate = cfg.n_agents, cfg.method, cfg.success_rate
    cfg = replace(cfg, viewer=ViewerConfig(port=viewer_port) if viewer else None)
    result = run_demo(cfg)
    if result.collected is not None:
        show(
            result.collected,
            title=f"udon demo: {agents} agents, {method}, {100 * success_rate:g}% success, {cfg.mapping_s:g} s",
        )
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
