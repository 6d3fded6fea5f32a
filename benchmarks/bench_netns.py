"""Three udon-agents as separate hosts on capped radio-like links (Linux network namespaces, tbf); prints one JSON.

Run as root: ``.venv/bin/python benchmarks/bench_netns.py`` (4 scenarios and the uncapped team again, ~12 min on 2
busy cores), or a subset: ``--scenarios uncapped,256kbit --run-s 40``; ``--codings lattice,none`` adds exact float32
teams.

The testbed (benchmarks/netns.py): one namespace per robot (one IP each, 10.77.0.<i+1>), joined by veth links
through a bridge in a namespace of its own, an observer namespace for the status reader; addresses exist only in
those namespaces, and every namespace, link and process is removed at the end, also on an exception, SIGINT or
SIGTERM. The team (benchmarks/live_team.py's settings, udon demo's quick profile): the 30-frame 64 x 48 synthetic
room, a 4096-entry grid, 128 rays, B = 10, rounds of at least 0.5 s, 1 torch thread per agent, status every 1 s,
``[codec] quantize`` per coding (the default coding, "lattice"; "none": exact float32), ``[transport] map_budget``
from ``--map-budget`` (unset: unlimited, as the testbed declares no link rate to the agents).

Scenarios, each a fresh team: ``uncapped``; ``2mbit`` and ``256kbit`` (tbf on both ends of every robot's link);
``cut`` (2 Mbit/s links; robot 2's link goes down with ``ip link set eth0 down`` for ``--cut-s`` seconds, then up).
With capped scenarios the uncapped team runs first and once more last (``uncapped_again``): the targets compare each
capped scenario with the mean of the two, and ``uncapped_drift`` says how far the machine moved in between.
Measured from ``--warmup-s`` after every agent applied a map of every peer, for ``--run-s`` seconds (the cut
scenario: ``--cut-at-s`` + ``--cut-s`` + ``--after-s``). Stops: agent 0 by its ``--duration``, agent 1 by SIGINT,
agent 2 by SIGTERM (benchmarks/netns_team.py). Then udon-collect scores the final checkpoints (mean and fused).

Per scenario: rounds per minute, per edge (the sender's status: transport/parts.py) maps delivered per minute,
bytes per message (encoded), seconds on the wire, the newest map's age (max and median over status samples),
superseded maps, retransmissions; Zenoh's "Closing transport" log lines; RSS over time; how each stop went;
shared-memory files left; the scored maps. Then the targets of issue 17 per coding, with the numbers.
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import tempfile
import threading
import time
from contextlib import ExitStack
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
import typer
from live_team import TeamSettings, prepare, say, usage
from netns import TBF_BURST, TBF_LATENCY, Testbed, available, cleaning_up_on_signals
from netns_targets import REFERENCES, targets
from netns_team import NetnsTeam, StatusReader, status_row, stop_team, write_netns_team

from transport.bus import ZenohBus
from transport.codec import Codec, CodecConfig, Rejected
from transport.session import finish_process
from udon_mesh.agent.config import load_team_config
from udon_mesh.collect.job import CollectConfig, observer_transport
from udon_mesh.collect.job import run as collect

SCENARIOS = ("uncapped", "2mbit", "256kbit", "cut")
CODINGS = (CodecConfig().quantize,)  # the default coding; "none" (exact float32) on request
MONITOR_ID = 900  # the status reader's codec id (it decodes, never signs)
MB = 1e6


@dataclass(frozen=True)
class NetnsConfig:
    """One benchmark run."""

    codings: tuple[str, ...] = CODINGS  # [codec] quantize of each team
    map_budget: str | None = None  # [transport] map_budget of every team, e.g. "16kB" (None: unset)
    scenarios: tuple[str, ...] = SCENARIOS
    run_s: float = 60.0  # measured seconds of a scenario without a cut
    warmup_s: float = 10.0  # after every agent applied a map of every peer, before the measurement
    cut_rate: str = "2mbit"  # the links of the cut scenario
    cut_at_s: float = 20.0  # the cut scenario: measured seconds before the cut ...
    cut_s: float = 30.0  # ... of the cut ...
    after_s: float = 30.0  # ... and after the link is back
    startup_s: float = 45.0  # allowance for the agents to start (agent 0's --duration includes it)
    sample_s: float = 2.0  # seconds between RSS samples
    settings: TeamSettings = field(default_factory=lambda: TeamSettings(status_period_s=1.0))
    out: Path | None = None  # run folder; None: a new temporary one (kept)

    def measured_s(self, scenario: str) -> float:
        return self.cut_at_s + self.cut_s + self.after_s if scenario == "cut" else self.run_s

    def order(self) -> list[tuple[str, str]]:
        """(name, scenario) in running order: with capped scenarios, the uncapped team runs first and again last
        (``REFERENCES``), so that each capped run is compared with references on both sides of it in time."""
        order = [(s, s) for s in self.scenarios]
        if "uncapped" in self.scenarios and len(self.scenarios) > 1:
            first, last = ((name, "uncapped") for name in REFERENCES)
            order = [first] + [o for o in order if o[0] != "uncapped"] + [last]
        return order

    def rate(self, scenario: str) -> str | None:
        return None if scenario == "uncapped" else self.cut_rate if scenario == "cut" else scenario


# -- one scenario ------------------------------------------------------------------------------------------------
def run_scenario(cfg: NetnsConfig, scenario: str, coding: str, folder: Path) -> dict[str, Any]:
    """A fresh team on a fresh testbed (module doc); the scenario's figures."""
    s, measured = cfg.settings, cfg.measured_s(scenario)
    marks: dict[str, float] = {}
    with ExitStack() as stack:  # processes, then the testbed, whatever happens
        net = stack.enter_context(Testbed(s.n_agents, shm_root=folder / "shm"))
        net.cap(cfg.rate(scenario))
        team_cfg = write_netns_team(folder, s, net, coding, cfg.map_budget)
        prepare(team_cfg)
        reader = StatusReader(team_cfg, net, folder / "monitor.log")
        stack.callback(reader.close)
        team = NetnsTeam(team_cfg, net, s.threads, duration_s=cfg.startup_s + cfg.warmup_s + measured)
        stack.callback(team.close)
        team.start()
        marks["up"] = wait_up(reader, team, s.n_agents, 240.0)
        marks["t0"] = marks["up"] + cfg.warmup_s
        samples = sample(cfg, scenario, net, team, reader, marks, measured)
        marks["t_end"] = time.time()
        stops = stop_team(team, team_cfg.checkpoint_dir(), wait_s=cfg.startup_s + 60)
        rows = list(reader.rows)
        (folder / "status.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        closes = {a: team.log_text(a).count("Closing transport") for a in range(s.n_agents)}
        departures = cut_events(team, marks) if scenario == "cut" else None
    shm_left = sorted(str(p.relative_to(folder)) for p in (folder / "shm").rglob("*") if p.is_file())
    say(f"{coding}/{scenario}: scoring the final checkpoints")
    scores = collect(
        CollectConfig(
            team=team_cfg,
            checkpoints=team_cfg.checkpoint_dir(),
            out=folder / "collect",
            report=False,
            mesh_voxel=0.1,
            n_samples=20_000,
        )
    ).metrics
    out = summarize(rows, marks, s.n_agents, scenario)
    out.update(
        {
            "marks_s": {k: round(v - marks["t0"], 1) for k, v in marks.items()},
            "rate": cfg.rate(scenario) or "uncapped",
            "startup_s": round(marks["up"] - min(team.started.values()), 1),
            "zenoh_transport_closes": closes,
            "rss_mb": rss_series(samples, marks["t0"]),
            "stops": stops,
            "shared_memory_files_left": shm_left,
            "mean": scores["mean"],
            "fused": scores["fused"],
        }
    )
    if departures is not None:
        out["cut"] = {**departures, **phases(rows, marks, s.n_agents)}
    return out


def wait_up(reader: StatusReader, team: NetnsTeam, n: int, timeout: float) -> float:
    """Until every agent applied a map of every peer (its status says so); the time it happened."""
    deadline = time.monotonic() + timeout
    while not all(reader.applied(i, j) > 0 for i in range(n) for j in range(n) if i != j):
        team.check()
        if time.monotonic() > deadline:
            raise TimeoutError(f"the team did not exchange maps within {timeout:g} s; see {team.logs}")
        time.sleep(0.2)
    return time.time()


def sample(
    cfg: NetnsConfig,
    scenario: str,
    net: Testbed,
    team: NetnsTeam,
    reader: StatusReader,
    marks: dict[str, float],
    measured: float,
) -> list[dict[str, Any]]:
    """RSS every ``sample_s`` until the measurement ends; the cut and the restore on time."""
    samples: list[dict[str, Any]] = []
    end = marks["t0"] + measured
    plan = (
        [("cut", marks["t0"] + cfg.cut_at_s), ("restore", marks["t0"] + cfg.cut_at_s + cfg.cut_s)]
        if scenario == "cut"
        else []
    )
    next_say = time.time()
    while (now := time.time()) < end:
        for what, at in plan:
            if what not in marks and now >= at:
                (net.cut if what == "cut" else net.restore)(2)
                marks[what] = time.time()
                say(f"robot 2's link {'down' if what == 'cut' else 'up again'}")
        row = {"t": now, "rss": {}}
        for a in team.agents:
            got = usage(a.proc.pid)
            if got is not None:
                row["rss"][a.agent_id] = got[0]
        samples.append(row)
        if now >= next_say:
            say(
                f"{scenario}: {now - marks['t0']:.0f}/{measured:g} s, rounds "
                f"{[reader.round(i) for i in range(cfg.settings.n_agents)]}"
            )
            next_say = now + 20
        for a in team.agents:  # agent 0 may end by its --duration a little early; nobody else may
            if a.agent_id != 0 and a.proc.poll() is not None:
                raise RuntimeError(f"agent {a.agent_id} exited during the run; see {a.log}")
        time.sleep(max(0.0, min(cfg.sample_s, end - time.time())))
    return samples


def cut_events(team: NetnsTeam, marks: dict[str, float]) -> dict[str, Any]:
    """Seconds from the cut to each survivor's peer_left of robot 2, and from the restore to its peer_joined."""
    out: dict[str, Any] = {"departure_noticed_s": {}, "return_noticed_s": {}}
    for a in (0, 1):
        left = [
            e["time"] - marks["cut"]
            for e in team.events(a, "peer_left")
            if e.get("peer") == 2 and e["time"] >= marks["cut"]
        ]
        back = [
            e["time"] - marks["restore"]
            for e in team.events(a, "peer_joined")
            if e.get("peer") == 2 and e["time"] >= marks["restore"]
        ]
        out["departure_noticed_s"][str(a)] = round(left[0], 2) if left else None
        out["return_noticed_s"][str(a)] = round(back[0], 2) if back else None
    return out


# -- figures ---------------------------------------------------------------------------------------------------
def window(rows: list[dict[str, Any]], agent: int, t0: float, t1: float) -> list[dict[str, Any]]:
    return [r for r in rows if r["agent"] == agent and t0 <= r["t"] <= t1]


def edge_figures(rows: list[dict[str, Any]], src: int, dst: int, t0: float, t1: float) -> dict[str, Any] | None:
    seen = [(r["t"], r["edges"][str(dst)]) for r in window(rows, src, t0, t1) if str(dst) in r["edges"]]
    if len(seen) < 2:
        return None
    (ta, a), (tb, b) = seen[0], seen[-1]

    def delta(key: str) -> float:
        return (b.get(key) or 0) - (a.get(key) or 0)

    ages = [e["newest_map_age_s"] for _, e in seen if e.get("newest_map_age_s") is not None]
    oldest = max(
        ((e["newest_map_age_s"], t) for t, e in seen if e.get("newest_map_age_s") is not None), default=(None, None)
    )
    delivery = [e["delivery_s"] for _, e in seen if e.get("delivery_s") is not None]
    return {
        "maps_delivered_per_min": round(60 * delta("maps_delivered") / (tb - ta), 1),
        "bytes_per_message": round(delta("bytes_offered") / delta("offered")) if delta("offered") else None,
        "wire_s_mean": b.get("wire_s_mean"),
        "delivery_s": {"median": _median(delivery), "max": max(delivery, default=None)},
        "newest_map_age_s": {
            "median": _median(ages),
            "max": oldest[0],
            "max_at_s": None if oldest[1] is None else round(oldest[1] - t0, 1),
        },
        "rate_bytes_per_s_median": _median([e["rate_bytes_per_s"] for _, e in seen if e.get("rate_bytes_per_s")]),
        "maps_superseded": int(delta("maps_superseded")),
        "timeouts": int(delta("timeouts")),
        "retransmitted_bytes": int(delta("retransmitted_bytes")),
        "probes": int(delta("probes")),
        **{f"{k}_median": _median([e[k] for _, e in seen if e.get(k)]) for k in ("rtt_s", "window_bytes")},
        "queued_bytes_max": max((e.get("queued_bytes") or 0 for _, e in seen), default=0),
    }


def summarize(rows: list[dict[str, Any]], marks: dict[str, float], n: int, scenario: str) -> dict[str, Any]:
    t0, t1 = marks["t0"], marks["t_end"]
    rounds = {}
    for a in range(n):
        w = window(rows, a, t0, t1)
        rounds[str(a)] = (
            round(60 * (w[-1]["round"] - w[0]["round"]) / (w[-1]["t"] - w[0]["t"]), 1) if len(w) > 1 else None
        )
    edges = {f"{i}->{j}": edge_figures(rows, i, j, t0, t1) for i in range(n) for j in range(n) if i != j}
    if scenario == "cut":  # the age of robot 2's maps during its cut says nothing about the transport
        ages = [e["newest_map_age_s"]["max"] for k, e in edges.items() if e and "2" not in k]
    else:
        ages = [e["newest_map_age_s"]["max"] for e in edges.values() if e]
    return {
        "measured_s": round(t1 - t0, 1),
        "rounds_per_min": rounds,
        "rounds_per_min_mean": _mean([v for v in rounds.values() if v is not None]),
        "max_newest_map_age_s": max((a for a in ages if a is not None), default=None),
        "edges": edges,
    }


def phases(rows: list[dict[str, Any]], marks: dict[str, float], n: int) -> dict[str, Any]:
    """Maps delivered per minute on each edge before, during and after robot 2's cut."""
    spans = {
        "before": (marks["t0"], marks["cut"]),
        "during": (marks["cut"], marks["restore"]),
        "after": (marks["restore"], marks["t_end"]),
    }
    out: dict[str, Any] = {}
    for i in range(n):
        for j in range(n):
            if i != j:
                out[f"{i}->{j}"] = {
                    p: (edge_figures(rows, i, j, a, b) or {}).get("maps_delivered_per_min")
                    for p, (a, b) in spans.items()
                }
    return {"delivered_per_min_by_phase": out, "exchange_resumed_s": resumed_after(rows, marks["restore"])}


def resumed_after(rows: list[dict[str, Any]], restore: float) -> float | None:
    """Seconds from the restore to the first status of agent 0 or 1 showing a new map delivered to robot 2."""
    before = {
        a: max(
            (
                (r["edges"].get("2") or {}).get("maps_delivered") or 0
                for r in rows
                if r["agent"] == a and r["t"] <= restore
            ),
            default=0,
        )
        for a in (0, 1)
    }
    later = [
        r["t"] - restore
        for r in rows
        if r["agent"] in (0, 1)
        and r["t"] > restore
        and ((r["edges"].get("2") or {}).get("maps_delivered") or 0) > before[r["agent"]]
    ]
    return round(min(later), 1) if later else None


def rss_series(samples: list[dict[str, Any]], t0: float) -> dict[str, Any]:
    out = {}
    for agent in sorted({a for s in samples for a in s["rss"]}):
        series = [(round(s["t"] - t0, 1), round(s["rss"][agent] / MB, 1)) for s in samples if agent in s["rss"]]
        mbs = [mb for _, mb in series]
        half = series[len(series) // 2 :]
        slope = (
            statistics.linear_regression([t for t, _ in half], [mb for _, mb in half]).slope * 60
            if len(half) > 2
            else None
        )
        out[str(agent)] = {
            "first_mb": mbs[0],
            "max_mb": max(mbs),
            "last_mb": mbs[-1],
            "growth_pct": round(100 * (max(mbs) - mbs[0]) / mbs[0], 1),
            "second_half_slope_mb_per_min": None if slope is None else round(slope, 2),
            "every_10s": series[:: max(1, int(10 / max(0.1, _step(series))))],
        }
    return out


def _step(series: list[tuple[float, float]]) -> float:
    return (series[-1][0] - series[0][0]) / (len(series) - 1) if len(series) > 1 else 1.0


def _median(values: list[float]) -> float | None:
    return round(statistics.median(values), 3) if values else None


def _mean(values: list[float]) -> float | None:
    return round(statistics.fmean(values), 1) if values else None


def run(cfg: NetnsConfig) -> dict[str, Any]:
    began = time.monotonic()
    folder = Path(cfg.out) if cfg.out else Path(tempfile.mkdtemp(prefix="bench_netns_"))
    out: dict[str, Any] = {
        "config": {**asdict(cfg), "out": str(folder)},
        "team": cfg.settings.describe(),
        "tbf": {"burst": TBF_BURST, "latency": TBF_LATENCY, "both_directions": True},
        "load_before": [round(x, 2) for x in os.getloadavg()],
        "runs": {},
        "targets": {},
    }
    for coding in cfg.codings:
        runs = out["runs"][coding] = {}
        for name, scenario in cfg.order():
            say(f"{coding}/{name}: starting")
            runs[name] = run_scenario(cfg, scenario, coding, folder / coding / name)
        out["targets"][coding] = targets(runs)
    stops = [st for runs in out["runs"].values() for r in runs.values() for st in r["stops"]]
    out["stops"] = {
        "clean_with_final_checkpoint": sum(st["clean_with_final_checkpoint"] for st in stops),
        "of": len(stops),
        "max_stop_s": max((st["stop_s"] or 0 for st in stops), default=None),
        "shared_memory_files_left": sum(
            len(r["shared_memory_files_left"]) for runs in out["runs"].values() for r in runs.values()
        ),
    }
    out.update(
        {
            "load_after": [round(x, 2) for x in os.getloadavg()],
            "run_folder": str(folder),
            "wall_s": round(time.monotonic() - began, 1),
        }
    )
    return out


# -- the status reader (runs in the observer's namespace) --------------------------------------------------------
def monitor(config: Path) -> None:
    """Print one JSON line (netns_team.status_row) per status message of the team, until stdin closes."""
    team = load_team_config(config)
    transport = observer_transport(team)
    codec = Codec(team.codec, transport.team_key(), MONITOR_ID)
    done = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.buffer.read(), done.set()), daemon=True).start()
    with ZenohBus(transport, None, receive=("status",), seal=transport.team_seal()) as bus:
        while not done.is_set():
            bus.wait(0.5)
            for item in bus.poll():
                try:
                    body = codec.decode_control(item.payload, sender=item.sender, kind="status").body
                except Rejected:
                    continue  # older than one already read (status goes with congestion control DROP)
                print(json.dumps(status_row(item.sender, body)), flush=True)
    finish_process(0)


