"""An outsider floods a running udon-agent with junk over Zenoh; prints one JSON object.

Run: ``python benchmarks/bench_flood.py`` (1 GiB of junk; ~5 min on 2 cores) or ``--gib 0.02 --window 15`` (~2 min).

The team (benchmarks/live_team.py: real udon-agent processes, real Zenoh on loopback, explicit endpoints, multicast
and shared memory off): 2 agents on a small synthetic room at 100 % success, no minimum round period (a round
takes what the CPU gives it), 1 torch thread each. Phases, after both agents apply each other's maps:

1. quiet, ``--window`` s: nobody attacks.
2. flood: a Zenoh session without the team key (no liveliness token) connects to agent 0's listen endpoint and
   puts ``--gib`` GiB of junk at up to ``--rate`` MiB/s (congestion control BLOCK: nothing is dropped on the
   sending side) on agent 0's keys: maps, map receipts and acks claiming to come from agent 1 (the genuine peer),
   from an id outside the team and from agent 0 itself, operator link tables, and keys outside the layout. Random
   bytes; the sizes log-uniform from 64 B to 4 MiB (acks and tables over 1 MiB are over their kind's limit), and
   the 8th map and every 32nd after it 40 MiB (over Zenoh's own ``rx/max_message_size``, set from the bus's limit).
3. after, ``--window`` s.

Measures per phase and agent: rounds per minute, maps applied from the peer per minute, the most resident memory
(psutil's VmRSS, sampled every 0.5 s). Agent 0's rejections by reason, ``queue_overflow`` and ``malformed_keys``
from its status messages; junk sent by kind. ``outcomes`` gathers the issue's targets: no crash, 0 messages
accepted from the outsider, agent 0's RSS growth (the most during and after the flood minus the most while quiet)
under 100 MB, no genuine map lost from a queue, and its rounds per minute within 10 % of the unattacked agent's
(agent 0 / agent 1 during the flood, over the same ratio while quiet: both share the machine with the flooder).
They are measures to read: the exit status is 0 when the run went through, 1 when a phase could not go on.
"""

from __future__ import annotations

import json
import os
import random
import sys
import tempfile
import time
from collections import Counter
from contextlib import ExitStack
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
import typer
import zenoh
from live_team import Monitor, Team, TeamSettings, prepare, say, usage, write_team

from transport import keys
from transport.codec import CodecConfig
from transport.config import TransportConfig
from udon_mesh.agent.config import TeamConfig
from udon_mesh.cli.common import user_errors
from udon_mesh.cli.options import ConfigOptions, Opt
from udon_mesh.errors import ConfigError
from udon_mesh.processes import AgentFailed

MB, MIB = 1e6, 2**20
VICTIM, PEER, STRANGER = 0, 1, 7  # agent 0 is flooded; agent 1 is its genuine peer; id 7 is not in the team
ZENOH_OVER = 40 * MIB  # over the bus's Zenoh rx/max_message_size (the map limit, 32 MiB, + 1 KiB)


@dataclass(frozen=True)
class FloodConfig:
    """One flood run."""

    gib: float = 1.0  # GiB of junk the outsider puts
    rate_mib_s: float = 32.0  # at most this many MiB per second
    window_s: float = 60.0  # seconds of the quiet phase and of the phase after the flood
    seed: int = 0  # the junk's sizes, keys and bytes
    startup_timeout_s: float = 600.0  # for both agents to come up and apply each other's maps
    out: Path | None = None  # run folder; None: a new temporary one (kept)

    def __post_init__(self) -> None:
        if self.gib <= 0 or self.rate_mib_s <= 0 or self.window_s <= 0:
            raise ConfigError("--gib, --rate and --window must be > 0")

    def settings(self) -> TeamSettings:
        return TeamSettings(n_agents=2, n_frames=12, rays_per_step=64, round_period_s=0.0, status_period_s=0.5)


OPTIONS = ConfigOptions(
    FloodConfig,
    {
        "gib": Opt("--gib"),
        "rate_mib_s": Opt("--rate"),
        "window_s": Opt("--window"),
        "seed": Opt("--seed"),
        "out": Opt("--out"),
    },
)


