"""A team of udon-agent processes on a network-namespace testbed (benchmarks/netns.py), for bench_netns.py.

Robot i's agent runs inside namespace ``<prefix>r<i>`` with its own /dev/shm, listens on ``tcp/10.77.0.<i+1>:7447``
and connects to the other robots' addresses (agents.toml ``[[agents]]``, multicast off); the status reader runs in
the observer's namespace (``bench_netns.py --monitor``) and hands this process one JSON line per status message.
Agents stop in three ways (final checkpoint each): agent 0 by its ``--duration``, agent 1 by SIGINT, agent 2 and
further ones by SIGTERM; :func:`stop_team` records how each went.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from live_team import Team, TeamSettings, team_sections
from netns import Testbed

from udon_mesh import demo
from udon_mesh.agent.checkpoint import read_checkpoint_map
from udon_mesh.agent.config import TeamConfig
from udon_mesh.agent.team_file import write_team_file
from udon_mesh.errors import CheckpointError

PORT = 7447  # every robot listens on its own address, same port
STOP_KINDS = ("duration", "SIGINT", "SIGTERM")  # agent 0, agent 1, the others
EDGE_FIELDS = (
    "maps_delivered",
    "maps_superseded",
    "newest_map_age_s",
    "delivery_s",
    "wire_s_mean",
    "rate_bytes_per_s",
    "queued_bytes",
    "window_bytes",
    "rtt_s",
    "offered",
    "bytes_offered",
    "bytes_sent",
    "retransmitted_bytes",
    "timeouts",
    "probes",
)


def write_netns_team(
    folder: Path, settings: TeamSettings, net: Testbed, quantize: str, map_budget: str | None = None
) -> TeamConfig:
    """agents.toml and team.key for the testbed's robots (a run-unique team name) with ``[codec] quantize`` and
    ``[transport] map_budget`` (None: unset)."""
    sections = team_sections(settings, demo.run_name().replace("demo", "netns", 1))
    sections["codec"] = {"quantize": quantize}
    if map_budget is not None:
        sections["transport"] = {**sections.get("transport", {}), "map_budget": map_budget}
    listen = [f"tcp/{net.address(i)}:{PORT}" for i in range(settings.n_agents)]
    header = "Written by benchmarks/bench_netns.py: robots in network namespaces (benchmarks/netns.py)."
    return write_team_file(folder, sections, listen=listen, header=header)


class NetnsTeam(Team):
    """The agents, each in its robot's namespace (live_team.Team: process groups, logs, kill, events)."""

    def __init__(self, team: TeamConfig, net: Testbed, threads: int, duration_s: float):
        super().__init__(team, threads)
        self.net, self.duration_s = net, duration_s
        self.started: dict[int, float] = {}

    def command(self, agent_id: int) -> list[str]:
        extra = ["--duration", f"{self.duration_s:g}"] if stop_kind(agent_id) == "duration" else []
        return self.net.command(agent_id, [*super().command(agent_id), *extra])

    def start_agent(self, agent_id: int) -> subprocess.Popen:
        self.started[agent_id] = time.time()
        return super().start_agent(agent_id)

    def log_text(self, agent_id: int) -> str:
        return (self.logs / f"agent_{agent_id}.log").read_text(errors="replace")


def stop_kind(agent_id: int) -> str:
    return STOP_KINDS[min(agent_id, len(STOP_KINDS) - 1)]


