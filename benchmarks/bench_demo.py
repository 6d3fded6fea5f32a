"""Wall-clock phases and outcome of one ``udon demo`` run on this machine; prints one JSON object.

Run: ``.venv/bin/python benchmarks/bench_demo.py`` (the default profile: 3 agents, 5% success, 240 s of mapping;
~5 minutes in all) or ``--profile quick --agents 2`` (seconds). Reports the phases of the run (agent start-up,
mapping, snapshot fetch, scoring), the rounds and frames each agent reached, its mean seconds per round, the
metrics of each map and of the fused map, and the machine's load average before and after (a shared machine
slows every agent, so compare runs only at similar load).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
from pathlib import Path

from udon_mesh.demo import PROFILES, DemoConfig, ProgressLine, run_demo


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="default", choices=sorted(PROFILES))
    ap.add_argument("--agents", type=int, default=3)
    ap.add_argument("--success-rate", type=float, default=0.05)
    ap.add_argument("--method", default="udon")
    ap.add_argument("--duration", type=float, default=None, help="mapping seconds (default: the profile's)")
    ap.add_argument("--out", type=Path, default=None, help="run folder (default: a temporary one, kept)")
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_demo_"))
    load_before = os.getloadavg()
    cfg = DemoConfig(n_agents=args.agents, success_rate=args.success_rate, method=args.method, profile=args.profile,
                     duration_s=args.duration, out=out)
    res = run_demo(cfg, progress=ProgressLine(period_s=30.0))
    mapping_s = res.timings.get("mapping_s")
    metrics = res.collected.metrics if res.collected else {}
    print(json.dumps({
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "load_before": [round(x, 2) for x in load_before],
                    "load_after": [round(x, 2) for x in os.getloadavg()]},
        "config": {"profile": args.profile, "agents": args.agents, "success_rate": args.success_rate,
                   "method": args.method, "mapping_s": cfg.mapping_s},
        "exit_code": res.exit_code, "reason": res.reason, "elapsed_s": res.elapsed_s, "timings_s": res.timings,
        "agents": {str(a): {"round": r, "frames": f, "s_per_round": round(mapping_s / r, 2) if mapping_s and r else None}
                   for a, (r, f) in res.progress.items()},
        "metrics": {name: {k: row.get(k) for k in ("artifacts_cm", "holes_cm", "completion_ratio")}
                    for name, row in [*metrics.get("agents", {}).items(), ("fused", metrics.get("fused") or {})]},
        "report": str(res.collected.report_path) if res.collected and res.collected.report_path else None,
    }, indent=2))


if __name__ == "__main__":
    main()
