"""How a live team survives a late join, a partition and its heal, a kill -9 and the restart; prints one JSON object.

Run: ``python benchmarks/bench_recovery.py`` (3 agents, 100 % success; ~20 min on 2 cores); a short check and
the team, measures, phases and exit status: docs/design/survival.md ("What the benchmark does").
"""

from __future__ import annotations

import json
import signal
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
import typer
from live_team import Monitor, Team, TeamSettings, Timeline, first_after, prepare, say, write_team
from recovery_phases import RecoveryConfig, kill_and_restart, partition_and_heal, score_all, warm_up

from udon_mesh.agent.config import TeamConfig
from udon_mesh.cli.common import user_errors
from udon_mesh.cli.options import ConfigOptions, Opt
from udon_mesh.collect.collector import Collector, TeamView
from udon_mesh.evaluation.evaluate import EvalConfig
from udon_mesh.evaluation.plots import plot_consensus_distance
from udon_mesh.processes import AgentFailed

# the map-quality probes (every 10 s in the warm-up, at cut, heal and the end): the fast protocol, as the runs of
# docs/design/survival.md were scored; coslam's culling takes minutes per probe on 2 cores the agents keep busy
PROBE_PROTOCOL = "fast"
OPTIONS = ConfigOptions(
    RecoveryConfig,
    {
        "agents": Opt("--agents"),
        "success_rate": Opt("--success-rate"),
        "warmup_rounds": Opt("--warmup-rounds"),
        "late_join_s": Opt("--late-join"),
        "kill": Opt("--kill"),
        "outage_s": Opt("--outage"),
        "recovery_bound_s": Opt("--recovery-bound"),
        "partition": Opt("--partition"),
        "hold_s": Opt("--hold"),
        "heal_bound_s": Opt("--heal-bound"),
        "tolerance": Opt("--tolerance"),
        "sample_period_s": Opt("--sample-period"),
        "round_period_s": Opt("--round-period"),
        "silent_edges": Opt("--silent-edges"),
        "kill_first": Opt("--kill-first"),
        "control": Opt("--control/--no-control"),
        "out": Opt("--out"),
    },
)


# -- the run -----------------------------------------------------------------------------------------------------
def team_settings(cfg: RecoveryConfig) -> TeamSettings:
    return TeamSettings(
        n_agents=cfg.agents, success=cfg.success_rate, round_period_s=cfg.round_period_s, silent_edges=cfg.silent_edges
    )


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
        view, out = TeamView.from_team_config(team_cfg), folder / "collect"
        collector = Collector(view, dataset, out, EvalConfig(protocol=PROBE_PROTOCOL), report=False)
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
    out: dict[str, Any] = {
        "config": {**asdict(cfg), "out": str(folder)},
        "distance": "mean over agent pairs i < j of RMS(Theta_i - Theta_j) over every [P, F] "
        "hash-grid entry, from the live agents' snapshots",
    }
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
            probes = {
                name: rounds[str(ref_agent)]
                for phase in ("partition", "kill")
                for name, rounds in out[phase]["map_quality_rounds"].items()
            }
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


def control_run(
    cfg: RecoveryConfig, folder: Path, ref_agent: int, until_round: int, bound_s: float, probes: dict[str, int]
) -> dict:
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
    return {
        "run_folder": str(folder),
        "warmup": warmup,
        "until_round": until_round,
        "exit_codes": ended["exit_codes"],
        "map_quality": quality,
        "map_quality_round_of_agent": {"agent": ref_agent, **probes},
        "series": [
            {"t": s["t"], "rounds": s["rounds"], "distance": s["distance"]}
            for s in tl.samples
            if len(s["live"]) == cfg.agents
        ],
    }


def control_reference(series: list[dict], ref_agent: int, window: int = 10) -> Callable[[dict], float | None]:
    """sample -> the control team's distance at the sample's round of ``ref_agent`` (the median of the control
    samples within ``window`` rounds of it), None outside the control's rounds."""
    points = [(s["rounds"][str(ref_agent)], s["distance"]) for s in series if str(ref_agent) in s["rounds"]]

    def at(row: dict[str, Any]) -> float | None:
        r = row.get("rounds", {}).get(str(ref_agent))
        near = [d for rr, d in points if r is not None and abs(rr - r) <= window]
        return statistics.median(near) if near else None

    return at


def compare_with_control(
    out: dict[str, Any], tl: Timeline, reference: Callable[[dict], float | None], cfg: RecoveryConfig
) -> None:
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
        out[probe] = {
            a: {k: round(v - theirs[a][k], 2) for k, v in mine[a].items() if k in theirs[a]}
            for a in sorted(mine.keys() & theirs.keys())
        }
    return out


def completion_change(quality: dict[str, dict]) -> dict[str, float] | None:
    """Agent -> completion ratio at heal minus at the cut (points), None without both scorings."""
    if not {"at_cut", "at_heal"} <= quality.keys():
        return None
    return {
        a: round(quality["at_heal"][a]["completion_ratio"] - q["completion_ratio"], 2)
        for a, q in quality["at_cut"].items()
        if a in quality["at_heal"]
    }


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
    return plot_consensus_distance(
        times,
        lines,
        path,
        events=[(e["t"], e["event"]) for e in tl.events],
        title="bench_recovery: consensus distance over time",
        log_y="linear",
    )


def outcomes(res: dict[str, Any]) -> dict[str, bool | None]:
    """What a reader checks first, gathered from the phases (None: the phase did not get that far). The run exits
    0 whatever they say: they are measures to read, not a verdict (reconvergence after heal is only reported)."""
    kill, part = res.get("kill", {}), res.get("partition", {})
    which = "_vs_control" if "control" in res else ""  # without a control: the pre-crash threshold
    return {
        "all_alive": res.get("all_alive"),
        "all_exit_zero": res.get("all_exit_zero"),
        "recovered_after_kill": kill.get("recovered" + which),
        "resumed_from_last_checkpoint": kill.get("resumed_from_last_checkpoint"),
        "others_kept_mapping_while_dead": kill.get("others_kept_mapping"),
        "agrees_or_shrinks_after_heal": part.get("agrees_after_heal", part.get("shrinks_after_heal")),
        "all_kept_mapping_while_cut": part.get("all_kept_mapping"),
        "no_map_degraded_while_cut": part.get("no_map_degraded_while_cut"),
        "exchange_with_cut_agent_stopped": part.get("exchange_with_cut_agent_stopped"),
    }


@OPTIONS.command
def main(cfg: RecoveryConfig) -> None:
    """How a live team survives a late join, a partition and its heal, a kill -9 and the restart (module doc)."""
    torch.set_num_threads(1)  # the agents have the cores
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # through the ExitStack: the agents are stopped
    res = run(cfg)
    res["outcomes"] = outcomes(res)
    print(json.dumps({"command": " ".join(["python", *sys.argv]), **res}, indent=2))
    if "error" in res:  # a phase could not go on: the measures of the phases after it are missing
        raise SystemExit(f"bench_recovery: the run stopped early: {res['error']}")


if __name__ == "__main__":
    typer.run(user_errors(main))
