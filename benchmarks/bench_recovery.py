"""How a live team survives a late join, a partition and its heal, a kill -9 and the restart; prints one JSON object.

Run: ``python benchmarks/bench_recovery.py`` (3 agents, 100 % success; ~20 min on 2 cores); a short check and
the team, measures, phases and exit status: docs/design/survival.md ("What the benchmark does").
"""

from __future__ import annotations

import argparse
import json
import re
import signal
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from live_team import Monitor, Team, TeamSettings, Timeline, first_after, prepare, say, write_team

from udon_mesh.agent.checkpoint import checkpoint_path, read_checkpoint_map
from udon_mesh.agent.config import TeamConfig
from udon_mesh.collect.collector import Collector, TeamView
from udon_mesh.consensus.config import SILENT_EDGES, ConsensusConfig
from udon_mesh.evaluation.plots import plot_consensus_distance
from udon_mesh.processes import AgentFailed


@dataclass(frozen=True)
class RecoveryConfig:
    """One recovery run (the team's settings: live_team.TeamSettings)."""

    agents: int = 3
    success_rate: float = 1.0  # every edge; 1.0: nothing is lost but what the kill and the partition take
    warmup_rounds: int = 60  # R: every agent has done this many rounds (and applied maps of every peer)
    late_join_s: float = 20.0  # the last agent starts this many seconds after the others (0: all together)
    probe_period_s: float = 10.0  # seconds between completion-ratio probes of the late joiner's catch-up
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
    silent_edges: str = ConsensusConfig.silent_edges  # UDON's [consensus] silent_edges: anchor (ours) or drop (the paper)
    control: bool = True  # then an undisturbed team (same settings, same late join) for the same rounds
    kill_first: bool = False  # the kill before the partition (the runs before 2026-12-14)
    out: Path | None = None  # run folder; None: a new temporary one (kept)


# -- the phases ---------------------------------------------------------------------------------------------------
def warm_up(tl: Timeline, n: int, cfg: RecoveryConfig, collector: Collector) -> dict[str, Any]:
    """a. agents 0..n-2 up, the last one ``late_join_s`` later; R rounds done, maps of every peer applied, the
    late joiner caught up (its completion ratio within 1 point of the least complete other's); d_before."""
    mon, team, late = tl.monitor, tl.team, n - 1
    began = time.monotonic()
    first = set(range(n)) if cfg.late_join_s <= 0 else set(range(late))
    mon.wait(lambda: first <= mon.alive(), cfg.startup_timeout_s, "the first agents' liveliness", team.check)
    up_s = time.monotonic() - began
    tl.mark("all up" if len(first) == n else f"agents 0-{late - 1} up")
    if len(first) < n:
        tl.run_for(cfg.late_join_s)
        team.start_agent(late)
        tl.mark(f"late joiner {late} started")
    if tl.run_until(lambda _row: mon.round(late) >= 0, cfg.startup_timeout_s) is None:
        raise TimeoutError(f"agent {late} sent no status within {cfg.startup_timeout_s:g} s")
    t_first = tl.mark(f"agent {late} mapping")
    probes: list[dict[str, Any]] = []  # {"t", "completion": {agent: %}}, one per probe period
    everyone = [(i, j) for i in range(n) for j in range(n) if i != j]

    def caught() -> bool:  # the newest probe shows it caught up (probing stops then)
        return bool(probes) and caught_up(probes[-1]["completion"], late)

    def ready(_row: dict[str, Any]) -> bool:
        if not caught() and (not probes or tl.now() - probes[-1]["t"] >= cfg.probe_period_s):
            probes.append({"t": tl.now(), "completion": {a: m["completion_ratio"]
                                                         for a, m in score_all(tl, collector).items()}})
        return (caught() and all(mon.round(i) >= cfg.warmup_rounds for i in range(n))
                and all(mon.applied(i, j) > 0 for i, j in everyone))

    if tl.run_until(ready, cfg.startup_timeout_s) is None:
        raise TimeoutError(f"the warm-up ({cfg.warmup_rounds} rounds, maps of every peer, the late joiner caught "
                           f"up) did not end within {cfg.startup_timeout_s:g} s: completion {probes[-1]}")
    d_before = statistics.fmean([s["distance"] for s in tl.samples if len(s["live"]) == n][-3:])
    tl.mark("warm-up done")
    done = next(p for p in probes if caught_up(p["completion"], late))
    return {"startup_s": round(up_s, 1), "warmup_s": round(time.monotonic() - began, 1), "d_before": d_before,
            "late_joiner": {"agent": late, "started_after_s": cfg.late_join_s, "caught_up_s": round(done["t"] - t_first, 1),
                            "completion_probes": [{**p, "t": round(p["t"] - t_first, 1)} for p in probes]},
            "rounds": {str(i): mon.round(i) for i in range(n)},
            "frames": {str(i): f"{mon.status(i).get('frames')}/{mon.status(i).get('frames_total')}" for i in range(n)}}


