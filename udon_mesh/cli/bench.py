"""`udon bench EXPERIMENT`: the paper's experiments on the simulator (JSON, a markdown table, PNG plots)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import typer
from rich.console import Console

from transport.link import parse_size
from udon_mesh.cli.common import CONFIG_OPTION, default_config_path, user_errors
from udon_mesh.consensus.config import SILENT_EDGES
from udon_mesh.data.frame import RGBDDataset
from udon_mesh.data.registry import open_dataset
from udon_mesh.errors import UdonError
from udon_mesh.evaluation.protocols import check_protocol
from udon_mesh.sim.experiments import BUDGETS, EXPERIMENTS, PROFILES, Profile, run_experiment

EXTRA_ROUNDS_OPTION = typer.Option(
    None,
    "--extra-rounds",
    help="Rounds every agent maps on after its last frame, "
    "the same for every method (default: the profile's, 0): a larger compute "
    "budget, e.g. 200 gives a 3-agent team 300 rounds per agent.",
)
SILENT_EDGES_OPTION = typer.Option(
    "drop",
    "--silent-edges",
    help="UDON only: drop (the paper's Eq. 7, the default "
    "here: these are the paper's experiments) or anchor (the daemons' default: a "
    "silent edge keeps its quadratic term towards the peer's last received map; on lossy "
    "links only with --schedule asynchronous, the daemons' rounds). "
    "Use its own --out: run folders and the method column still say 'udon' (the title names the rule).",
)
RESUME_OPTION = typer.Option(
    False,
    "--resume",
    help="Reuse runs already finished under OUT/EXPERIMENT/runs/ (a folder per run, e.g. 1pct_udon_seed0) "
    "with the same config and dataset (after an interruption, or more --trials); the simulator "
    "is deterministic, but code changes since are not detected.",
)
JOBS_OPTION = typer.Option(
    1,
    "--jobs",
    "-j",
    help="Runs simulated at once, each in its own process with its share of the cores (at most 2 torch "
    "threads each, or OMP_NUM_THREADS); the results are the same as one at a time.",
)


def bench_command(
    experiment: str = typer.Argument(..., help=f"One of: {', '.join(EXPERIMENTS)} (Table I, Fig. 3, Fig. 4, Fig. 6)."),
    profile: str = typer.Option("cpu", "--profile", help=f"Compute budget: {', '.join(PROFILES)}."),
    quick: bool = typer.Option(
        False, "--quick", help="Same as --profile quick: tiny scene, checks the machinery only."
    ),
    methods: str = typer.Option(None, "--methods", help="Comma-separated subset of methods (default: the paper's)."),
    trials: int = typer.Option(None, "--trials", help="Trials per setting (default: the profile's)."),
    extra_rounds: int = EXTRA_ROUNDS_OPTION,
    silent_edges: str = SILENT_EDGES_OPTION,
    protocol: str = typer.Option(
        None,
        "--protocol",
        help="Evaluation protocol: coslam, nice-slam or fast (default: "
        "the profile's: coslam, quick: fast; docs/evaluation.md).",
    ),
    schedule: str = typer.Option(
        "synchronous",
        "--schedule",
        help="synchronous (the authors' driver: every map of a "
        "round exchanged before anyone steps) or asynchronous (the daemons' rounds).",
    ),
    draws: str = typer.Option(
        "edge",
        "--draws",
        help="edge: one success draw per undirected edge and round (the "
        "authors' driver); direction: each direction of an edge drawn on its own.",
    ),
    budgets: str = typer.Option(
        None,
        "--budgets",
        help="bandwidth only: comma-separated bytes per map message, e.g. "
        "16kB,64kB,unlimited (default: 4kB,16kB,64kB,256kB,1MB,unlimited).",
    ),
    rates: str = typer.Option(
        None,
        "--rates",
        help="rates and bandwidth: comma-separated success rates, e.g. 0.05,0.01 (default: the experiment's).",
    ),
    dataset: str = typer.Option("synthetic-room", "--dataset", "-d", help="Dataset (default: the built-in scene)."),
    out: Path = typer.Option(Path("runs/bench"), "--out", "-o", help="Output folder."),
    resume: bool = RESUME_OPTION,
    jobs: int = JOBS_OPTION,
    rho: float = typer.Option(
        None, "--rho", help="Every method's consensus coupling rho (default 1e-4, the authors'); use its own --out."
    ),
    config: Path = CONFIG_OPTION,
) -> None:
    """Run one of the paper's experiments with the same map, data and compute budget for every method."""
    if jobs < 1:
        raise UdonError(f"--jobs must be >= 1, got {jobs}")
    prof = bench_profile(
        "quick" if quick else profile,
        trials,
        extra_rounds,
        silent_edges,
        schedule=schedule,
        draws=draws,
        protocol=protocol,
        rho=rho,
    )
    ds = open_dataset(
        dataset,
        config_path=default_config_path(config),
        synthetic_kwargs=prof.synthetic if dataset == "synthetic-room" else None,
    )
    ms = tuple(x.strip() for x in methods.split(",")) if methods else None
    rs, bs = parse_rates(rates), parse_budgets(budgets)
    run_with_progress(experiment, prof, ds, out, ms, resume=resume, budgets=bs, rates=rs, jobs=jobs)
    folder = out / experiment
    Console().print((folder / "table.md").read_text())
    Console().print(f"results: {folder / 'results.json'}\ntable: {folder / 'table.md'}")


