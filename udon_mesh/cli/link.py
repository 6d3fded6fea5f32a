"""``udon-link``: change and watch the team's link policies, talking to the agents over the control keys only
(``transport.control``: read the newest table from the live agents, publish an edited one, wait until they serve it).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import typer
from rich.console import Console, Group
from rich.live import Live
from rich.markup import escape
from rich.table import Table

from transport import keys
from transport.config import load_link_table, load_team_agents, load_transport_config
from transport.control import ControlConfig, LinkController, status_rows
from transport.link import LinkPolicy, LinkTable, parse_duration, parse_rate, parse_size
from udon_mesh.cli.common import CONFIG_OPTION, default_config_path, user_errors
from udon_mesh.errors import UdonError
from udon_mesh.exchange.carried import status_link_notes

app = typer.Typer(
    help="Shape the links between running agents (success, bandwidth, latency, cuts) and watch them.",
    no_args_is_help=True,
)

TEAM_OPTION = typer.Option(None, "--team", help="Team name (default: transport.team of agents.toml, else 'udon').")
CONNECT_OPTION = typer.Option(
    None, "--connect", "-e", help="Endpoint of any running agent, e.g. tcp/127.0.0.1:7447 (repeatable)."
)
TIMEOUT_OPTION = typer.Option(5.0, "--timeout", help="Seconds to wait for agents to answer.")
BOTH_OPTION = typer.Option(False, "--both", "-b", help="Apply to both directions (SRC->DST and DST->SRC).")
SRC_ARG = typer.Argument(..., help="Sending agent id.")
DST_ARG = typer.Argument(..., help="Receiving agent id.")
AGENT_ARG = typer.Argument(..., help="Agent id.")
JSON_OPTION = typer.Option(False, "--json", help="Print JSON instead of a table.")


# -- building the config --------------------------------------------------------------------------------------
def build_config(config: Path | None, team: str | None, connect: list[str] | None, timeout: float) -> ControlConfig:
    path = default_config_path(config)
    transport = load_transport_config(path).with_endpoints(connect=connect or None, team=team)
    if not transport.connect and not transport.multicast_scouting and transport.zenoh_config is None:
        raise UdonError(
            "udon-link does not know where the agents are: pass --connect tcp/<host>:<port> (the listen "
            "endpoint of any running agent) or set transport.connect in agents.toml"
        )
    if timeout <= 0:
        raise UdonError(f"--timeout must be > 0 seconds, got {timeout}")
    return ControlConfig(transport, load_link_table(path).default, timeout, load_team_agents(path))


def run_change(
    cfg: ControlConfig,
    edit: Callable[[LinkTable, set[int]], None],
    src: int,
    dst: int | None,
    what: str,
    console: Console,
) -> None:
    """Apply ``edit`` through the agents, then print the policy of every edge touching ``src`` (and ``dst``)."""
    with LinkController(cfg) as ctl:
        new, missing = ctl.change(edit, src, dst)
    console.print(f"{what}: policy version {new.version}")
    for (s, d), pol in sorted(new.overrides.items()):
        if {s, d} == {src, dst} or (dst is None and src in (s, d)):
            console.print(f"  {s} -> {d}: {pol.describe()}")
    if missing:
        raise UdonError(
            f"agents {sorted(missing)} did not confirm version {new.version} within {cfg.timeout_s:g}s; "
            "they adopt it when they next hear from udon-link or a peer (re-run `udon-link show`)"
        )


def _edges(src: int, dst: int, both: bool) -> list[tuple[int, int]]:
    keys.check_id(src), keys.check_id(dst)
    if src == dst:
        raise UdonError(f"an edge joins two different agents, got {src} -> {dst}")
    return [(src, dst), (dst, src)] if both else [(src, dst)]


# -- commands ---------------------------------------------------------------------------------------------------
@app.command("set")
@user_errors
def set_cmd(
    src: int = SRC_ARG,
    dst: int = DST_ARG,
    success: float | None = typer.Option(None, "--success", "-p", help="Delivery probability per message, 0..1."),
    rate: str | None = typer.Option(None, "--rate", "-r", help="Bandwidth, e.g. 200kB/s, 2Mbit/s, or 'unlimited'."),
    latency: str | None = typer.Option(None, "--latency", "-l", help="One-way latency, e.g. 50ms."),
    budget: str | None = typer.Option(
        None,
        "--budget",
        help="Bytes per map message on the edge, e.g. 16kB, or "
        "'team' for the team's (\\[transport] map_budget, else from the rate).",
    ),
    both: bool = BOTH_OPTION,
    config: Path | None = CONFIG_OPTION,
    team: str | None = TEAM_OPTION,
    connect: list[str] | None = CONNECT_OPTION,
    timeout: float = TIMEOUT_OPTION,
) -> None:
    """Change the policy of edge SRC->DST (options left out keep their current value)."""
    changes: dict[str, Any] = {}
    if success is not None:
        changes["success"] = success
    if rate is not None:
        changes["rate_bytes_per_s"] = None if rate == "unlimited" else parse_rate(rate)
    if latency is not None:
        changes["latency_s"] = parse_duration(latency)
    if budget is not None:
        changes["budget_bytes"] = None if budget == "team" else parse_size(budget)
    if not changes:
        raise UdonError("nothing to set: give --success, --rate, --latency and/or --budget")
    try:
        LinkPolicy(**changes)
    except ValueError as err:
        raise UdonError(str(err)) from None
    edges = _edges(src, dst, both)

    def edit(table: LinkTable, _agents: set[int]) -> None:
        for s, d in edges:
            table.set(s, d, **changes)

    run_change(build_config(config, team, connect, timeout), edit, src, dst, f"{_edge_names(edges)} set", Console())


def _edge_command(name: str, doc: str, apply: Callable[[LinkTable, int, int], None]) -> None:
    @app.command(name, help=doc)
    @user_errors
    def command(
        src: int = SRC_ARG,
        dst: int = DST_ARG,
        both: bool = BOTH_OPTION,
        config: Path | None = CONFIG_OPTION,
        team: str | None = TEAM_OPTION,
        connect: list[str] | None = CONNECT_OPTION,
        timeout: float = TIMEOUT_OPTION,
    ) -> None:
        edges = _edges(src, dst, both)

        def edit(table: LinkTable, _agents: set[int]) -> None:
            for s, d in edges:
                apply(table, s, d)

        run_change(
            build_config(config, team, connect, timeout), edit, src, dst, f"{_edge_names(edges)} {name}", Console()
        )


_edge_command("drop", "Cut edge SRC->DST (every message is lost).", LinkTable.drop)
_edge_command("restore", "Bring edge SRC->DST back up (its success/rate/latency stay).", LinkTable.restore)
_edge_command("reset", "Forget the overrides of edge SRC->DST (back to the default policy).", LinkTable.reset)


def _agent_command(name: str, doc: str, apply: Callable[[LinkTable, int, set[int]], None]) -> None:
    @app.command(name, help=doc)
    @user_errors
    def command(
        agent: int = AGENT_ARG,
        config: Path | None = CONFIG_OPTION,
        team: str | None = TEAM_OPTION,
        connect: list[str] | None = CONNECT_OPTION,
        timeout: float = TIMEOUT_OPTION,
    ) -> None:
        keys.check_id(agent)
        run_change(
            build_config(config, team, connect, timeout),
            lambda t, others: apply(t, agent, others),
            agent,
            None,
            f"agent {agent} {name}",
            Console(),
        )


_agent_command(
    "partition",
    "Cut AGENT off: every edge between it and every other agent goes down (the agents.toml's team.n_agents ids "
    "and any other agent seen alive or named in the current policy).",
    LinkTable.partition,
)
_agent_command(
    "heal",
    "Undo `partition AGENT`: every edge between it and the other agents (as for partition) comes back up.",
    LinkTable.heal,
)


@app.command()
@user_errors
def show(
    as_json: bool = JSON_OPTION,
    config: Path | None = CONFIG_OPTION,
    team: str | None = TEAM_OPTION,
    connect: list[str] | None = CONNECT_OPTION,
    timeout: float = TIMEOUT_OPTION,
) -> None:
    """Print the current policy table (the newest any live agent holds) and each agent's version."""
    with LinkController(build_config(config, team, connect, timeout)) as ctl:
        table = ctl.newest(ctl.agents())
        versions = {a: t.version for a, t in sorted(ctl.tables.items())}
    if as_json:
        print(json.dumps({**table.to_dict(), "agents": {str(a): v for a, v in versions.items()}}))
        return
    out = Table(title=f"link policy v{table.version} (default: {table.default.describe()})")
    for col in ("edge", "policy"):
        out.add_column(col)
    for (s, d), pol in sorted(table.overrides.items()):
        out.add_row(f"{s} -> {d}", pol.describe())
    console = Console()
    console.print(out)
    console.print("agents: " + ", ".join(f"{a} (v{v})" for a, v in versions.items()))