def score_all(tl: Timeline, collector: Collector) -> dict[str, dict[str, float]]:
    """Agent -> udon-collect's metrics (Artifacts, Holes, Completion ratio) of its current snapshot."""
    thetas = tl.monitor.thetas(tl.monitor.alive(), timeout=2.0)
    return {str(a): {k: round(v, 2) for k, v in collector.score(th)[1].items()} for a, th in sorted(thetas.items())}


def rounds_now(mon: Monitor, n: int) -> dict[str, int]:
    """Agent -> the round its newest status reports (where the maps are scored: the control team's too)."""
    return {str(i): mon.round(i) for i in range(n)}


def caught_up(completion: dict[str, float], late: int) -> bool:
    """The late joiner's completion ratio (%) is within 1 point of the least complete other agent's."""
    others = [c for a, c in completion.items() if a != str(late)]
    return str(late) in completion and bool(others) and completion[str(late)] >= min(others) - 1.0


def kill_and_restart(tl: Timeline, n: int, threshold: float, cfg: RecoveryConfig, ckpt_dir: Path,
                     collector: Collector) -> dict[str, Any]:
    """c. kill -9 after a fresh checkpoint, outage, restart with the same command, recovery time; every map
    scored before the kill and at the end of the recovery window."""
    mon, team, k = tl.monitor, tl.team, cfg.kill
    others = [i for i in range(n) if i != k]
    rounds_at = {"before_kill": rounds_now(mon, n)}  # the control team is scored there too
    quality = {"before_kill": score_all(tl, collector)}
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

    tl.run_for(cfg.recovery_bound_s)  # the whole window, also for the comparison with the control team
    rounds_at["after_recovery"] = rounds_now(mon, n)
    quality["after_recovery"] = score_all(tl, collector)
    took = first_after(tl, t_back, recovered)
    resumed = team.events(k, "resumed")
    after = [s["distance"] for s in tl.samples if s["t"] >= t_restart and len(s["live"]) == n]
    return {
        "agent": k, "t_kill": t_kill, "t_restart": t_restart, "t_back": t_back,
        "last_round_before_kill": last_round, "last_checkpoint_round": saved.round,
        "resumed_from_round": resumed[-1]["round"] if resumed else None,
        "continued_at_round": resumed[-1]["continue_round"] if resumed else None,
        "rounds_lost": max(0, last_round - saved.round),  # the status read before the kill can lag its checkpoint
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
        "map_quality": quality,  # agent -> artifacts_cm, holes_cm, completion_ratio of its snapshot
        "map_quality_rounds": rounds_at,  # agent -> its round when the maps were scored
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
    cmd = ([str(exe)] if exe.exists() else [sys.executable, "-m", "udon_mesh.cli.link"]) + [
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
                       connect: str, collector: Collector) -> dict[str, Any]:
    """b. udon-link partition, hold (the others and the cut agent map on), heal, time back to the threshold.
    The cut and the heal count from the moment udon-link is started (the distance "at" them is the last sample
    before); the agents confirm them a few seconds later (udon-link's start-up)."""
    mon, p = tl.monitor, cfg.partition
    others = [i for i in range(n) if i != p]
    rounds_at = {"at_cut": rounds_now(mon, n)}  # the control team is scored there too
    quality = {"at_cut": score_all(tl, collector)}  # every agent's map: nobody's may degrade while cut off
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
    rounds_at["at_heal"] = rounds_now(mon, n)
    quality["at_heal"] = score_all(tl, collector)
    heal_round, d_heal = mon.round(p), tl.samples[-1]["distance"]
    healed = time.monotonic()
    t_heal = tl.mark(f"heal agent {p}")
    heal = udon_link(tl, config, "heal", p, connect, "up", others)
    tl.mark("heal confirmed")

    def back(row: dict[str, Any]) -> bool:
        return len(row["live"]) == n and row["distance"] <= threshold

    tl.run_for(max(0.0, cfg.heal_bound_s - (time.monotonic() - healed)))  # the whole window (the control team)
    tl.run_for(min(10.0, cfg.hold_s / 2))  # rounds after heal for the loss "after"
    quality["at_end"] = score_all(tl, collector)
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
        "map_quality": quality,  # agent -> artifacts_cm, holes_cm, completion_ratio of its snapshot
        "map_quality_rounds": rounds_at,  # agent -> its round when the maps were scored
        "no_map_degraded_while_cut": all(quality["at_heal"][a]["completion_ratio"]
                                         >= quality["at_cut"][a]["completion_ratio"] - 1.0 for a in quality["at_cut"]),
        "loss_not_worse_while_cut": None if None in means else means[0] <= means[1] * 1.05,
        "below_heal_distance_s": (shrank := first_after(tl, t_heal, lambda row: len(row["live"]) == n
                                                         and row["distance"] < d_heal)),
        "shrinks_after_heal": shrank is not None and shrank <= cfg.heal_bound_s,
        "min_distance_after_heal": min((s["distance"] for s in tl.samples if s["t"] >= t_heal
                                        and len(s["live"]) == n), default=None),
        "reconverged_s": reconverged,
        "reconverged": reconverged is not None and reconverged <= cfg.heal_bound_s,
    }


