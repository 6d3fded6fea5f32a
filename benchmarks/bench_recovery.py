"""How fast a live team recovers from a kill -9 and from a partition; prints one JSON object.

Run: ``.venv/bin/python benchmarks/bench_recovery.py`` (defaults: 3 agents, 100 % success; 6-10 min on 2 cores,
most of it the two bounded waits), or a short check:
``--warmup-rounds 20 --outage 8 --hold 15 --recovery-bound 90 --heal-bound 90`` (~3-4 min on 2 busy cores).

The team: ``--agents`` udon-agent processes (benchmarks/live_team.py: real processes, real Zenoh on loopback,
explicit endpoints, multicast off) on a 30-frame synthetic room of 64 x 48 (10 frames per agent: every agent has
streamed its share before the warm-up ends, so what the map does below is consensus, not new frames), a
4096-entry grid, 128 rays, B = 10 (UDON's; with B = 2 at 100 % success the duals grow every round and the
distance climbs without a plateau), one round per 0.5 s at most, a checkpoint every 10 rounds, every edge at
``--success-rate`` (100 % by default: the distance then settles at a plateau, so "back at its level before" is
a clear event, and what the kill and the partition do is not hidden by lost messages).

The measure: the consensus distance, the mean over agent pairs i < j of RMS(Theta_i - Theta_j) over every entry
of the [P, F] hash-grid table (the simulator's consensus_distance), between the snapshot maps of the live
agents, fetched by a read-only observer in this process (LiveSource, as udon-collect does) every
``--sample-period`` seconds; also each agent's mean distance to the others. Entries no agent has touched stay at
the common initial map and count as 0: compare distances within one run, not across map sizes.

Phases (t = seconds since the agents were started):

a. warm-up: until every agent has done ``--warmup-rounds`` rounds and applied maps of every peer.
   d_before = the mean distance of the last 3 samples of the warm-up; threshold = d_before x (1 + tolerance).
b. kill -9 of agent ``--kill`` right after its status reports a new checkpoint; the others map on for
   ``--outage`` s (their rounds must advance); the same command starts it again. Reported: its last checkpoint
   round, the round it resumed from and continued at, rounds lost, seconds from restart to its first round, and
   the recovery time: seconds from that first round until the distance of all agents is <= threshold (also
   counted from the restart and from the kill; failure if not within ``--recovery-bound`` s).
c. ``udon-link partition`` of agent ``--partition`` (its edges to every other agent go down; run again if an
   agent's status does not show the new policy) for ``--hold`` s: everyone must keep mapping and the exchange
   with the cut agent must stop; its reconstruction loss (status messages, mean over rounds) before / during /
   after the cut; the distance at the cut and at heal. Then ``udon-link heal``: seconds until the distance is
   below its value at heal and until it is <= threshold (failure if not within ``--heal-bound`` s).

Output: the measures, the time series (t, distance, live agents, event, distance of each agent to the others)
and recovery.png in the run folder (distance over time, events marked). Exit status 1 when a recovery does not
happen in its bound, an agent crashed or exited non-zero after SIGTERM, did not resume from its checkpoint, the
others stopped mapping, or the partition did not stop the exchange.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from contextlib import ExitStack
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

import torch

from live_team import (
    Monitor, Team, TeamSettings, consensus_distance, distance_to_others, pairwise_rms, prepare, say, write_team,
)
from udon_mesh.agent.checkpoint import checkpoint_path, read_checkpoint_map
from udon_mesh.processes import AgentFailed
from udon_mesh.evaluation.plots import plot_consensus_distance


@dataclass(frozen=True)
class RecoveryConfig:
    """One recovery run (the team's settings: live_team.TeamSettings)."""

    agents: int = 3
    success_rate: float = 1.0  # every edge; 1.0: nothing is lost but what the kill and the partition take
    warmup_rounds: int = 60  # R: every agent has done this many rounds (and applied maps of every peer)
    kill: int = 1  # the agent killed with SIGKILL and restarted
    outage_s: float = 30.0  # seconds it stays dead (the others map on)
    recovery_bound_s: float = 180.0  # from its first round after the restart, for the distance to reach the threshold
    partition: int = 2  # the agent cut off with udon-link partition
    hold_s: float = 60.0  # seconds the partition is held
    heal_bound_s: float = 180.0  # from heal, for the distance to reach the threshold
    tolerance: float = 0.1  # threshold = d_before x (1 + tolerance): the distance fluctuates round to round
    sample_period_s: float = 1.0  # seconds between distance samples
    round_period_s: float = 0.5  # minimum seconds per agent round
    startup_timeout_s: float = 300.0  # for every agent to come up (torch import on busy cores)
    out: Path | None = None  # run folder; None: a new temporary one (kept)


class Timeline:
    """Distance samples and events of the run (t: seconds since the agents were started)."""

    def __init__(self, monitor: Monitor, team: Team, cfg: RecoveryConfig):
        self.monitor, self.team, self.cfg = monitor, team, cfg
        self.t0 = time.monotonic()
        self.samples: list[dict[str, Any]] = []  # {"t", "distance", "live", "event", "to_others"}
        self.events: list[dict[str, Any]] = []  # {"t", "event", "distance"}
        self._pending: list[str] = []  # events that the next sample carries

    def now(self) -> float:
        return round(time.monotonic() - self.t0, 2)

    def mark(self, event: str) -> float:
        """Note ``event`` now (the next sample carries it too); returns its t."""
        t = self.now()
        last = self.samples[-1]["distance"] if self.samples else None
        self.events.append({"t": t, "event": event, "distance": last})
        self._pending.append(event)
        say(f"t={t:.1f}s {event} (distance {_fmt(last)})")
        return t

    def sample(self) -> dict[str, Any]:
        """Fetch the live agents' snapshots and record their consensus distance."""
        live = self.monitor.alive()
        thetas = self.monitor.thetas(live, timeout=2.0) if live else {}
        pairs = pairwise_rms(thetas)
        row = {"t": self.now(), "distance": consensus_distance(pairs), "live": sorted(thetas),
               "event": ", ".join(self._pending) or None,
               "to_others": {str(a): round(d, 6) for a, d in distance_to_others(pairs).items()}}
        self._pending = []
        self.samples.append(row)
        return row

    def run_until(self, done: Callable[[dict[str, Any]], bool], bound_s: float) -> float | None:
        """Sample every sample period (status messages pumped meanwhile) until ``done(sample)``; the seconds it
        took, or None after ``bound_s``."""
        began = time.monotonic()
        while True:
            fresh = self.samples and not self._pending and self.now() - self.samples[-1]["t"] < 0.3
            row = self.samples[-1] if fresh else self.sample()
            if done(row):
                return round(time.monotonic() - began, 2)
            if time.monotonic() - began > bound_s:
                return None
            deadline = time.monotonic() + self.cfg.sample_period_s
            while (left := deadline - time.monotonic()) > 0:
                self.team.check()
                self.monitor.pump(min(left, 0.25))

    def run_for(self, seconds: float) -> None:
        began = time.monotonic()
        self.run_until(lambda _row: time.monotonic() - began >= seconds, seconds + 60)

    def run_process(self, cmd: list[str], log: Path) -> tuple[int, str]:
        """Run ``cmd`` (output into ``log``), sampling meanwhile; (exit status, output). Killed on any way out."""
        with open(log, "wb") as f:
            proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT, env=_env())
        try:
            self.run_until(lambda _row: proc.poll() is not None, 120)
            code = proc.wait(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        return code, log.read_text(errors="replace")


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.3g}"