@app.command()
@user_errors
def status(
    watch: bool | None = typer.Option(
        None,
        "--watch/--once",
        help="Refresh a live table, or print one and exit (default: --watch on a terminal, else --once).",
    ),
    interval: float = typer.Option(1.0, "--interval", help="Seconds between refreshes with --watch."),
    as_json: bool = JSON_OPTION,
    config: Path | None = CONFIG_OPTION,
    team: str | None = TEAM_OPTION,
    connect: list[str] | None = CONNECT_OPTION,
    timeout: float = TIMEOUT_OPTION,
) -> None:
    """Edges (policy, messages offered / delivered / dropped / rejected, bytes, last contact; the transfers: bytes
    queued, bytes per second confirmed, maps superseded, age of the newest map delivered) and agents (alive, round,
    frames mapped), from the agents' status messages."""
    cfg = build_config(config, team, connect, timeout)
    console = Console()
    watch = console.is_terminal if watch is None else watch  # a script or a pipe gets one table, not a hang
    with LinkController(cfg, statuses=True) as ctl:
        ctl.agents()
        ctl.collect_status(cfg.timeout_s)
        if not ctl.status:
            raise UdonError("the agents are alive but sent no status message" + ctl._why())
        if as_json:
            print(json.dumps(status_rows(ctl.status, ctl.bus.peers())))
        elif not watch:
            console.print(render_status(ctl.status, ctl.bus.peers(), ctl.rejected))
        else:
            with Live(
                render_status(ctl.status, ctl.bus.peers(), ctl.rejected), console=console, auto_refresh=False
            ) as live:
                while True:
                    ctl.collect_status(interval, early=False)
                    live.update(render_status(ctl.status, ctl.bus.peers(), ctl.rejected), refresh=True)


