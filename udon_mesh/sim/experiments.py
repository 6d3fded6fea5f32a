"""The experiments on the simulator (``udon bench ...``): the paper's Table I, Fig. 3 (rates), Fig. 4 (agents), Fig. 6
(losses), and ``bandwidth`` (map quality against bytes per message under per-message byte budgets).

Each experiment is a list of simulator runs with the same map, data and compute budget for every method
(same rounds, same B primal steps per round, same rays per step); only the algorithm differs. In ``agents`` the
trajectory is split among more agents, so each team size also gets the rounds per agent of Table I's 3-agent
team (extra rounds over its keyframes after its last frame): team sizes differ in agents, not in time.
Results go to ``out/<experiment>/``: results.json (every run's metrics), table.md, and PNG plots. With ``jobs``
> 1 the runs go to that many worker processes; the simulator is deterministic, so the results are the same.
"""

from __future__ import annotations

import json
import multiprocessing
import os
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from udon_mesh.config import MapConfig
from udon_mesh.consensus.config import ConsensusConfig
from udon_mesh.data.frame import RGBDDataset
from udon_mesh.errors import UdonError
from udon_mesh.evaluation.evaluate import EvalConfig
from udon_mesh.evaluation.plots import bar_charts_all_metrics, plot_losses, plot_rate_quality
from udon_mesh.evaluation.protocols import protocol_caption
from udon_mesh.evaluation.tables import mean_std, metrics_markdown
from udon_mesh.kernels import prepare_cpu_kernels
from udon_mesh.sim.config import SimConfig
from udon_mesh.sim.run import simulate

EXPERIMENTS = ("table1", "rates", "agents", "losses", "bandwidth")
BUDGETS = (4_000, 16_000, 64_000, 256_000, 1_000_000, None)  # bandwidth: bytes per map message (None: unlimited)
BASELINES = ("none", "cadmm", "macim", "ramen", "udon")
METRICS = ("artifacts_cm", "holes_cm", "completion_ratio")
REFERENCE_TEAM = 3  # agents in Table I; the agents experiment gives every team size that team's rounds per agent
STAMP_FILE = "experiment_run.json"  # in a run's folder, written once the run finished: its config and dataset


@dataclass(frozen=True)
class Profile:
    """Compute budget shared by every method of an experiment."""

    name: str
    synthetic: dict  # SyntheticRoom options of the dataset
    rays_per_step: int
    primal_steps: int  # B
    log2_table_size: int
    extra_rounds: int
    trials: int
    mesh_voxel: float | None  # None: the protocol's
    n_samples: int
    silent_edges: str = "drop"  # UDON's ConsensusConfig.silent_edges (the paper: drop)
    schedule: str = SimConfig.schedule  # the authors' driver: synchronous rounds
    symmetric_links: bool = SimConfig.symmetric_links  # the authors' driver: one success draw per undirected edge
    protocol: str = "coslam"  # evaluation protocol (docs/evaluation.md); quick: fast, labelled in its tables
    frames_per_round: int = 1  # a round maps and communicates every k-th frame (SimConfig.frames_per_round)
    first_round_steps: int = 0  # primal steps of the first round (0: B; SimConfig.first_round_steps)
    rho: float = ConsensusConfig.rho  # every method's coupling (the authors' configs: 1e-4)


PROFILES = {
    # checks the machinery in seconds (tests, CI): tiny scene, tiny grid, few steps; not a quality result
    "quick": Profile(
        "quick", {"n_frames": 24, "width": 48, "height": 36}, 96, 2, 12, 0, 1, 0.1, 20_000, protocol="fast"
    ),
    # what fits a 2-core CPU: the default scene, a smaller batch and B
    "cpu": Profile("cpu", {}, 512, 5, 16, 0, 3, None, 200_000),
    # the authors' Replica driver on the default scene: B = 10 at 2048 rays, a round every 5 frames, 200 steps on the
    # first (Co-SLAM's Replica config: map_every 5, first_iters 200); hours on 2 cores
    "paper": Profile("paper", {}, 2048, 10, 16, 0, 3, None, 200_000, frames_per_round=5, first_round_steps=200),
}


