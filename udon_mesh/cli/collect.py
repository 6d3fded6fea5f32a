"""`udon-collect`: fetch every agent's map (live snapshots or checkpoints), score it, write meshes and a report.

udon-collect --config agents.toml                        # live: every agent found by liveliness, once
udon-collect --config agents.toml --watch 30             # refresh every 30 s until Ctrl-C
udon-collect --from-checkpoints runs/lab/checkpoints     # from disk (no agent needs to run)
udon-collect --connect tcp/192.168.1.11:7447 --out runs/lab/collect
udon-collect --config agents.toml --viewer               # and a live web page at http://127.0.0.1:8080
"""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from udon_mesh.agent.config import load_team_config
from udon_mesh.cli.common import CONFIG_OPTION, default_config_path, eprint, user_errors
from udon_mesh.collect.collector import CollectResult
from udon_mesh.collect.job import CollectConfig, run
from udon_mesh.collect.viewer import ViewerConfig
from udon_mesh.evaluation.tables import metrics_rich_table

app = typer.Typer(
    help="Collect the team's maps: per-agent and fused meshes, metrics and a report.", add_completion=False
)


@app.command()
@user_errors
def collect_command(
    config: Path = CONFIG_OPTION,
    from_checkpoints: Path = typer.Option(
        None, "--from-checkpoints", help="Read agent_<id>.ckpt files from this folder instead of asking live agents."
    ),
    out: Path = typer.Option(
        None, "--out", "-o", help="Output folder (default: collect.out of agents.toml, else runs/<team>/collect)."
    ),
    watch: float = typer.Option(None, "--watch", help="Refresh every SECONDS until Ctrl-C (default: collect once)."),
    timeout: float = typer.Option(
        None, "--timeout", help="Seconds to wait for agents and their snapshots (default 10)."
    ),
    dataset: str = typer.Option(
        None,
        "--dataset",
        "-d",
        help="Dataset the agents map (default: collect.dataset of "
        "agents.toml, else the agents' own, else synthetic-room).",
    ),
    connect: list[str] = typer.Option(
        None,
        "--connect",
        "-e",
        help="Endpoint of any running agent, e.g. tcp/192.168.1.11:7447 (repeatable). "
        "Default: transport.connect plus the listen endpoints of every agents entry of agents.toml.",
    ),
    listen: list[str] = typer.Option(
        None, "--listen", "-l", help="Endpoint this collector listens on (repeatable). Default: tcp/127.0.0.1:0."
    ),
    protocol: str = typer.Option(
        None,
        "--protocol",
        help="Evaluation protocol: coslam, nice-slam or fast (default: "
        "collect.protocol of agents.toml, else coslam; docs/evaluation.md).",
    ),
    mesh_voxel: float = typer.Option(
        None, "--mesh-voxel", help="Marching-cubes voxel size in metres (default: the protocol's)."
    ),
    samples: int = typer.Option(None, "--samples", help="Surface samples per mesh for the metrics (default 200000)."),
    no_report: bool = typer.Option(False, "--no-report", help="Skip report.md and its pictures."),
    viewer: bool = typer.Option(
        False,
        "--viewer",
        help="Serve a live web page of the maps, trajectories, links "
        "and metrics (refreshed every 5 s unless --watch is given; Ctrl-C stops).",
    ),
    viewer_port: int = typer.Option(8080, "--viewer-port", help="Port of the viewer page."),
    viewer_host: str = typer.Option(
        "127.0.0.1", "--viewer-host", help="Interface of the viewer page (0.0.0.0: reachable from other machines)."
    ),
) -> None:
    """Fetch every agent's map, write meshes/agent_<id>.ply, meshes/fused.ply, metrics.json and report.md."""
    team = load_team_config(default_config_path(config))
    cfg = CollectConfig(
        team=team,
        dataset=dataset,
        out=out,
        checkpoints=from_checkpoints,
        listen=tuple(listen or ()),
        connect=tuple(connect or ()),
        watch_s=watch,
        timeout_s=timeout,
        protocol=protocol,
        mesh_voxel=mesh_voxel,
        n_samples=samples,
        report=not no_report,
        viewer=ViewerConfig(host=viewer_host, port=viewer_port) if viewer else None,
    )
    try:
        run(cfg, on_result=show, say=lambda msg: eprint(f"udon-collect: {msg}"))
    except KeyboardInterrupt:
        if watch is None and not viewer:
            raise
        eprint("udon-collect: stopped")  # the normal end of --watch


def entrypoint() -> None:
    app()


def show(result: CollectResult, title: str | None = None) -> None:
    """One collection on the terminal: the metrics table (``title``: default the team's name), the notes, where the
    files went (udon-collect and udon demo)."""
    console = Console()
    if result.rows:
        console.print(
            metrics_rich_table(
                result.rows,
                name_header="Map",
                title=title or f"team {result.metrics['team']}",
                protocol=result.metrics["protocol"],
            )
        )
    for note in result.notes:
        eprint(f"note: {note}")
    console.print(
        f"meshes: {', '.join(str(p) for p in result.meshes.values())}\n"
        f"metrics: {result.metrics_path}" + (f"\nreport: {result.report_path}" if result.report_path else "")
    )


if __name__ == "__main__":
    entrypoint()