# -- the run -----------------------------------------------------------------------------------------------------
def team_settings(cfg: RecoveryConfig) -> TeamSettings:
    return TeamSettings(n_agents=cfg.agents, success=cfg.success_rate, round_period_s=cfg.round_period_s,
                        silent_edges=cfg.silent_edges)


@contextmanager
def team_run(cfg: RecoveryConfig, folder: Path, prefix: str) -> Iterator[tuple[Timeline, TeamConfig, Collector, dict]]:
    """A team of ``cfg.agents`` in ``folder`` (agents 0..n-2 started; warm_up starts the late joiner) with its
    observer, timeline and scorer (udon-collect's, against the room's GT over the team trajectory); on every way
    out the agents get SIGTERM and their exit codes go into the dict."""
    settings = team_settings(cfg)
    team_cfg = write_team(folder, settings, prefix)
    dataset = prepare(team_cfg)
    ended: dict[str, Any] = {}
    with ExitStack() as stack:  # the agents are stopped and the observer closed, whatever happens
        mon = stack.enter_context(Monitor(team_cfg, dataset))
        team = Team(team_cfg, settings.threads)
        stack.callback(team.close)
        for i in range(cfg.agents if cfg.late_join_s <= 0 else cfg.agents - 1):
            team.start_agent(i)
        tl = Timeline(mon, team, cfg.sample_period_s)
        collector = Collector(TeamView.from_team_config(team_cfg), dataset, folder / "collect", report=False)
        try:
            yield tl, team_cfg, collector, ended
        finally:
            tl.mark("stop (SIGTERM)")
            ended["exit_codes"] = {str(a): c for a, c in team.stop(30.0).items()}


