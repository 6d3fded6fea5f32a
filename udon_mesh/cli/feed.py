"""`udon-feed`: play one robot's frames of a dataset or bag as its live ROS 2 camera stream over Zenoh.

udon-feed --dataset synthetic-room --id 2 --fps 5 --config agents.toml
udon-feed --dataset ../shared/data/tum_fr1_desk.bag --id 0 --connect tcp/192.168.1.12:7447 --loop
"""

from __future__ import annotations

from pathlib import Path

import typer

from udon_mesh.agent.config import load_team_config
from udon_mesh.cli.common import CONFIG_OPTION, default_config_path, eprint, user_errors
from udon_mesh.cli.options import CONNECT_OPTION, ConfigOptions, Opt
from udon_mesh.feed import FeedConfig, feed_transport, run_until_signal

app = typer.Typer(add_completion=False)
FEED_OPTIONS = ConfigOptions(
    FeedConfig,
    {
        "fps": Opt("--fps"),
        "loop": Opt("--loop"),
        "depth_encoding": Opt("--depth-encoding"),
        "wait_s": Opt(
            "--wait",
            parse=float,
            help="Seconds to wait for a subscriber (the agent) before the first frame (0: do not wait).",
        ),
    },
)
LISTEN = typer.Option(
    None,
    "--listen",
    "-l",
    help="Endpoint to listen on, e.g. tcp/0.0.0.0:7600 (repeatable), for an agent that connects to the feed.",
)


@app.command()
@user_errors
@FEED_OPTIONS.command
def feed_command(
    cfg: FeedConfig,
    agent_id: int = typer.Option(
        ...,
        "--id",
        "--agent-id",
        "-i",
        help="The robot it plays: its share of the frames (team.split) and its \\[live] key namespace.",
    ),
    dataset: str = typer.Option(
        "synthetic-room",
        "--dataset",
        "-d",
        help="Dataset name (agents.toml \\[datasets.NAME]), folder, bag, or synthetic-room.",
    ),
    config: Path = CONFIG_OPTION,
    listen: list[str] = LISTEN,
    connect: list[str] = typer.Option(
        None,
        *CONNECT_OPTION.param_decls,
        help="Endpoint to connect to (repeatable). Default: the agent's \\[\\[agents]].listen, else transport.listen.",
    ),
) -> None:
    """Publish colour, depth, camera info and the pose of each frame as a robot would, at --fps, until the frames
    end (--loop: for ever) or SIGINT/SIGTERM."""
    team = load_team_config(default_config_path(config))
    run_until_signal(cfg, team, agent_id, dataset, feed_transport(team, agent_id, listen, connect), log=eprint)


def entrypoint() -> None:
    app(prog_name="udon-feed")


if __name__ == "__main__":
    entrypoint()
