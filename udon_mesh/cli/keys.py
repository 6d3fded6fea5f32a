"""`udon keys`: the team's key folder (team key, operator key, one Ed25519 key per robot, the signed roster)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import typer

from transport.codec import Roster, TeamSeal
from transport.codec.identity import (
    OPERATOR_FILE,
    ROSTER_FILE,
    TEAM_KEY_FILE,
    add_agents,
    agent_key_file,
    init_folder,
    read_private,
    revoke_agents,
)
from transport.codec.team_key import PREVIOUS_KEY_FILE, rotate_team_key
from transport.config import TransportConfig, load_transport_config
from transport.control import LinkController
from transport.operator import ROTATION_GRACE_S
from udon_mesh.cli.common import CONFIG_OPTION, default_config_path, user_errors
from udon_mesh.cli.link import build_config
from udon_mesh.errors import UdonError

app = typer.Typer(
    help="Create and change the team's keys (docs/keys.md, docs/security.md).",
    no_args_is_help=True,
    add_completion=False,
)
DIR_OPTION = typer.Option(Path("keys"), "--dir", "-d", help="The key folder (transport.keys in agents.toml).")
AGENT_OPTION = typer.Option(..., "--agent", "-a", help="Agent id (repeatable).")


def register(parent: typer.Typer) -> None:
    parent.add_typer(app, name="keys")


@app.command("init")
@user_errors
def init_command(
    agents: int = typer.Option(..., "--agents", "-n", min=1, help="Robots of the team: keys for ids 0..N-1."),
    out: Path = typer.Option(Path("keys"), "--out", "-o", help="Folder to create (refused if it holds a roster)."),
    team: str | None = typer.Option(
        None, "--team", help="Team name (default: transport.team of --config, else 'udon')."
    ),
    config: Path | None = CONFIG_OPTION,
) -> None:
    """Write a new key folder: team.key, operator.key and agent_<id>.key (mode 0600) and roster.toml."""
    name = team or load_transport_config(default_config_path(config)).team
    roster = init_folder(out, name, list(range(agents)))
    _summary(out, roster, f"team {name!r}: {agents} robot keys, the operator key and the team key")


@app.command("add")
@user_errors
def add_command(folder: Path = DIR_OPTION, agent: list[int] = AGENT_OPTION) -> None:
    """New keys for robots joining the team; the roster goes one version up (`udon keys push` it to the running
    team; copy it and the robot's key to the new robot)."""
    _summary(folder, add_agents(folder, agent), f"added agents {agent}")


@app.command("revoke")
@user_errors
def revoke_command(folder: Path = DIR_OPTION, agent: list[int] = AGENT_OPTION) -> None:
    """Remove robots' keys from the roster (a lost or compromised robot): every agent that reads the new roster
    refuses their messages (unknown_signer). Then `udon keys push` it to the running team."""
    _summary(folder, revoke_agents(folder, agent), f"revoked agents {agent}")


@app.command("push")
@user_errors
def push_command(
    config: Path | None = CONFIG_OPTION,
    folder: Path | None = typer.Option(
        None, "--dir", "-d", help="The key folder whose roster to push (default: transport.keys of --config)."
    ),
    connect: list[str] | None = typer.Option(
        None, "--connect", "-e", help="Endpoint of any running agent, e.g. tcp/127.0.0.1:7447 (repeatable)."
    ),
    timeout: float = typer.Option(10.0, "--timeout", help="Seconds to wait for every live agent to confirm."),
) -> None:
    """Send the roster to the running team (after add, revoke or rotate); no restart.

    Signed with the operator key: every agent adopts it at once, refuses the revoked robots' messages and drops what it held of them, passes it on to
    peers that join later and keeps it in its checkpoint. Copy roster.toml to the robots too, for fresh starts."""
    cfg = build_config(config, None, connect, timeout)
    if folder is not None:
        cfg = replace(cfg, transport=replace(cfg.transport, keys=str(folder)))
    if cfg.transport.keys is None:
        raise UdonError("no key folder: pass --dir or set transport.keys in agents.toml (shared mode has no roster)")
    with LinkController(cfg, statuses=True, seal=push_seal(cfg.transport)) as ctl:
        roster, missing = ctl.push_roster()
    typer.echo(f"roster version {roster.version} of team {roster.team!r} pushed: robots {sorted(roster.agents)}")
    if missing:
        said = ", ".join(f"{a} (version {v})" for a, v in sorted(missing.items()))
        raise UdonError(
            f"agents did not confirm version {roster.version} within {timeout:g} s: {said}; they adopt it from "
            "a peer when they next (re)join, or run `udon keys push` again"
        )
    typer.echo("  every live agent confirmed it")


def push_seal(t: TransportConfig) -> TeamSeal | None:
    """After `udon keys rotate`: the team key's seal that also opens the key before; the roster then goes out under
    both (agents that have not adopted the rotation hold only the old one). None: no rotation in the folder."""
    prev = Path(t.keys or "") / PREVIOUS_KEY_FILE
    if t.keys is None or not prev.exists():
        return None
    old = read_private(prev, "previous team key file", "run `udon keys rotate` again").strip()
    return TeamSeal(old, encrypt=t.encrypt).rotated(t.team_key(), ROTATION_GRACE_S)


@app.command("rotate")
@user_errors
def rotate_command(folder: Path = DIR_OPTION) -> None:
    """Replace the team key; the new one reaches the listed robots only, inside the roster.

    After `revoke`, a lost robot still holds the old key and reads an encrypted team's traffic with it. The roster goes one version up carrying the new key sealed to each listed robot's own key;
    `udon keys push` it at once: each agent switches to the new key as it adopts it (the old one is kept as
    team.key.prev for that push). udon-collect and udon-link then need the new team.key."""
    _summary(folder, rotate_team_key(folder), "rotated the team key")


@app.command("show")
@user_errors
def show_command(folder: Path = DIR_OPTION) -> None:
    """Print the roster (checked against the operator's signature) and which private keys this folder holds."""
    roster = Roster.load(folder / ROSTER_FILE)
    _summary(folder, roster, f"team {roster.team!r}")


def _summary(folder: Path, roster: Roster, what: str) -> None:
    here = [agent_key_file(a) for a in sorted(roster.agents) if (folder / agent_key_file(a)).exists()]
    here += [f for f in (OPERATOR_FILE, TEAM_KEY_FILE) if (folder / f).exists()]
    typer.echo(f"{what}; roster version {roster.version} in {folder / ROSTER_FILE}")
    typer.echo(f"  robots {sorted(roster.agents)}" + (f", revoked {sorted(roster.revoked)}" if roster.revoked else ""))
    typer.echo(f"  private files here (mode 0600): {', '.join(here) or 'none'}")
    typer.echo("  a robot needs team.key, roster.toml and its own agent_<id>.key; udon-link needs operator.key")