D = NetnsConfig()


def main(
    codings: str = typer.Option(",".join(D.codings), "--codings", help="comma-separated [codec] quantize values"),
    scenarios: str = typer.Option(
        ",".join(D.scenarios), "--scenarios", help=f"comma-separated, of {', '.join(SCENARIOS)}"
    ),
    run_s: float = typer.Option(D.run_s, "--run-s"),
    warmup_s: float = typer.Option(D.warmup_s, "--warmup-s"),
    cut_at_s: float = typer.Option(D.cut_at_s, "--cut-at-s"),
    cut_s: float = typer.Option(D.cut_s, "--cut-s"),
    after_s: float = typer.Option(D.after_s, "--after-s"),
    startup_s: float = typer.Option(D.startup_s, "--startup-s"),
    cut_rate: str = typer.Option(D.cut_rate, "--cut-rate"),
    map_budget: str | None = typer.Option(
        None, "--map-budget", help='[transport] map_budget, e.g. "16kB" (default: unset)'
    ),
    out: Path | None = typer.Option(None, "--out", help="run folder (default: a temporary one, kept)"),
    monitor_config: Path | None = typer.Option(None, "--monitor", hidden=True),  # the status reader (observer's netns)
) -> None:
    """Three udon-agents as separate hosts on capped radio-like links (module doc)."""
    if monitor_config:
        return monitor(monitor_config)
    chosen = tuple(scenarios.split(","))
    if set(chosen) - set(SCENARIOS):
        raise typer.BadParameter(f"choose from {', '.join(SCENARIOS)}", param_hint="--scenarios")
    why = available()
    if why is not None:
        raise SystemExit(f"cannot make network namespaces here: {why}")
    torch.set_num_threads(1)  # the agents have the cores
    cfg = replace(
        D,
        codings=tuple(codings.split(",")),
        scenarios=chosen,
        cut_rate=cut_rate,
        map_budget=map_budget,
        out=out,
        run_s=run_s,
        warmup_s=warmup_s,
        cut_at_s=cut_at_s,
        cut_s=cut_s,
        after_s=after_s,
        startup_s=startup_s,
    )
    with cleaning_up_on_signals():  # SIGTERM / SIGHUP unwind like SIGINT: every process and namespace goes
        res = run(cfg)
    print(json.dumps({"command": " ".join(["python", *sys.argv]), **res}, indent=2))


if __name__ == "__main__":
    typer.run(main)