# -- status rendering -------------------------------------------------------------------------------------------
def render_status(status: dict[int, dict[str, Any]], alive: set[int], rejected: dict[str, int]) -> Group:
    data = status_rows(status, alive)
    agents = Table(title="agents")
    for col in (
        "agent",
        "alive",
        "round",
        "frames",
        "policy",
        "roster",
        "peers",
        "bytes in",
        "bytes out",
        "status age",
    ):
        agents.add_column(col)
    for a in data["agents"]:
        frames = _opt(a["frames"])
        if a.get("source") == "live":  # mapped of received, dropped, lag
            frames += (
                f" live: {a.get('frames_received')} received, {a.get('frames_dropped')} dropped, lag "
                f"{_opt(a.get('source_lag_s'))}s"
            )
        agents.add_row(
            str(a["agent"]),
            "yes" if a["alive"] else "[red]no[/]",
            _opt(a["round"]),
            frames,
            _opt(a["policy_version"], "v"),
            _opt(a.get("roster_version"), "v"),  # None: shared mode (no roster)
            ",".join(map(str, a["peers"])),
            _bytes(a["bytes_in"]),
            _bytes(a["bytes_out"]),
            "-" if a["age_s"] is None else f"{a['age_s']:.1f}s",
        )
    edges = Table(title="edges (sender's policy and counters; receiver's received / blocked / rejected)")
    for col in (
        "edge",
        "policy",
        "offered",
        "delivered",
        "dropped",
        "replaced",
        "received",
        "blocked",
        "rejected",
        "bytes sent",
        "last contact",
        "queued",
        "rate",
        "superseded",
        "newest map",
    ):
        edges.add_column(col)
    for e in data["edges"]:
        pol = LinkPolicy.from_dict(e["policy"]).describe() if "policy" in e else "?"
        age = e.get("last_contact_age_s")
        edges.add_row(
            f"{e['src']} -> {e['dst']}",
            pol,
            *(
                str(e.get(k, "-"))
                for k in ("offered", "delivered", "dropped", "replaced", "received", "blocked", "rejected")
            ),
            _bytes(e.get("bytes_delivered")),
            "-" if age is None else f"{age:.1f}s ago",
            _bytes(e.get("queued_bytes")),
            _rate(e.get("rate_bytes_per_s")),
            _opt(e.get("maps_superseded")),
            _age(e.get("newest_map_age_s")),
        )
    parts: list[Any] = [agents, edges]
    parts += [f"[yellow]note:[/] {escape(note)}" for note in status_link_notes(status)]
    if rejected:
        parts.append(f"[yellow]refused by udon-link: {rejected}[/]")
    return Group(*parts)


def _opt(value: Any, prefix: str = "") -> str:
    return "-" if value is None else f"{prefix}{value}"


def _bytes(n: Any) -> str:
    if n is None:
        return "-"
    for unit, scale in (("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.1f}{unit}"
    return f"{n}B"


def _rate(bytes_per_s: Any) -> str:
    return "-" if bytes_per_s is None else f"{_bytes(round(bytes_per_s))}/s"


def _age(seconds: Any) -> str:
    return "-" if seconds is None else f"{seconds:.1f}s old"


def _edge_names(edges: list[tuple[int, int]]) -> str:
    return " and ".join(f"{s}->{d}" for s, d in edges)


def entrypoint() -> None:
    app()


if __name__ == "__main__":
    entrypoint()
