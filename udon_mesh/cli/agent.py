"""`udon-agent`: one robot's mapping daemon (streams its frames, maps, runs consensus with its peers over Zenoh).

udon-agent --id 2 --dataset scene0000 --config agents.toml
udon-agent --id 0 --listen tcp/127.0.0.1:7447 --rounds 500 --log-json
udon-agent --id 1 --listen tcp/127.0.0.1:7448 --connect tcp/127.0.0.1:7447 --device cuda
udon-agent --id 2 --source live --config agents.toml --listen tcp/0.0.0.0:7449
"""

from __future__ import annotations

from pathlib import Path

import typer

from transport.link import parse_duration
from transport.session import enable_zenoh_log, finish_process
from udon_mesh.agent.config import daemon_config, load_team_config
from udon_mesh.agent.daemon import run
from udon_mesh.cli.common import CONFIG_OPTION, default_config_path, user_errors
from udon_mesh.cli.options import CONNECT_OPTION, LISTEN_OPTION
from udon_mesh.errors import UdonError

app = typer.Typer(add_completion=False)


@app.command()
@user_errors
def agent_command(
    agent_id: int = typer.Option(..., "--id", "-i", help="This robot's agent id (0..team.n_agents-1)."),
    dataset: str = typer.Option(
        None,
        "--dataset",
        "-d",
        help="Dataset name (agents.toml \\[datasets.NAME]), folder, or synthetic-room (the default).",
    ),
    source: str = typer.Option(
        "dataset",
        "--source",
        help="dataset: its share of --dataset; live: the frames of its robot's ROS 2 camera "
        "stream on the agents.toml \\[live] keys (docs/live.md).",
    ),
    config: Path = CONFIG_OPTION,
    listen: list[str] = LISTEN_OPTION,
    connect: list[str] = CONNECT_OPTION,
    device: str = typer.Option(
        None, "--device", help="cpu, cuda or cuda:N (default: \\[\\[agents]].device, else cpu)."
    ),
    frame_rate: float = typer.Option(
        None, "--frame-rate", help="Camera frames per second (default: one new frame per round)."
    ),
    rounds: int = typer.Option(
        None, "--rounds", help="Stop once this many rounds are completed (counting resumed ones)."
    ),
    duration: str = typer.Option(None, "--duration", help="Stop after this long, e.g. 90 (seconds), 90s or 5min."),
    checkpoint_dir: Path = typer.Option(
        None, "--checkpoint-dir", help="Checkpoint folder (default: \\[checkpoint].dir, else runs/<team>/checkpoints)."
    ),
    log_json: bool = typer.Option(
        False, "--log-json", help="One JSON object per line on stdout instead of text lines."
    ),
) -> None:
    """Run one robot of the team until SIGINT/SIGTERM (then write a checkpoint), --rounds or --duration.

    Restarting the same command resumes from its checkpoint."""
    if source == "live" and dataset is not None:
        raise UdonError("--dataset and --source live exclude each other: a live agent maps its robot's stream")
    team = load_team_config(default_config_path(config))
    cfg = daemon_config(
        team,
        agent_id,
        dataset or "synthetic-room",
        source=source,
        listen=listen,
        connect=connect,
        device=device,
        frame_rate=frame_rate,
        rounds=rounds,
        duration_s=parse_seconds(duration),
        checkpoint_dir=checkpoint_dir,
        log_json=log_json,
    )
    run(cfg)


def parse_seconds(text: str | None) -> float | None:
    """ "90" or "90s" -> 90.0, "5min" -> 300.0, None -> None."""
    if text is None:
        return None
    try:
        return float(text)
    except ValueError:
        pass
    try:
        return parse_duration(text)
    except UdonError:
        raise UdonError(f"--duration must be seconds or a number with a unit (90, 90s, 5min), got {text!r}") from None


def entrypoint() -> None:
    """The udon-agent console script: Zenoh's errors (e.g. a transport it closes) in the log, and an exit right after
    the final checkpoint and the last log line (transport.bus.finish_process: no interpreter shutdown)."""
    enable_zenoh_log()
    try:
        app()
    except SystemExit as done:
        finish_process(done.code if isinstance(done.code, int) else int(done.code is not None))
    finish_process(0)


if __name__ == "__main__":
    entrypoint()