# -- the phases ---------------------------------------------------------------------------------------------------
def warm_up(tl: Timeline, n: int, cfg: RecoveryConfig) -> dict[str, Any]:
    """a. every agent up, R rounds done, maps of every peer applied; d_before."""
    mon = tl.monitor
    began = time.monotonic()
    mon.wait(lambda: mon.alive() == set(range(n)), cfg.startup_timeout_s, "every agent's liveliness", tl.team.check)
    up_s = time.monotonic() - began
    tl.mark("all up")
    everyone = [(i, j) for i in range(n) for j in range(n) if i != j]
    took = tl.run_until(lambda _row: all(mon.round(i) >= cfg.warmup_rounds for i in range(n))
                        and all(mon.applied(i, j) > 0 for i, j in everyone), cfg.startup_timeout_s)
    if took is None:
        raise TimeoutError(f"the warm-up ({cfg.warmup_rounds} rounds, maps of every peer) did not end within "
                           f"{cfg.startup_timeout_s:g} s")
    d_before = statistics.fmean([s["distance"] for s in tl.samples if len(s["live"]) == n][-3:])
    tl.mark("warm-up done")
    return {"startup_s": round(up_s, 1), "warmup_s": round(time.monotonic() - began, 1), "d_before": d_before,
            "rounds": {str(i): mon.round(i) for i in range(n)},
            "frames": {str(i): f"{mon.status(i).get('frames')}/{mon.status(i).get('frames_total')}" for i in range(n)}}


