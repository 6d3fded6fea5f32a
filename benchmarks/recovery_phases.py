"""The phases of bench_recovery's run on a live team, each returning its measures and checks as a dict: the
warm-up with a late joiner, a partition and its heal (through udon-link, as an operator types it), a kill -9 and
the restart (docs/design/survival.md, "What the benchmark does")."""

from __future__ import annotations

import re
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from live_team import Monitor, Timeline, first_after, say

from udon_mesh.agent.checkpoint import checkpoint_path, read_checkpoint_map
from udon_mesh.collect.collector import Collector
from udon_mesh.consensus.config import SILENT_EDGES, ConsensusConfig
from udon_mesh.errors import ConfigError


@dataclass(frozen=True)
class RecoveryConfig:
    """One recovery run (the team's settings: live_team.TeamSettings)."""

    agents: int = 3
    # link success rate of every edge; 1.0: nothing is lost but what the kill and the partition take
    success_rate: float = 1.0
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
    # UDON's [consensus] silent_edges: anchor (ours, the default) or drop (the paper; docs/agents-toml.md)
    silent_edges: str = ConsensusConfig.silent_edges
    # an undisturbed control team after the run (same settings, same late join) for the same rounds; without it
    # only the pre-crash threshold is checked
    control: bool = True
    # the kill -9 before the partition (the runs before 2026-12-14; default: the partition first, on a team only
    # the late join has touched)
    kill_first: bool = False
    out: Path | None = None  # run folder; None: a new temporary one (kept)

    def __post_init__(self) -> None:
        if not (self.agents >= 2 and 0 <= self.kill < self.agents and 0 <= self.partition < self.agents):
            raise ConfigError("--agents must be >= 2, and --kill and --partition agent ids below it")
        if self.silent_edges not in SILENT_EDGES:
            raise ConfigError(f"--silent-edges must be one of {', '.join(SILENT_EDGES)}, got {self.silent_edges!r}")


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
            probes.append(
                {"t": tl.now(), "completion": {a: m["completion_ratio"] for a, m in score_all(tl, collector).items()}}
            )
        return (
            caught()
            and all(mon.round(i) >= cfg.warmup_rounds for i in range(n))
            and all(mon.applied(i, j) > 0 for i, j in everyone)
        )

    if tl.run_until(ready, cfg.startup_timeout_s) is None:
        raise TimeoutError(
            f"the warm-up ({cfg.warmup_rounds} rounds, maps of every peer, the late joiner caught "
            f"up) did not end within {cfg.startup_timeout_s:g} s: completion {probes[-1]}"
        )
    d_before = statistics.fmean([s["distance"] for s in tl.samples if len(s["live"]) == n][-3:])
    tl.mark("warm-up done")
    done = next(p for p in probes if caught_up(p["completion"], late))
    return {
        "startup_s": round(up_s, 1),
        "warmup_s": round(time.monotonic() - began, 1),
        "d_before": d_before,
        "late_joiner": {
            "agent": late,
            "started_after_s": cfg.late_join_s,
            "caught_up_s": round(done["t"] - t_first, 1),
            "completion_probes": [{**p, "t": round(p["t"] - t_first, 1)} for p in probes],
        },
        "rounds": {str(i): mon.round(i) for i in range(n)},
        "frames": {str(i): f"{mon.status(i).get('frames')}/{mon.status(i).get('frames_total')}" for i in range(n)},
    }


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


def kill_and_restart(
    tl: Timeline, n: int, threshold: float, cfg: RecoveryConfig, ckpt_dir: Path, collector: Collector
) -> dict[str, Any]:
    """c. kill -9 after a fresh checkpoint, outage, restart with the same command, recovery time; every map
    scored before the kill and at the end of the recovery window."""
    mon, team, k = tl.monitor, tl.team, cfg.kill
    others = [i for i in range(n) if i != k]
    rounds_at = {"before_kill": rounds_now(mon, n)}  # the control team is scored there too
    quality = {"before_kill": score_all(tl, collector)}
    before = mon.status(k).get("checkpoint_round") or 0
    mon.wait(
        lambda: (mon.status(k).get("checkpoint_round") or 0) > before, 120, f"agent {k}'s next checkpoint", team.check
    )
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
        "agent": k,
        "t_kill": t_kill,
        "t_restart": t_restart,
        "t_back": t_back,
        "last_round_before_kill": last_round,
        "last_checkpoint_round": saved.round,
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