class StatusReader:
    """The observer: ``bench_netns.py --monitor`` in the observer's namespace; its JSON lines land in ``rows``."""

    def __init__(self, team: TeamConfig, net: Testbed, log: Path):
        script = Path(__file__).resolve().with_name("bench_netns.py")
        env = {
            **os.environ,
            "PYTHONPATH": os.pathsep.join(filter(None, (str(script.parents[1]), os.environ.get("PYTHONPATH")))),
        }
        self._log = open(log, "ab")
        self.proc = subprocess.Popen(
            net.command(None, [sys.executable, str(script), "--monitor", str(team.file)]),
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._log,
            env=env,
        )
        self.rows: list[dict[str, Any]] = []  # {"t", "agent", "round", "peers", "maps_applied", "edges": {dst: {}}}
        self.latest: dict[int, dict[str, Any]] = {}
        self._lock = threading.Lock()
        threading.Thread(target=self._read, name="status-reader", daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            row = json.loads(line)
            with self._lock:
                self.rows.append(row)
                self.latest[row["agent"]] = row

    def round(self, agent: int) -> int:
        with self._lock:
            return int(self.latest.get(agent, {}).get("round", -1))

    def applied(self, agent: int, peer: int) -> int:
        with self._lock:
            return int(self.latest.get(agent, {}).get("maps_applied", {}).get(str(peer), 0))

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.close()  # type: ignore[union-attr]
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()


def status_row(agent: int, body: dict[str, Any]) -> dict[str, Any]:
    """What the benchmark keeps of a status body (the monitor prints it)."""
    return {
        "t": round(time.time(), 3),
        "agent": agent,
        "round": body.get("round"),
        "peers": body.get("peers"),
        "maps_applied": body.get("maps_applied", {}),
        "bytes_out": body.get("bytes_out"),
        "edges": {str(e["dst"]): {k: e.get(k) for k in EDGE_FIELDS} for e in body.get("edges_out", [])},
    }


def stop_team(team: NetnsTeam, ckpt_dir: Path, wait_s: float) -> list[dict[str, Any]]:
    """Wait (up to ``wait_s``) for agent 0's --duration to stop it, then SIGINT agent 1 and SIGTERM the others at
    once; per agent: how it stopped, its exit status, seconds from the stop request to the exit, its final
    checkpoint."""
    procs = {a.agent_id: a.proc for a in team.agents}
    requested: dict[int, float] = {}
    duration_ids = [i for i in procs if stop_kind(i) == "duration"]
    deadline = time.monotonic() + wait_s
    while any(procs[i].poll() is None for i in duration_ids) and time.monotonic() < deadline:
        time.sleep(0.05)  # agent 0's own clock ends the run
    exited: dict[int, float] = {i: time.time() for i in duration_ids if procs[i].poll() is not None}
    for i, proc in procs.items():
        if stop_kind(i) != "duration" or i not in exited:
            requested[i] = time.time()
            proc.send_signal(signal.SIGINT if stop_kind(i) == "SIGINT" else signal.SIGTERM)
    while any(p.poll() is None for p in procs.values()) and time.monotonic() < deadline + 30:
        for i, proc in procs.items():
            if i not in exited and proc.poll() is not None:
                exited[i] = time.time()
        time.sleep(0.02)
    for i in procs:
        exited.setdefault(i, time.time())
    team.close()
    return [stop_record(team, i, procs[i].poll(), requested.get(i), exited[i], ckpt_dir) for i in sorted(procs)]


def stop_record(
    team: NetnsTeam, agent: int, code: int | None, requested: float | None, exited: float, ckpt_dir: Path
) -> dict[str, Any]:
    stops = team.events(agent, "stop")
    start = team.events(agent, "start")
    stop = stops[-1] if stops else {}
    if requested is None and start:  # the --duration agent: its clock started at its "start" event
        requested = start[-1]["time"] + team.duration_s
    try:
        final = read_checkpoint_map(ckpt_dir / f"agent_{agent}.ckpt")
        ckpt = {"round": final.round, "written_at": final.written_at}
    except (FileNotFoundError, CheckpointError) as err:
        ckpt = {"error": str(err)}
    clean = (
        code == 0 and bool(stop) and ckpt.get("round") == stop.get("round") and "Traceback" not in team.log_text(agent)
    )

    def after(t: float | None) -> float | None:
        return None if requested is None or t is None else round(t - requested, 2)

    return {
        "agent": agent,
        "how": stop_kind(agent),
        "exit_code": code,
        "reason": stop.get("reason"),
        "stop_s": after(exited),
        "checkpoint_written_s": after(ckpt.get("written_at")),
        "stop_logged_s": after(stop.get("time")),
        "stop_round": stop.get("round"),
        "checkpoint": ckpt,
        "zenoh_closed": stop.get("zenoh_closed"),
        "clean_with_final_checkpoint": clean,
    }