def run(cfg: RecoveryConfig) -> dict[str, Any]:
    """The three phases (module doc), then the control team; every agent is stopped on every way out."""
    began = time.monotonic()
    folder = Path(cfg.out) if cfg.out else Path(tempfile.mkdtemp(prefix="bench_recovery_"))
    n, ref_agent = cfg.agents, min(i for i in range(cfg.agents) if i != cfg.kill)
    out: dict[str, Any] = {"config": {**asdict(cfg), "out": str(folder)},
                           "distance": "mean over agent pairs i < j of RMS(Theta_i - Theta_j) over every [P, F] "
                                       "hash-grid entry, from the live agents' snapshots"}
    with team_run(cfg, folder, "recovery") as (tl, team_cfg, collector, ended):
        out["team"] = team_settings(cfg).describe()
        out["agent_commands"] = [" ".join(tl.team.command(i)) for i in range(n)]
        connect = team_cfg.entry(next(i for i in range(n) if i != cfg.partition)).listen[0]
        try:
            out["warmup"] = warm_up(tl, n, cfg, collector)
            out["threshold"] = threshold = out["warmup"]["d_before"] * (1 + cfg.tolerance)
            if cfg.kill_first:
                out["kill"] = kill_and_restart(tl, n, threshold, cfg, team_cfg.checkpoint_dir(), collector)
            out["partition"] = partition_and_heal(tl, n, threshold, cfg, Path(team_cfg.file), connect, collector)
            if not cfg.kill_first:
                out["kill"] = kill_and_restart(tl, n, threshold, cfg, team_cfg.checkpoint_dir(), collector)
            tl.team.check()
            out["all_alive"] = True
        except (TimeoutError, AgentFailed, RuntimeError) as err:
            out["error"] = str(err)
            out["all_alive"] = not isinstance(err, AgentFailed)
            say(f"failed: {err}")
    out["exit_codes"] = ended["exit_codes"]
    out["all_exit_zero"] = bool(ended["exit_codes"]) and all(c == 0 for c in ended["exit_codes"].values())
    reference = None
    if cfg.control and "error" not in out:
        until = tl.samples[-1]["rounds"].get(str(ref_agent), 0)
        say(f"control: an undisturbed team until agent {ref_agent} has done {until} rounds")
        try:
            probes = {name: rounds[str(ref_agent)] for phase in ("partition", "kill")
                      for name, rounds in out[phase]["map_quality_rounds"].items()}
            out["control"] = control_run(cfg, folder / "control", ref_agent, until, time.monotonic() - began, probes)
            reference = control_reference(out["control"]["series"], ref_agent)
            compare_with_control(out, tl, reference, cfg)
        except (TimeoutError, AgentFailed) as err:
            out["error"] = f"control team: {err}"
            say(f"failed: {out['error']}")
    out["events"] = tl.events
    out["series"] = tl.samples
    out["plot"] = str(plot(tl, out.get("threshold"), reference, folder / "recovery.png"))
    out["run_folder"] = str(folder)
    out["wall_s"] = round(time.monotonic() - began, 1)
    return out