def base_config(
    profile: Profile,
    method: str,
    n_agents: int,
    success: float,
    seed: int,
    extra_rounds: int = 0,
    budget: int | None = None,
    quantize: str = SimConfig.quantize,
) -> SimConfig:
    """The simulator config of one run: the profile's compute budget; ``extra_rounds`` on top of the profile's;
    ``budget`` bytes per map message (None: unlimited) and the codec's value coding."""
    m = MapConfig()
    map_cfg = replace(
        m,
        grid=replace(m.grid, log2_table_size=profile.log2_table_size),
        mapper=replace(m.mapper, rays_per_step=profile.rays_per_step),
    )
    return SimConfig(
        method=method,
        n_agents=n_agents,
        success_rate=success,
        seed=seed,
        extra_rounds=profile.extra_rounds + extra_rounds,
        map_budget=budget,
        quantize=quantize,
        schedule=profile.schedule,
        symmetric_links=profile.symmetric_links,
        frames_per_round=profile.frames_per_round,
        first_round_steps=profile.first_round_steps,
        consensus=ConsensusConfig(
            primal_steps=profile.primal_steps, silent_edges=profile.silent_edges, rho=profile.rho
        ),
        map=map_cfg,
        eval=EvalConfig(protocol=profile.protocol, mesh_voxel=profile.mesh_voxel, n_samples=profile.n_samples),
    )


