"""How soon the viewer shows the fused mesh after the first snapshot (issue 20: "within 10 s of the first
snapshot"), in headless Chromium (Debian's `chromium`, playwright) on this machine.

A 2-agent team of the demo's quick profile is trained in-process and checkpointed (tests/procs/quick_team.py);
each trial opens a fresh viewer and browser, collects the checkpoints once (fetch, mesh, score), shows the result
and takes screenshots until the scene changes (tests/procs/first_mesh.py, the same scenario the viewer's test
checks for pixels). Meshing and software WebGL share the cores with whatever else runs, so the 1-minute load
average is printed beside each trial. Prints one JSON object.

    python benchmarks/bench_viewer_first_mesh.py              # 3 trials
    python benchmarks/bench_viewer_first_mesh.py --trials 5
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import tempfile
from pathlib import Path

import torch
import typer

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
from procs.browser import MISSING, available  # noqa: E402
from procs.first_mesh import show_first_snapshot  # noqa: E402
from procs.quick_team import train_checkpoints, write_team  # noqa: E402

TARGET_S = 10.0


def main(
    trials: int = typer.Option(3, min=1, help="fresh viewer and browser per trial, on the same checkpoints"),
    threads: int = typer.Option(1, min=1, help="torch threads of the collector (meshing, scoring)"),
) -> None:
    """Seconds from the first snapshot to the fused mesh on screen (module doc)."""
    if not available():
        raise SystemExit(f"bench_viewer_first_mesh: {MISSING}")
    torch.set_num_threads(threads)
    with tempfile.TemporaryDirectory(prefix="udon-first-mesh-") as tmp:
        folder = Path(tmp)
        os.environ["UDON_CACHE"] = str(folder / "cache")
        config = write_team(folder)
        train_checkpoints(config)
        runs = []
        for k in range(trials):
            trial = folder / f"trial{k}"
            trial.mkdir()
            seen = show_first_snapshot(config, trial)
            runs.append(
                {
                    "on_screen_s": round(seen.on_screen_s, 2),
                    "meshed_s": round(seen.meshed_s, 2),
                    "page_s": round(seen.page_s, 2),
                    "mesh_share": round(seen.mesh_share, 3),
                    "load_1min": round(os.getloadavg()[0], 2),
                }
            )
            print(f"trial {k + 1}/{trials}: {json.dumps(runs[-1])}", file=sys.stderr)
    on_screen = [r["on_screen_s"] for r in runs]
    print(
        json.dumps(
            {
                "command": " ".join(["python", *sys.argv]),
                "target_s": TARGET_S,
                "median_on_screen_s": round(statistics.median(on_screen), 2),
                "max_on_screen_s": max(on_screen),
                "within_target": sum(s < TARGET_S for s in on_screen),
                "trials": runs,
                "cpus": os.cpu_count(),
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    typer.run(main)