def kill_and_restart(tl: Timeline, n: int, threshold: float, cfg: RecoveryConfig, ckpt_dir: Path) -> dict[str, Any]:
    """b. kill -9 after a fresh checkpoint, outage, restart with the same command, recovery time."""
    mon, team, k = tl.monitor, tl.team, cfg.kill
    others = [i for i in range(n) if i != k]
    before = mon.status(k).get("checkpoint_round") or 0
    mon.wait(lambda: (mon.status(k).get("checkpoint_round") or 0) > before, 120, f"agent {k}'s next checkpoint",
             team.check)
    last_round = mon.round(k)
    team.kill(k)
    killed = time.monotonic()
    t_kill = tl.mark(f"kill -9 agent {k}")
    saved = read_checkpoint_map(checkpoint_path(ckpt_dir, k))
    gone_s = mon.wait(lambda: k not in mon.alive(), 30, f"agent {k}'s liveliness to go", team.check)
    rounds_at_kill = {i: mon.round(i) for i in others}
    tl.run_for(cfg.outage_s)
    advanced = {str(i): mon.round(i) - rounds_at_kill[i] for i in others}
    mon.forget(k)
    team.start_agent(k)
    restarted = time.monotonic()
    t_restart = tl.mark(f"restart agent {k}")
    if tl.run_until(lambda _row: mon.round(k) >= 0, cfg.startup_timeout_s) is None:  # its first status message
        raise TimeoutError(f"the restarted agent {k} sent no status within {cfg.startup_timeout_s:g} s")
    back = time.monotonic()
    t_back = tl.mark(f"agent {k} back (first round done)")

    def recovered(row: dict[str, Any]) -> bool:
        return len(row["live"]) == n and row["distance"] <= threshold

    took = None
    if tl.run_until(recovered, cfg.recovery_bound_s) is not None:
        took = first_after(tl, t_back, recovered)
        tl.mark(f"recovered ({took:.0f} s after agent {k} was back)")
    resumed = team.events(k, "resumed")
    after = [s["distance"] for s in tl.samples if s["t"] >= t_restart and len(s["live"]) == n]
    return {
        "agent": k, "t_kill": t_kill, "t_restart": t_restart,
        "last_round_before_kill": last_round, "last_checkpoint_round": saved.round,
        "resumed_from_round": resumed[-1]["round"] if resumed else None,
        "continued_at_round": resumed[-1]["continue_round"] if resumed else None,
        "rounds_lost": last_round - saved.round,
        "resumed_from_last_checkpoint": bool(resumed) and resumed[-1]["round"] == saved.round,
        "liveliness_gone_s": round(gone_s, 2),
        "others_rounds_during_outage": advanced,
        "others_kept_mapping": all(v >= 2 for v in advanced.values()),
        "restart_to_first_round_s": round(back - restarted, 1),
        "max_distance_after_restart": max(after) if after else None,
        "recovery_s": took,  # from the restarted agent's first status message
        "recovery_s_from_restart": None if took is None else round(back - restarted + took, 1),
        "recovery_s_from_kill": None if took is None else round(back - killed + took, 1),
        "recovered": took is not None,
    }