def control_run(cfg: RecoveryConfig, folder: Path, ref_agent: int, until_round: int, bound_s: float,
                probes: dict[str, int]) -> dict:
    """The same team, scene and late join, left alone until agent ``ref_agent`` has done ``until_round`` rounds:
    how far apart the maps drift on their own (the distance grows with training, also without any failure), and
    how their quality changes on its own: every map is scored when ``ref_agent`` reaches each round of ``probes``
    (name -> round: the disturbed team's rounds at the cut, at heal, before the kill and after its recovery)."""
    quality: dict[str, dict] = {}
    with team_run(cfg, folder, "control") as (tl, _team_cfg, collector, ended):
        warmup = warm_up(tl, cfg.agents, cfg, collector)
        for name, at_round in sorted(probes.items(), key=lambda item: item[1]):
            if tl.run_until(lambda _row, r=at_round: tl.monitor.round(ref_agent) >= r, bound_s) is not None:
                quality[name] = score_all(tl, collector)
        if tl.run_until(lambda _row: tl.monitor.round(ref_agent) >= until_round, bound_s) is None:
            say(f"control: agent {ref_agent} did not reach round {until_round} within {bound_s:.0f} s")
    return {"run_folder": str(folder), "warmup": warmup, "until_round": until_round, "exit_codes": ended["exit_codes"],
            "map_quality": quality, "map_quality_round_of_agent": {"agent": ref_agent, **probes},
            "series": [{"t": s["t"], "rounds": s["rounds"], "distance": s["distance"]} for s in tl.samples
                       if len(s["live"]) == cfg.agents]}


def control_reference(series: list[dict], ref_agent: int, window: int = 10) -> Callable[[dict], float | None]:
    """sample -> the control team's distance at the sample's round of ``ref_agent`` (the median of the control
    samples within ``window`` rounds of it), None outside the control's rounds."""
    points = [(s["rounds"][str(ref_agent)], s["distance"]) for s in series if str(ref_agent) in s["rounds"]]

    def at(row: dict[str, Any]) -> float | None:
        r = row.get("rounds", {}).get(str(ref_agent))
        near = [d for rr, d in points if r is not None and abs(rr - r) <= window]
        return statistics.median(near) if near else None

    return at


def compare_with_control(out: dict[str, Any], tl: Timeline, reference: Callable[[dict], float | None],
                         cfg: RecoveryConfig) -> None:
    """Recovery and reconvergence against the control team at the same round (within the tolerance)."""
    n = cfg.agents

    def agrees(row: dict[str, Any]) -> bool:
        ref = reference(row)
        return len(row["live"]) == n and ref is not None and row["distance"] <= ref * (1 + cfg.tolerance)

    kill, part = out["kill"], out["partition"]
    before = [s for s in tl.samples if s["t"] < kill["t_kill"] and len(s["live"]) == n][-3:]
    kill["control_distance_at_kill"] = _mean_or_none([reference(s) for s in before])
    took = first_after(tl, kill["t_back"], agrees)
    kill["recovery_vs_control_s"] = took
    kill["recovered_vs_control"] = took is not None and took <= cfg.recovery_bound_s
    took = first_after(tl, part["t_heal"], agrees)
    part["reconverged_vs_control_s"] = took
    part["reconverged_vs_control"] = took is not None and took <= cfg.heal_bound_s
    # the maps agree after heal when the distance shrinks again, or when it never grew beyond the control's
    part["agrees_after_heal"] = part["shrinks_after_heal"] or part["reconverged_vs_control"]
    part["control_distance_at_end"] = _mean_or_none([reference(s) for s in tl.samples[-5:]])
    # what the cut did to each map's completion, beside what the same rounds did to the undisturbed team's
    part["completion_change_while_cut"] = completion_change(part["map_quality"])
    part["control_completion_change"] = completion_change(out["control"]["map_quality"])
    # what the kill left in the maps: each map minus the control team's at the same round of agent ref
    kill["map_quality_minus_control"] = quality_minus(kill["map_quality"], out["control"]["map_quality"])


def quality_minus(quality: dict[str, dict], control: dict[str, dict]) -> dict[str, dict]:
    """Probe -> agent -> metric -> this team's value minus the control team's (same agent, same probe)."""
    out = {}
    for probe in sorted(quality.keys() & control.keys()):
        mine, theirs = quality[probe], control[probe]
        out[probe] = {a: {k: round(v - theirs[a][k], 2) for k, v in mine[a].items() if k in theirs[a]}
                      for a in sorted(mine.keys() & theirs.keys())}
    return out