def udon_link(
    tl: Timeline, config: Path, action: str, agent: int, connect: str, expect: str, others: list[int]
) -> dict[str, Any]:
    """``udon-link ACTION AGENT`` as a process (as an operator types it), sampling meanwhile, until every agent's
    status message shows the policy version it published; its output must show every edge between ``agent``
    and ``others`` in state ``expect`` ("DOWN" or "up"). udon-link confirms the agents its own session sees;
    one it missed never adopts the table (peers hand tables over only when one joins), so it is run again, up to
    3 times, as an operator would. Returns the version, the seconds, and the agents that missed each run."""
    mon, n = tl.monitor, len(others) + 1
    exe = Path(sys.executable).with_name("udon-link")
    cmd = ([str(exe)] if exe.exists() else [sys.executable, "-m", "udon_mesh.cli.link"]) + [
        action,
        str(agent),
        "--config",
        str(config),
        "--connect",
        connect,
        "--timeout",
        "15",
    ]
    edges = [(agent, o) for o in others] + [(o, agent) for o in others]
    began, missed = time.monotonic(), []
    for run_no in range(3):
        code, output = tl.run_process(cmd, config.parent / "logs" / f"udon-link-{action}-{run_no}.log")
        found = re.search(r"policy version (\d+)", output)
        if code != 0 or not found or not all(f"{s} -> {d}: {expect}" in output for s, d in edges):
            raise RuntimeError(
                f"`{' '.join(cmd)}` did not set every edge of agent {agent} {expect} (exit {code}):\n{output}"
            )
        version = int(found.group(1))
        try:
            mon.wait(
                lambda: all(mon.status(i).get("policy_version") == version for i in range(n)),
                15,
                f"every agent's status to show link policy version {version}",
                tl.team.check,
            )
            return {"version": version, "seconds": round(time.monotonic() - began, 1), "missed": missed}
        except TimeoutError:
            missed.append(
                {
                    str(i): mon.status(i).get("policy_version")
                    for i in range(n)
                    if mon.status(i).get("policy_version") != version
                }
            )
            say(
                f"udon-link {action} {agent}: policy version {version} not adopted by {missed[-1]} (agent: its "
                "version); running it again"
            )
    raise RuntimeError(f"after 3 runs of `udon-link {action} {agent}` agents still run another policy: {missed}")


def partition_and_heal(
    tl: Timeline, n: int, threshold: float, cfg: RecoveryConfig, config: Path, connect: str, collector: Collector
) -> dict[str, Any]:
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
        return {
            "applied_by_cut_agent": mon.applied(p),
            **{f"applied_by_{i}_from_cut_agent": mon.applied(i, p) for i in others},
        }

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
    loss = {
        "before": mon.loss(p, cut_round - held, cut_round),
        "during": mon.loss(p, cut_round, heal_round),
        "after": mon.loss(p, heal_round, mon.round(p)),
    }
    during = [s["distance"] for s in tl.samples if t_cut <= s["t"] <= t_heal and s["distance"] is not None]
    means = (loss["during"]["mean"], loss["before"]["mean"])
    reconverged = first_after(tl, t_heal, back)
    return {
        "agent": p,
        "t_cut": t_cut,
        "t_heal": t_heal,
        "udon_link_partition": cut,
        "udon_link_heal": heal,
        "distance_at_cut": d_cut,
        "distance_at_heal": d_heal,
        "max_distance_while_cut": max(during, default=None),
        "distance_at_end": statistics.fmean(s["distance"] for s in tl.samples[-5:]),  # mean of the last 5 samples
        "rounds_while_cut": advanced,
        "all_kept_mapping": all(v >= 2 for v in advanced.values()),
        "exchange_with_cut_agent_stopped": frozen == still,
        "reconstruction_loss": loss,
        "map_quality": quality,  # agent -> artifacts_cm, holes_cm, completion_ratio of its snapshot
        "map_quality_rounds": rounds_at,  # agent -> its round when the maps were scored
        "no_map_degraded_while_cut": all(
            quality["at_heal"][a]["completion_ratio"] >= quality["at_cut"][a]["completion_ratio"] - 1.0
            for a in quality["at_cut"]
        ),
        "loss_not_worse_while_cut": None if None in means else means[0] <= means[1] * 1.05,
        "below_heal_distance_s": (
            shrank := first_after(tl, t_heal, lambda row: len(row["live"]) == n and row["distance"] < d_heal)
        ),
        "shrinks_after_heal": shrank is not None and shrank <= cfg.heal_bound_s,
        "min_distance_after_heal": min(
            (s["distance"] for s in tl.samples if s["t"] >= t_heal and len(s["live"]) == n), default=None
        ),
        "reconverged_s": reconverged,
        "reconverged": reconverged is not None and reconverged <= cfg.heal_bound_s,
    }