def udon_link(tl: Timeline, config: Path, action: str, agent: int, connect: str, expect: str,
              others: list[int]) -> dict[str, Any]:
    """``udon-link ACTION AGENT`` as a process (as an operator types it), sampling meanwhile, until every agent's
    status message shows the policy version it published; its output must show every edge between ``agent``
    and ``others`` in state ``expect`` ("DOWN" or "up"). udon-link confirms the agents its own session sees;
    one it missed never adopts the table (peers hand tables over only when one joins), so it is run again, up to
    3 times, as an operator would. Returns the version, the seconds, and the agents that missed each run."""
    mon, n = tl.monitor, len(others) + 1
    exe = Path(sys.executable).with_name("udon-link")
    cmd = ([str(exe)] if exe.exists() else [sys.executable, "-m", "transport.link_cli"]) + [
        action, str(agent), "--config", str(config), "--connect", connect, "--timeout", "15"]
    edges = [(agent, o) for o in others] + [(o, agent) for o in others]
    began, missed = time.monotonic(), []
    for run_no in range(3):
        code, output = tl.run_process(cmd, config.parent / "logs" / f"udon-link-{action}-{run_no}.log")
        found = re.search(r"policy version (\d+)", output)
        if code != 0 or not found or not all(f"{s} -> {d}: {expect}" in output for s, d in edges):
            raise RuntimeError(f"`{' '.join(cmd)}` did not set every edge of agent {agent} {expect} (exit {code}):\n"
                               f"{output}")
        version = int(found.group(1))
        try:
            mon.wait(lambda: all(mon.status(i).get("policy_version") == version for i in range(n)), 15,
                     f"every agent's status to show link policy version {version}", tl.team.check)
            return {"version": version, "seconds": round(time.monotonic() - began, 1), "missed": missed}
        except TimeoutError:
            missed.append({str(i): mon.status(i).get("policy_version") for i in range(n)
                           if mon.status(i).get("policy_version") != version})
            say(f"udon-link {action} {agent}: policy version {version} not adopted by {missed[-1]} (agent: its "
                "version); running it again")
    raise RuntimeError(f"after 3 runs of `udon-link {action} {agent}` agents still run another policy: {missed}")