def bench_profile(
    name: str,
    trials: int | None,
    extra_rounds: int | None,
    silent_edges: str,
    *,
    schedule: str,
    draws: str,
    protocol: str | None,
    rho: float | None = None,
) -> Profile:
    """The profile ``name`` with the command line's changes, each checked (UdonError naming the option)."""
    if name not in PROFILES:
        raise UdonError(f"unknown profile {name!r}; choose one of: {', '.join(PROFILES)}")
    prof = PROFILES[name]
    if trials is not None:
        if trials < 1:
            raise UdonError(f"--trials must be >= 1, got {trials}")
        prof = replace(prof, trials=trials)
    if extra_rounds is not None:
        if extra_rounds < 0:
            raise UdonError(f"--extra-rounds must be >= 0, got {extra_rounds}")
        prof = replace(prof, extra_rounds=extra_rounds)
    if silent_edges not in SILENT_EDGES:
        raise UdonError(f"--silent-edges must be one of {', '.join(SILENT_EDGES)}, got {silent_edges!r}")
    if draws not in ("edge", "direction"):
        raise UdonError(f"--draws must be edge or direction, got {draws!r}")
    if rho is not None:
        if not rho > 0:
            raise UdonError(f"--rho must be a positive number, got {rho}")
        prof = replace(prof, rho=rho)
    return replace(
        prof,
        silent_edges=silent_edges,
        schedule=schedule,
        symmetric_links=draws == "edge",
        protocol=check_protocol(protocol or prof.protocol),
    )


def run_with_progress(
    experiment: str, prof: Profile, ds: RGBDDataset, out: Path, ms: tuple[str, ...] | None, *, resume: bool, **kwargs
) -> None:
    """``run_experiment`` with a progress line per run; with ``resume``, also what it found and reused."""
    runs = out / experiment / "runs"
    if resume and not any(runs.glob("*/metrics.json")):
        Console(stderr=True).print(f"--resume: no finished runs under {runs}; every run is simulated")
    reused = []

    def progress(k: int, n: int, r: dict) -> None:
        reused.append(r["reused"])
        on_run(k, n, r)

    run_experiment(experiment, prof, ds, out, ms, progress, resume=resume, **kwargs)
    if resume:
        Console(stderr=True).print(
            f"--resume: reused {sum(reused)} of {len(reused)} runs (a run folder is reused "
            "when its config and dataset are this command's)"
        )


def on_run(k: int, n: int, r: dict) -> None:
    """One finished (or reused) run of the experiment, as a progress line on stderr."""
    m = r["metrics"]["mean"]
    Console(stderr=True).print(
        f"[{k}/{n}] {r['group']} {r['method']} seed {r['seed']}: completion "
        f"{m['completion_ratio']:.1f}% artifacts {m['artifacts_cm'] or float('nan'):.2f} cm "
        f"({'reused' if r['reused'] else format(r['metrics']['wall_s'], '.0f') + ' s'})"
    )


def parse_budgets(text: str | None) -> tuple[int | None, ...]:
    """ "16kB,unlimited" -> (16000, None); None -> the default budgets."""
    if not text:
        return BUDGETS
    return tuple(None if b.strip() == "unlimited" else parse_size(b.strip()) for b in text.split(","))


def parse_rates(text: str | None) -> tuple[float, ...] | None:
    if not text:
        return None
    try:
        rates = tuple(float(r) for r in text.split(","))
    except ValueError:
        raise UdonError(f"--rates must be comma-separated probabilities, e.g. 0.05,0.01; got {text!r}") from None
    if not all(0.0 <= r <= 1.0 for r in rates):
        raise UdonError(f"--rates must be probabilities in [0, 1], got {text!r}")
    return rates


def register(app: typer.Typer) -> None:
    app.command("bench")(user_errors(bench_command))