def completion_change(quality: dict[str, dict]) -> dict[str, float] | None:
    """Agent -> completion ratio at heal minus at the cut (points), None without both scorings."""
    if not {"at_cut", "at_heal"} <= quality.keys():
        return None
    return {a: round(quality["at_heal"][a]["completion_ratio"] - q["completion_ratio"], 2)
            for a, q in quality["at_cut"].items() if a in quality["at_heal"]}


def _mean_or_none(values: list[float | None]) -> float | None:
    got = [v for v in values if v is not None]
    return statistics.fmean(got) if got else None


def plot(tl: Timeline, threshold: float | None, reference: Callable[[dict], float | None] | None, path: Path) -> Path:
    times = [s["t"] for s in tl.samples]
    lines = {"consensus distance (live agents)": [s["distance"] for s in tl.samples]}
    if reference is not None:
        lines["undisturbed team at the same round"] = [reference(s) for s in tl.samples]
    for a in range(tl.team.n_agents):
        lines[f"agent {a} to the others"] = [s["to_others"].get(str(a)) for s in tl.samples]
    if threshold is not None:
        lines["threshold: d_before x (1 + tolerance)"] = [threshold] * len(times)
    return plot_consensus_distance(times, lines, path, events=[(e["t"], e["event"]) for e in tl.events],
                                   title="bench_recovery: consensus distance over time", log_y="linear")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    d = RecoveryConfig()
    ap.add_argument("--agents", type=int, default=d.agents)
    ap.add_argument("--success-rate", type=float, default=d.success_rate)
    ap.add_argument("--warmup-rounds", type=int, default=d.warmup_rounds)
    ap.add_argument("--late-join", type=float, default=d.late_join_s,
                    help="seconds after the others that the last agent starts (0: together)")
    ap.add_argument("--kill", type=int, default=d.kill, help="agent to kill -9 and restart")
    ap.add_argument("--outage", type=float, default=d.outage_s, help="seconds it stays dead")
    ap.add_argument("--recovery-bound", type=float, default=d.recovery_bound_s)
    ap.add_argument("--partition", type=int, default=d.partition, help="agent to cut off")
    ap.add_argument("--hold", type=float, default=d.hold_s, help="seconds the partition is held")
    ap.add_argument("--heal-bound", type=float, default=d.heal_bound_s)
    ap.add_argument("--tolerance", type=float, default=d.tolerance)
    ap.add_argument("--sample-period", type=float, default=d.sample_period_s)
    ap.add_argument("--round-period", type=float, default=d.round_period_s)
    ap.add_argument("--silent-edges", choices=SILENT_EDGES, default=d.silent_edges,
                    help="UDON's [consensus] silent_edges: anchor (ours, the default) or drop (the paper; "
                    "docs/agents-toml.md)")
    ap.add_argument("--kill-first", action="store_true",
                    help="the kill -9 before the partition (default: the partition first, on a team only the "
                    "late join has touched)")
    ap.add_argument("--no-control", action="store_true",
                    help="skip the undisturbed control team (then only the pre-crash threshold is checked)")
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
        round_period_s=args.round_period, late_join_s=args.late_join, silent_edges=args.silent_edges, control=not args.no_control, kill_first=args.kill_first, out=args.out))
    print(json.dumps({"command": " ".join(["python", *sys.argv]), **res}, indent=2))
    kill, part = res.get("kill", {}), res.get("partition", {})
    which = "_vs_control" if "control" in res else ""  # without a control: the pre-crash threshold
    ok = ("error" not in res and res["all_alive"] and res["all_exit_zero"] and kill.get("recovered" + which)
          and kill.get("resumed_from_last_checkpoint") and kill.get("others_kept_mapping")
          and part.get("agrees_after_heal", part.get("shrinks_after_heal")) and part.get("all_kept_mapping")
          and part.get("no_map_degraded_while_cut")
          and part.get("exchange_with_cut_agent_stopped"))  # reconvergence after heal is reported, not required
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