def partition_and_heal(tl: Timeline, n: int, threshold: float, cfg: RecoveryConfig, config: Path,
                       connect: str) -> dict[str, Any]:
    """c. udon-link partition, hold (the others and the cut agent map on), heal, time back to the threshold.
    The cut and the heal count from the moment udon-link is started (the distance "at" them is the last sample
    before); the agents confirm them a few seconds later (udon-link's start-up)."""
    mon, p = tl.monitor, cfg.partition
    others = [i for i in range(n) if i != p]
    d_cut = tl.samples[-1]["distance"]
    t_cut = tl.mark(f"partition agent {p}")
    cut = udon_link(tl, config, "partition", p, connect, "DOWN", others)
    cut_round, cut_at = mon.round(p), time.monotonic()
    tl.mark("cut confirmed")
    tl.run_for(min(3.0, cfg.hold_s / 4))  # maps that passed before the cut are applied by now

    def exchange() -> dict[str, int]:
        return {"applied_by_cut_agent": mon.applied(p), **{f"applied_by_{i}_from_cut_agent": mon.applied(i, p)
                                                           for i in others}}

    frozen, rounds = exchange(), {i: mon.round(i) for i in range(n)}
    tl.run_for(max(0.0, cfg.hold_s - (time.monotonic() - cut_at)))
    advanced, still = {str(i): mon.round(i) - rounds[i] for i in range(n)}, exchange()
    heal_round, d_heal = mon.round(p), tl.samples[-1]["distance"]
    healed = time.monotonic()
    t_heal = tl.mark(f"heal agent {p}")
    heal = udon_link(tl, config, "heal", p, connect, "up", others)
    tl.mark("heal confirmed")

    def back(row: dict[str, Any]) -> bool:
        return len(row["live"]) == n and row["distance"] <= threshold

    if tl.run_until(back, max(0.0, cfg.heal_bound_s - (time.monotonic() - healed))) is not None:
        tl.mark(f"reconverged ({first_after(tl, t_heal, back):.0f} s after heal)")
    tl.run_for(min(10.0, cfg.hold_s / 2))  # rounds after heal for the loss "after"
    held = heal_round - cut_round
    loss = {"before": mon.loss(p, cut_round - held, cut_round), "during": mon.loss(p, cut_round, heal_round),
            "after": mon.loss(p, heal_round, mon.round(p))}
    during = [s["distance"] for s in tl.samples if t_cut <= s["t"] <= t_heal and s["distance"] is not None]
    means = (loss["during"]["mean"], loss["before"]["mean"])
    reconverged = first_after(tl, t_heal, back)
    return {
        "agent": p, "t_cut": t_cut, "t_heal": t_heal, "udon_link_partition": cut, "udon_link_heal": heal,
        "distance_at_cut": d_cut, "distance_at_heal": d_heal, "max_distance_while_cut": max(during, default=None),
        "distance_at_end": statistics.fmean(s["distance"] for s in tl.samples[-5:]),  # mean of the last 5 samples
        "rounds_while_cut": advanced,
        "all_kept_mapping": all(v >= 2 for v in advanced.values()),
        "exchange_with_cut_agent_stopped": frozen == still,
        "reconstruction_loss": loss,
        "loss_not_worse_while_cut": None if None in means else means[0] <= means[1] * 1.05,
        "below_heal_distance_s": first_after(tl, t_heal, lambda row: len(row["live"]) == n
                                             and row["distance"] < d_heal),
        "reconverged_s": reconverged,
        "reconverged": reconverged is not None and reconverged <= cfg.heal_bound_s,
    }


def first_after(tl: Timeline, t0: float, done: Callable[[dict[str, Any]], bool]) -> float | None:
    """Seconds from ``t0`` to the first sample at or after it for which ``done(sample)``; None if none is."""
    return next((round(s["t"] - t0, 1) for s in tl.samples if s["t"] >= t0 and done(s)), None)


# -- the run -----------------------------------------------------------------------------------------------------
def run(cfg: RecoveryConfig) -> dict[str, Any]:
    """The three phases (module doc); every agent is stopped on every way out."""
    began = time.monotonic()
    folder = Path(cfg.out) if cfg.out else Path(tempfile.mkdtemp(prefix="bench_recovery_"))
    settings = TeamSettings(n_agents=cfg.agents, success=cfg.success_rate, round_period_s=cfg.round_period_s)
    team_cfg = write_team(folder, settings, "recovery")
    n, config = cfg.agents, Path(team_cfg.file)
    dataset = prepare(team_cfg)
    out: dict[str, Any] = {"config": {**asdict(cfg), "out": str(folder)}, "team": settings.describe(),
                           "distance": "mean over agent pairs i < j of RMS(Theta_i - Theta_j) over every [P, F] "
                                       "hash-grid entry, from the live agents' snapshots"}
    connect = team_cfg.entry(next(i for i in range(n) if i != cfg.partition)).listen[0]
    with ExitStack() as stack:  # the agents are stopped and the observer closed, whatever happens
        mon = stack.enter_context(Monitor(team_cfg, dataset))
        team = Team(team_cfg, settings.threads)
        stack.callback(team.close)
        team.start()
        tl = Timeline(mon, team, cfg)
        out["agent_commands"] = [" ".join(team.command(i)) for i in range(n)]
        try:
            out["warmup"] = warm_up(tl, n, cfg)
            out["threshold"] = threshold = out["warmup"]["d_before"] * (1 + cfg.tolerance)
            out["kill"] = kill_and_restart(tl, n, threshold, cfg, team_cfg.checkpoint_dir())
            out["partition"] = partition_and_heal(tl, n, threshold, cfg, config, connect)
            team.check()
            out["all_alive"] = True
        except (TimeoutError, AgentFailed, RuntimeError) as err:
            out["error"] = str(err)
            out["all_alive"] = not isinstance(err, AgentFailed)
            say(f"failed: {err}")
        tl.mark("stop (SIGTERM)")
        codes = team.stop(30.0)
    out["exit_codes"] = {str(a): c for a, c in codes.items()}
    out["all_exit_zero"] = bool(codes) and all(c == 0 for c in codes.values())
    out["events"] = tl.events
    out["series"] = tl.samples
    out["plot"] = str(plot(tl, out.get("threshold"), folder / "recovery.png"))
    out["run_folder"] = str(folder)
    out["wall_s"] = round(time.monotonic() - began, 1)
    return out


