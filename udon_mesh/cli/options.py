"""Typer options shared by the CLIs that join a team's Zenoh network (udon-agent, udon-collect, udon-link)."""

from __future__ import annotations

import typer

LISTEN_OPTION = typer.Option(
    None, "--listen", "-l",
    help="Endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable). Default: \\[\\[agents]].listen, else "
         "transport.listen, else tcp/127.0.0.1:0.",
)
CONNECT_OPTION = typer.Option(
    None, "--connect", "-e",
    help="Endpoint of another agent or router, e.g. tcp/192.168.1.12:7447 (repeatable). Default: "
         "\\[\\[agents]].connect, else transport.connect.",
)