def equal_rounds_extra(n_frames: int, n_agents: int) -> int:
    """Extra rounds that give every agent of an ``n_agents`` team at least as many rounds as an agent of Table I's
    team of REFERENCE_TEAM: the trajectory is split among the agents, so a larger team has fewer frames (and
    rounds) per agent; the agents experiment compares team sizes at the same time per agent instead."""
    return max(0, -(-n_frames // REFERENCE_TEAM) - n_frames // n_agents)


def plan(
    experiment: str,
    profile: Profile,
    methods: tuple[str, ...] | None = None,
    budgets: tuple[int | None, ...] = BUDGETS,
    rates: tuple[float, ...] | None = None,
) -> list[dict]:
    """The runs of ``experiment``: dicts with group, method, n_agents, success, seed (bandwidth: and budget).
    ``rates``: the success rates of ``rates`` and ``bandwidth`` (default: the paper's / 5 % and 1 %)."""
    trials = range(profile.trials)
    if experiment == "table1":
        ms = methods or (*BASELINES, "centralized")
        return [dict(group="1%", method=m, n_agents=3, success=0.01, seed=s) for m in ms for s in trials]
    if experiment == "rates":
        ms = methods or BASELINES
        return [
            dict(group=f"{r:.0%}", method=m, n_agents=3, success=r, seed=s)
            for r in rates or (0.2, 0.1, 0.05, 0.01)
            for m in ms
            for s in trials
        ]
    if experiment == "agents":
        ms = methods or ("macim", "udon")
        return [
            dict(group=f"{n} agents", method=m, n_agents=n, success=0.05, seed=s)
            for n in (4, 6, 8)
            for m in ms
            for s in trials
        ]
    if experiment == "losses":
        ms = methods or ("cadmm", "ramen", "udon")
        return [dict(group="1%", method=m, n_agents=3, success=0.01, seed=0) for m in ms]
    if experiment == "bandwidth":
        return bandwidth_plan(methods or ("udon", "macim"), trials, budgets, rates or (0.05, 0.01))
    raise UdonError(f"unknown experiment {experiment!r}; choose one of: {', '.join(EXPERIMENTS)}")


def bandwidth_plan(
    methods: tuple[str, ...], trials: range, budgets: tuple[int | None, ...], rates: tuple[float, ...]
) -> list[dict]:
    """Every method at every budget and success rate; references: no communication and exact-float32 UDON without
    a budget (the paper's message)."""
    runs = []
    for rate in rates:
        for s in trials:
            for b in budgets:
                runs += [
                    dict(group=f"{rate:.0%} {_size(b)}", method=m, n_agents=3, success=rate, seed=s, budget=b)
                    for m in methods
                ]
            runs.append(dict(group=f"{rate:.0%} none", method="none", n_agents=3, success=rate, seed=s))
            runs.append(
                dict(
                    group=f"{rate:.0%} exact",
                    method="udon",
                    n_agents=3,
                    success=rate,
                    seed=s,
                    quantize="none",
                    label="udon-exact-fp32",
                )
            )
    return runs


def _size(budget: int | None) -> str:
    if budget is None:
        return "unlimited"
    return f"{budget // 1000} kB" if budget < 1_000_000 else f"{budget // 1_000_000} MB"


def run_stamp(cfg: SimConfig, dataset: RGBDDataset) -> dict:
    """What identifies a run for ``resume``: the whole simulator config and the dataset (name, frames, bounds)."""
    b = dataset.bounds
    return {
        "config": json.loads(json.dumps(asdict(cfg), default=str)),
        "dataset": {
            "name": dataset.name,
            "frames": len(dataset),
            "bounds": [[float(v) for v in b.lo], [float(v) for v in b.hi]],
        },
    }


def finished_run(run_dir: Path, stamp: dict) -> dict | None:
    """The metrics of a run in ``run_dir`` that finished with exactly ``stamp``, else None."""
    try:
        if json.loads((run_dir / STAMP_FILE).read_text()) != stamp:
            return None
        return json.loads((run_dir / "metrics.json").read_text())
    except (OSError, ValueError):
        return None


def run_experiment(
    experiment: str,
    profile: Profile,
    dataset: RGBDDataset,
    out: Path,
    methods: tuple[str, ...] | None = None,
    on_run: Callable[[int, int, dict], None] | None = None,
    resume: bool = False,
    budgets: tuple[int | None, ...] = BUDGETS,
    rates: tuple[float, ...] | None = None,
    jobs: int = 1,
) -> dict:
    """Run every planned simulation (``jobs`` at a time, each in its own process when > 1), then write
    results.json, table.md and plots into ``out/experiment``. ``on_run(k, n, result)`` as each run finishes.

    With ``resume``, a run whose folder holds the metrics of a finished run with the same config and dataset
    (``STAMP_FILE``) is taken as it is instead of simulated again: the simulator is deterministic for a config,
    so this only saves time; it cannot tell whether the code changed since (delete the folder then).
    """
    runs = plan(experiment, profile, methods, budgets, rates)
    folder = out / experiment
    folder.mkdir(parents=True, exist_ok=True)
    results: list[dict | None] = [None] * len(runs)
    todo = []  # (position, config, run folder, stamp) of the runs to simulate
    done = 0

    def finished(k: int, metrics: dict, reused: bool, run_dir: Path) -> None:
        nonlocal done
        results[k] = {**runs[k], "metrics": metrics, "dir": str(run_dir), "reused": reused}
        done += 1
        if on_run is not None:
            on_run(done, len(runs), results[k])

    for k, r in enumerate(runs):
        cfg = base_config(
            profile,
            r["method"],
            r["n_agents"],
            r["success"],
            r["seed"],
            equal_rounds_extra(len(dataset), r["n_agents"]) if experiment == "agents" else 0,
            budget=r.get("budget"),
            quantize=r.get("quantize", SimConfig.quantize),
        )
        name = f"{r['group']}_{r.get('label', r['method'])}_seed{r['seed']}"
        run_dir = folder / "runs" / name.replace(" ", "_").replace("%", "pct")
        stamp = run_stamp(cfg, dataset)
        metrics = finished_run(run_dir, stamp) if resume else None
        if metrics is not None:
            finished(k, metrics, True, run_dir)
        else:
            todo.append((k, cfg, run_dir, stamp))
    if jobs <= 1 or len(todo) <= 1:
        for k, cfg, run_dir, stamp in todo:
            finished(k, simulate_run(cfg, dataset, run_dir, stamp), False, run_dir)
    else:
        _simulate_in_workers(todo, dataset, jobs, finished)
    summary = summarize(experiment, profile, results)
    doc = {"profile": profile.__dict__, "dataset": dataset.name, "summary": summary, "runs": results}
    if experiment == "bandwidth":
        doc["rows"] = bandwidth_rows(results)
    (folder / "results.json").write_text(json.dumps(doc, indent=2, default=str) + "\n")
    write_tables_and_plots(experiment, folder, summary, results, profile.protocol, setting_title(dataset.name, profile))
    return summary


def setting_title(dataset: str, profile: Profile) -> str:
    """A table's title: the dataset and profile, and the driver where it is not the authors' (synchronous rounds,
    UDON's silent edges dropped, one success draw per edge), so a table of another driver says so."""
    driver = [f"{profile.schedule} rounds"] if profile.schedule != Profile.schedule else []
    driver += [f"UDON silent edges {profile.silent_edges}"] if profile.silent_edges != Profile.silent_edges else []
    driver += ["a draw per direction"] if profile.symmetric_links != Profile.symmetric_links else []
    return f"{dataset}, {profile.name} profile" + (f"; {', '.join(driver)}" if driver else "")


def simulate_run(cfg: SimConfig, dataset: RGBDDataset, run_dir: Path, stamp: dict, threads: int | None = None) -> dict:
    """One run of an experiment: simulate and score into ``run_dir``, then stamp it as finished; its metrics.
    ``threads``: torch threads for it (None: ``simulate``'s own choice)."""
    (run_dir / STAMP_FILE).unlink(missing_ok=True)
    metrics = simulate(cfg, dataset, run_dir, write_report=False, threads=threads)
    (run_dir / STAMP_FILE).write_text(json.dumps(stamp, indent=2) + "\n")
    return metrics


def _simulate_in_workers(todo: list, dataset: RGBDDataset, jobs: int, finished: Callable) -> None:
    """``todo``'s runs in ``jobs`` worker processes, each with its share of the cores' torch threads (at most 2,
    ``simulate``'s default; OMP_NUM_THREADS when set, which the workers inherit)."""
    prepare_cpu_kernels()  # built once here, loaded from the cache by every worker
    threads = None if "OMP_NUM_THREADS" in os.environ else max(1, min(2, (os.cpu_count() or 1) // jobs))
    pool = ProcessPoolExecutor(max_workers=min(jobs, len(todo)), mp_context=multiprocessing.get_context("spawn"))
    pending: dict[Future, tuple[int, Path]] = {}
    try:
        for k, cfg, run_dir, stamp in todo:
            pending[pool.submit(simulate_run, cfg, dataset, run_dir, stamp, threads)] = (k, run_dir)
        while pending:
            ready, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in ready:
                k, run_dir = pending.pop(future)
                finished(k, future.result(), False, run_dir)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def bandwidth_rows(results: list[dict]) -> list[dict]:
    """One row per run: method, success rate, budget, bytes per delivered message, mean and fused metrics, seed."""
    return [
        {
            "method": r.get("label", r["method"]),
            "success_rate": r["success"],
            "budget_bytes": r.get("budget"),
            "bytes_per_delivered_message": r["metrics"]["bytes_per_delivered_message"],
            "mean": r["metrics"]["mean"],
            "fused": r["metrics"]["fused"],
            "seed": r["seed"],
        }
        for r in results
    ]


def summarize(experiment: str, profile: Profile, results: list[dict]) -> dict:
    """(group, method), in the plan's order -> mean and pooled std over every agent of every trial (the paper's ±), plus
    communication totals."""
    cells: dict[str, dict] = {}
    for key in dict.fromkeys((r["group"], r["method"]) for r in results):  # the plan's order
        ms = [r["metrics"] for r in results if (r["group"], r["method"]) == key]
        stats = mean_std([a for m in ms for a in m["per_agent"]], METRICS)
        cells[f"{key[0]}|{key[1]}"] = {
            "group": key[0],
            "method": key[1],
            "trials": len(ms),
            "maps": sum(len(m["per_agent"]) for m in ms),
            **{k: {"mean": stats[k].mean, "std": stats[k].std} for k in METRICS},
            "bytes_sent": sum(m["bytes_sent"] for m in ms) / len(ms),
            "messages_delivered": sum(m["messages_delivered"] for m in ms) / len(ms),
            "bytes_per_delivered_message": _mean([m["bytes_per_delivered_message"] for m in ms]),
            "fused_completion": _mean([m["fused"]["completion_ratio"] for m in ms]),
        }
    return cells


def write_bandwidth(folder: Path, summary: dict, protocol: str) -> None:
    """bandwidth.png: mean completion against bytes per delivered message, per method and success rate; the
    references (no communication, exact-float32 UDON) as dashed lines; and a bytes column in table.md."""
    series: dict[str, list[tuple[float, float]]] = {}
    refs: dict[str, float] = {}
    for c in summary.values():
        rate, what = c["group"].split(" ", 1)
        value = c["completion_ratio"]["mean"]
        if what in ("none", "exact"):
            refs[f"{'no communication' if what == 'none' else 'UDON exact fp32, unlimited'} @ {rate}"] = value
        else:
            series.setdefault(f"{c['method']} @ {rate}", []).append((c["bytes_per_delivered_message"], value))
    plot_rate_quality(
        series, refs, folder / "bandwidth.png", title=f"Completion against bytes per message ({protocol} protocol)"
    )
    lines = [
        "",
        "## bytes per delivered message",
        "",
        "| group | method | bytes | mean completion | fused completion |",
        "| --- | --- | ---: | ---: | ---: |",
    ]
    for c in summary.values():
        b, m, f = c["bytes_per_delivered_message"], c["completion_ratio"]["mean"], c["fused_completion"]
        lines.append(
            f"| {c['group']} | {c['method']} | {'-' if b is None else f'{b:,.0f}'} | "
            f"{'-' if m is None else f'{m:.2f}'} | {'-' if f is None else f'{f:.2f}'} |"
        )
    silent = [c for c in summary.values() if c["method"] != "none" and not c["messages_delivered"]]
    if silent:  # e.g. --quick at 5 %: a handful of rounds, and no link drew a success
        talking = sum(c["method"] != "none" for c in summary.values())
        lines += [
            "",
            f"**{len(silent)} of {talking} communicating rows delivered no map message** (first: {silent[0]['group']} "
            f"{silent[0]['method']}): they show no communication, not their budget. Give the links more chances: "
            "a higher success rate (`--rates`) or a longer profile.",
        ]
    lines += ["", protocol_caption(protocol)]
    with open(folder / "table.md", "a") as out:
        out.write("\n".join(lines) + "\n")


def _mean(values: list) -> float | None:
    values = [v for v in values if v is not None]
    return sum(values) / len(values) if values else None


def write_tables_and_plots(
    experiment: str, folder: Path, summary: dict, results: list[dict], protocol: str, setting: str
) -> None:
    """table.md (one table per group) and the plots; ``setting`` (dataset, profile, driver: :func:`setting_title`)
    goes in the title."""
    groups = list(dict.fromkeys(c["group"] for c in summary.values()))
    methods = list(dict.fromkeys(c["method"] for c in summary.values()))
    lines = [f"# udon bench {experiment} ({setting})", ""]
    for g in groups:
        rows = {
            c["method"]: {k: (c[k]["mean"], c[k]["std"]) if c[k]["mean"] is not None else None for k in METRICS}
            for c in summary.values()
            if c["group"] == g
        }
        lines += [f"## {g}", "", metrics_markdown(rows, protocol=protocol), ""]
    (folder / "table.md").write_text("\n".join(lines))
    if experiment in ("rates", "agents", "table1"):
        values = {
            (c["group"], c["method"]): {
                k: (c[k]["mean"], c[k]["std"]) if c[k]["mean"] is not None else None for k in METRICS
            }
            for c in summary.values()
        }
        bar_charts_all_metrics(
            groups,
            methods,
            values,
            folder / "bars.png",
            title=f"udon bench {experiment} ({setting}; {protocol} protocol)",
        )
    if experiment == "bandwidth":
        write_bandwidth(folder, summary, protocol)
    if experiment == "losses":
        import csv

        series: dict[str, dict[str, list[float]]] = {}
        for r in results:
            with open(Path(r["dir"]) / "losses.csv") as f:
                rows = [row for row in csv.DictReader(f) if row["agent"] == "0"]
            series[r["method"]] = {k: [float(row[k]) for row in rows] for k in ("reconstruction", "dual", "l2")}
        plot_losses(series, folder / "losses.png", title="Agent 0 primal losses at 1% success")