def plot(tl: Timeline, threshold: float | None, path: Path) -> Path:
    times = [s["t"] for s in tl.samples]
    lines = {"consensus distance (live agents)": [s["distance"] for s in tl.samples]}
    for a in range(tl.team.n_agents):
        lines[f"agent {a} to the others"] = [s["to_others"].get(str(a)) for s in tl.samples]
    if threshold is not None:
        lines["threshold: d_before x (1 + tolerance)"] = [threshold] * len(times)
    return plot_consensus_distance(times, lines, path, events=[(e["t"], e["event"]) for e in tl.events],
                                   title="bench_recovery: consensus distance over time", log_y="linear")


def _env() -> dict[str, str]:
    """The environment of udon-link: this repository on PYTHONPATH, wide lines (its edge list is parsed)."""
    return {**os.environ, "COLUMNS": "200", "PYTHONPATH": os.pathsep.join(
        filter(None, (str(Path(__file__).resolve().parents[1]), os.environ.get("PYTHONPATH"))))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    d = RecoveryConfig()
    ap.add_argument("--agents", type=int, default=d.agents)
    ap.add_argument("--success-rate", type=float, default=d.success_rate)
    ap.add_argument("--warmup-rounds", type=int, default=d.warmup_rounds)
    ap.add_argument("--kill", type=int, default=d.kill, help="agent to kill -9 and restart")
    ap.add_argument("--outage", type=float, default=d.outage_s, help="seconds it stays dead")
    ap.add_argument("--recovery-bound", type=float, default=d.recovery_bound_s)
    ap.add_argument("--partition", type=int, default=d.partition, help="agent to cut off")
    ap.add_argument("--hold", type=float, default=d.hold_s, help="seconds the partition is held")
    ap.add_argument("--heal-bound", type=float, default=d.heal_bound_s)
    ap.add_argument("--tolerance", type=float, default=d.tolerance)
    ap.add_argument("--sample-period", type=float, default=d.sample_period_s)
    ap.add_argument("--round-period", type=float, default=d.round_period_s)
    ap.add_argument("--out", type=Path, default=None, help="run folder (default: a temporary one, kept)")
    args = ap.parse_args()
    if not (args.agents >= 2 and 0 <= args.kill < args.agents and 0 <= args.partition < args.agents):
        ap.error("--agents must be >= 2, and --kill and --partition agent ids below it")
    torch.set_num_threads(1)  # the agents have the cores
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # through the ExitStack: the agents are stopped
    res = run(RecoveryConfig(
        agents=args.agents, success_rate=args.success_rate, warmup_rounds=args.warmup_rounds, kill=args.kill,
        outage_s=args.outage, recovery_bound_s=args.recovery_bound, partition=args.partition, hold_s=args.hold,
        heal_bound_s=args.heal_bound, tolerance=args.tolerance, sample_period_s=args.sample_period,
        round_period_s=args.round_period, out=args.out))
    print(json.dumps({"command": " ".join(["python", *sys.argv]), **res}, indent=2))
    kill, part = res.get("kill", {}), res.get("partition", {})
    ok = ("error" not in res and res["all_alive"] and res["all_exit_zero"] and kill.get("recovered")
          and kill.get("resumed_from_last_checkpoint") and kill.get("others_kept_mapping")
          and part.get("reconverged") and part.get("all_kept_mapping") and part.get("exchange_with_cut_agent_stopped"))
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
