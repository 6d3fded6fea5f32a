"""Wall-clock phases and outcome of one ``udon demo`` run on this machine; prints one JSON object.

Run: ``.venv/bin/python benchmarks/bench_demo.py`` (the default profile: 3 agents, 5% success, 240 s of mapping;
~5 minutes in all) or ``--profile quick --agents 2`` (seconds). Reports the phases of the run (agent start-up,
mapping, snapshot fetch, scoring), the rounds and frames each agent reached, its mean seconds per round, the
metrics of each map and of the fused map, and the machine's load average before and after (a shared machine
slows every agent, so compare runs only at similar load).
"""

from __future__ import annotations

import json
import os
import platform
import tempfile
from pathlib import Path
from typing import Literal

import typer

from udon_mesh.demo import PROFILES, DemoConfig, ProgressLine, run_demo

Profile = Literal[tuple(sorted(PROFILES))]


def main(
    profile: Profile = typer.Option("default", "--profile"),
    agents: int = typer.Option(3, "--agents"),
    success_rate: float = typer.Option(0.05, "--success-rate"),
    method: str = typer.Option("udon", "--method"),
    duration: float | None = typer.Option(None, "--duration", help="mapping seconds (default: the profile's)"),
    out: Path | None = typer.Option(None, "--out", help="run folder (default: a temporary one, kept)"),
) -> None:
    """Wall-clock phases and outcome of one udon demo run on this machine (module doc)."""
    out = out or Path(tempfile.mkdtemp(prefix="bench_demo_"))
    load_before = os.getloadavg()
    cfg = DemoConfig(
        n_agents=agents, success_rate=success_rate, method=method, profile=profile, duration_s=duration, out=out
    )
    res = run_demo(cfg, progress=ProgressLine(period_s=30.0))
    mapping_s = res.timings.get("mapping_s")
    metrics = res.collected.metrics if res.collected else {}
    print(
        json.dumps(
            {
                "machine": {
                    "cpus": os.cpu_count(),
                    "python": platform.python_version(),
                    "load_before": [round(x, 2) for x in load_before],
                    "load_after": [round(x, 2) for x in os.getloadavg()],
                },
                "config": {
                    "profile": profile,
                    "agents": agents,
                    "success_rate": success_rate,
                    "method": method,
                    "mapping_s": cfg.mapping_s,
                },
                "exit_code": res.exit_code,
                "reason": res.reason,
                "elapsed_s": res.elapsed_s,
                "timings_s": res.timings,
                "agents": {
                    str(a): {
                        "round": r,
                        "frames": f,
                        "s_per_round": round(mapping_s / r, 2) if mapping_s and r else None,
                    }
                    for a, (r, f) in res.progress.items()
                },
                "metrics": {
                    name: {k: row.get(k) for k in ("artifacts_cm", "holes_cm", "completion_ratio")}
                    for name, row in [*metrics.get("agents", {}).items(), ("fused", metrics.get("fused") or {})]
                },
                "report": str(res.collected.report_path) if res.collected and res.collected.report_path else None,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    typer.run(main)