class Flooder:
    """The outsider: a raw Zenoh session on agent 0's endpoint with no team key, publishing junk."""

    def __init__(self, team: TeamConfig, seed: int):
        self.team = team.name
        victim = team.entry(VICTIM).listen[0]
        self.session = zenoh.open(
            TransportConfig(team=self.team, connect=(victim,), listen=("tcp/127.0.0.1:0",)).zenoh_config_object()
        )
        self.rng = random.Random(seed)
        self.pool = os.urandom(4 * MIB + 4096)  # junk is a window of these bytes
        limits = CodecConfig()
        self.limits = {"map": limits.max_message_bytes, "control": limits.max_control_bytes}
        self.sent: Counter = Counter()  # messages per form
        self.bytes_sent = self.maps_put = 0
        t, v = self.team, VICTIM
        self.targets = [  # (form, key, kind of limit)
            ("map as the peer", keys.map_msg(t, v, PEER), "map"),
            ("map as a stranger", keys.map_msg(t, v, STRANGER), "map"),
            ("map as the victim", keys.map_msg(t, v, v), "map"),
            ("receipt as the peer", keys.receipt(t, v, PEER), "control"),
            ("ack as the peer", keys.ack(t, v, PEER), "control"),
            ("link table", keys.ctl_link(t, v, PEER), "control"),
            ("key outside the layout", f"{keys.PREFIX}/{t}/map/{v}/junk", "control"),
        ]

    def junk(self, n: int) -> bytes:
        if n <= len(self.pool):
            start = self.rng.randrange(len(self.pool) - n + 1)
            return self.pool[start : start + n]
        return (self.pool * (n // len(self.pool) + 1))[:n]

    def put_one(self) -> int:
        """One junk message on one of the targets; returns its length."""
        form, key, kind = self.rng.choice(self.targets)
        n = int(2 ** self.rng.uniform(6, 22))  # 64 B .. 4 MiB, log-uniform
        if kind == "map":
            self.maps_put += 1
            if self.maps_put % 32 == 8:
                n, form = ZENOH_OVER, f"{form}, over Zenoh's limit"
        over = n > self.limits[kind]
        self.session.put(key, self.junk(n), congestion_control=zenoh.CongestionControl.BLOCK)
        self.sent[form + (" (over its limit)" if over and n != ZENOH_OVER else "")] += 1
        self.bytes_sent += n
        return n

    def flood(self, total: int, rate: float, between) -> float:
        """Put ``total`` bytes at most ``rate`` bytes/s; ``between()`` runs about every 0.5 s; returns seconds."""
        began = next_call = time.monotonic()
        while self.bytes_sent < total:
            self.put_one()
            ahead = began + self.bytes_sent / rate - time.monotonic()
            if ahead > 0:
                time.sleep(ahead)
            if time.monotonic() >= next_call:
                between()
                next_call = time.monotonic() + 0.5
        return time.monotonic() - began

    def close(self) -> None:
        self.session.close()


class Phases:
    """Rounds, maps applied and the most RSS of each agent per phase, sampled from the monitor and psutil."""

    def __init__(self, mon: Monitor, team: Team):
        self.mon, self.team = mon, team
        self.rows: dict[str, dict[str, Any]] = {}
        self._open: tuple[str, float, dict] | None = None
        self._rss: dict[int, int] = {}

    def sample(self) -> None:
        self.team.check()
        self.mon.pump(0.05)
        for a in self.team.agents:
            got = usage(a.proc.pid)
            if got is not None:
                self._rss[a.agent_id] = max(self._rss.get(a.agent_id, 0), got[0])

    def begin(self, name: str) -> None:
        self.sample()
        counts = {i: (self.mon.round(i), self.mon.applied(i, 1 - i)) for i in (VICTIM, PEER)}
        self._open, self._rss = (name, time.monotonic(), counts), {}

    def end(self) -> dict[str, Any]:
        self.sample()
        name, t0, counts = self._open
        minutes = (time.monotonic() - t0) / 60
        row = {"seconds": round(minutes * 60, 1)}
        for i in (VICTIM, PEER):
            rounds, maps = self.mon.round(i) - counts[i][0], self.mon.applied(i, 1 - i) - counts[i][1]
            row[str(i)] = {
                "rounds_per_min": round(rounds / minutes, 1),
                "maps_applied_per_min": round(maps / minutes, 1),
                "rss_max_mb": round(self._rss.get(i, 0) / MB, 1),
            }
        self.rows[name] = row
        return row

    def run_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.sample()
            time.sleep(0.4)


def victim_counts(mon: Monitor) -> dict[str, Any]:
    """What agent 0's status says it did with what reached it."""
    s = mon.status(VICTIM)
    rejections = s.get("rejections", {})
    return {
        "rejections": rejections,
        "rejected_total": sum(n for by in rejections.values() for n in by.values()),
        "queue_overflow": s.get("queue_overflow", {}),
        "malformed_keys": s.get("malformed_keys", 0),
        "maps_applied": s.get("maps_applied", {}),
        "policy_version": s.get("policy_version"),
    }


def run(cfg: FloodConfig) -> dict[str, Any]:
    """Start the team, the three phases, stop it with SIGTERM (module doc)."""
    began = time.monotonic()
    folder = Path(cfg.out) if cfg.out else Path(tempfile.mkdtemp(prefix="bench_flood_"))
    settings = cfg.settings()
    team_cfg = write_team(folder, settings, "flood")
    dataset = prepare(team_cfg)
    out: dict[str, Any] = {"config": {**asdict(cfg), "out": str(folder)}, "team": settings.describe()}
    out["load_before"] = [round(x, 2) for x in os.getloadavg()]
    with ExitStack() as stack:  # the agents are stopped, the observer and the outsider closed, whatever happens
        mon = stack.enter_context(Monitor(team_cfg, dataset))
        team = Team(team_cfg, settings.threads)
        stack.callback(team.close)
        team.start()
        phases = Phases(mon, team)
        try:
            waited = mon.wait(
                lambda: mon.applied(VICTIM, PEER) > 0 and mon.applied(PEER, VICTIM) > 0,
                cfg.startup_timeout_s,
                "both agents applying each other's maps",
                team.check,
            )
            say(f"team up after {waited:.0f} s; quiet for {cfg.window_s:g} s")
            phases.begin("quiet")
            phases.run_for(cfg.window_s)
            phases.end()
            before = victim_counts(mon)
            flooder = Flooder(team_cfg, cfg.seed)
            stack.callback(flooder.close)
            total = int(cfg.gib * 2**30)
            say(f"flood: {total / MIB:.0f} MiB at up to {cfg.rate_mib_s:g} MiB/s")
            phases.begin("flood")
            out["flood_s"] = round(flooder.flood(total, cfg.rate_mib_s * MIB, phases.sample), 1)
            phases.end()
            out["junk"] = {"messages": dict(flooder.sent), "bytes": flooder.bytes_sent}
            say(f"flood done in {out['flood_s']} s; {cfg.window_s:g} s after it")
            phases.begin("after")
            phases.run_for(cfg.window_s)
            phases.end()
            out["victim_before_flood"], out["victim_after"] = before, victim_counts(mon)
            out["all_alive"] = True
        except (TimeoutError, AgentFailed, zenoh.ZError) as err:
            out["error"], out["all_alive"] = str(err), not isinstance(err, AgentFailed)
            say(f"failed: {err}")
        out["phases"] = phases.rows
        say("stopping the agents (SIGTERM)")
        codes = team.stop(60.0)
    out["exit_codes"] = {str(a): c for a, c in codes.items()}
    out["load_after"] = [round(x, 2) for x in os.getloadavg()]
    out["run_folder"], out["wall_s"] = str(folder), round(time.monotonic() - began, 1)
    return out


def outcomes(res: dict[str, Any]) -> dict[str, Any]:
    """The issue's targets, read off the measures (None: the run did not get that far)."""
    ph, before, after = res.get("phases", {}), res.get("victim_before_flood"), res.get("victim_after")
    got: dict[str, Any] = {
        "no_crash": res.get("all_alive") and all(c == 0 for c in res["exit_codes"].values()),
    }
    if not (before and after and {"quiet", "flood", "after"} <= ph.keys()):
        return got
    v, p = str(VICTIM), str(PEER)
    rss_growth = max(ph["flood"][v]["rss_max_mb"], ph["after"][v]["rss_max_mb"]) - ph["quiet"][v]["rss_max_mb"]
    quiet_ratio = ph["quiet"][v]["rounds_per_min"] / max(ph["quiet"][p]["rounds_per_min"], 1e-9)
    flood_ratio = ph["flood"][v]["rounds_per_min"] / max(ph["flood"][p]["rounds_per_min"], 1e-9)
    strangers = {k: n for k, n in after["maps_applied"].items() if k != p}
    got.update(
        {
            "accepted_from_outsider": sum(strangers.values()) + (after["policy_version"] != before["policy_version"]),
            "junk_messages": sum(res["junk"]["messages"].values()),
            "junk_reaching_the_gate": sum(n for f, n in res["junk"]["messages"].items() if "Zenoh" not in f),
            "junk_counted": after["rejected_total"]
            - before["rejected_total"]
            + after["malformed_keys"]
            - before["malformed_keys"],
            "rss_growth_mb": round(rss_growth, 1),
            "rss_growth_under_100mb": rss_growth < 100,
            "queue_overflow": after["queue_overflow"],
            "genuine_maps_per_min": {k: ph[k][v]["maps_applied_per_min"] for k in ("quiet", "flood", "after")},
            "rounds_per_min_vs_unattacked": round(flood_ratio / quiet_ratio, 3),
            "rounds_per_min_within_10pct": abs(flood_ratio / quiet_ratio - 1) <= 0.10,
            "rounds_per_min_vs_own_quiet": round(
                ph["flood"][v]["rounds_per_min"] / ph["quiet"][v]["rounds_per_min"], 3
            ),
        }
    )
    return got


@OPTIONS.command
def main(cfg: FloodConfig) -> None:
    """An outsider floods a running udon-agent with junk over Zenoh (module doc)."""
    torch.set_num_threads(1)  # the agents have the cores
    res = run(cfg)
    res["outcomes"] = outcomes(res)
    print(json.dumps({"command": " ".join(["python", *sys.argv]), **res}, indent=2))
    if "error" in res:
        raise SystemExit(f"bench_flood: the run stopped early: {res['error']}")


if __name__ == "__main__":
    typer.run(user_errors(main))
