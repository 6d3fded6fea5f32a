"""What an agent holds: checkpoint bytes per item and resident memory of the agents of one ``udon demo`` run.

Run: ``.venv/bin/python benchmarks/bench_agent_state.py`` (the demo's default profile and map, 3 agents, 100 %
success so that every agent holds both peers' maps, 60 s of mapping; ~2 minutes) or ``--checkpoint FILE`` to
break down one existing checkpoint. Prints one JSON object: per agent the checkpoint's size, its bytes per item
(docs/architecture.md, "What an agent holds") and as a multiple of the map (theta's float32 bytes), the peak and
last resident set size of each agent process, and its peak unique (USS) and proportional (PSS) set sizes (sampled
every second with psutil).
"""

from __future__ import annotations

import json
import os
import tempfile
import threading
import time
from pathlib import Path
from typing import Literal

import psutil
import torch
import typer

from udon_mesh.demo import PROFILES, DemoConfig, ProgressLine, run_demo

MB = 1e6
ITEMS = {  # checkpoint path prefix -> item (the first match names a tensor's or a blob's bytes)
    "/theta": "map theta",
    "/counters": "map counters",
    "/agent/problem/optimizer": "Adam moments",
    "/agent/problem/keyframes": "keyframe rays",
    "/agent/problem/current": "current frame rays",
    "/agent/algorithm/duals": "duals (one per edge)",
    "/agent/algorithm/dual": "duals (one per edge)",
    "/agent/algorithm/last": "peers' last maps (anchor rule)",
    "/agent/inbox": "messages not yet used",
    "/protocol/receiver": "replicas of the peers' maps",
}
Profile = Literal[tuple(sorted(PROFILES))]


def breakdown(path: Path) -> dict:
    """Bytes per item of the checkpoint at ``path`` (tensors sharing storage counted once)."""
    data = torch.load(path, map_location="cpu", weights_only=True)
    seen: set[int] = set()
    items: dict[str, int] = {}

    def add(where: str, n: int) -> None:
        item = next((name for prefix, name in ITEMS.items() if where.startswith(prefix)), "other")
        items[item] = items.get(item, 0) + n

    def walk(x, where: str) -> None:
        if isinstance(x, torch.Tensor):
            key = x.untyped_storage().data_ptr()
            if key not in seen:
                seen.add(key)
                add(where, x.untyped_storage().nbytes())
        elif isinstance(x, (bytes, bytearray)):
            add(where, len(x))
        elif isinstance(x, dict):
            for k, v in x.items():
                walk(v, f"{where}/{k}")
        elif isinstance(x, (list, tuple)):
            for v in x:
                walk(v, where)

    walk(data, "")
    theta_bytes = data["theta"].numel() * 4
    size = path.stat().st_size
    return {
        "file_mb": round(size / MB, 2),
        "x_map": round(size / theta_bytes, 2),
        "map_mb": round(theta_bytes / MB, 2),
        "version": data["version"],
        "items_mb": {k: round(v / MB, 2) for k, v in sorted(items.items(), key=lambda kv: -kv[1])},
    }


def sample_rss(stop: threading.Event, samples: dict[int, list[tuple[int, int, int]]]) -> None:
    """(resident, unique, proportional) bytes of every ``udon-agent`` process below this one, every second until
    ``stop``. Resident counts the shared libraries (torch's) in every process; unique (USS) is what the process
    alone holds, proportional (PSS) splits each shared page among the processes that map it (psutil, smaps)."""
    me = psutil.Process()
    while not stop.wait(1.0):
        for p in me.children(recursive=True):
            try:
                cmd = p.cmdline()
                if any("udon-agent" in c or "udon_mesh.agent" in c for c in cmd) and "--id" in cmd:
                    m = p.memory_full_info()
                    samples.setdefault(int(cmd[cmd.index("--id") + 1]), []).append((m.rss, m.uss, m.pss))
            except (psutil.Error, ValueError, IndexError):
                pass


def main(
    checkpoint: Path | None = typer.Option(None, "--checkpoint", help="only break down this checkpoint file"),
    profile: Profile = typer.Option("default", "--profile"),
    agents: int = typer.Option(3, "--agents"),
    success_rate: float = typer.Option(1.0, "--success-rate"),
    duration: float = typer.Option(60.0, "--duration", help="mapping seconds"),
    out: Path | None = typer.Option(None, "--out", help="run folder (default: a temporary one, kept)"),
) -> None:
    """Checkpoint bytes per item and resident memory of the agents of one demo run (module doc)."""
    if checkpoint:
        print(json.dumps(breakdown(checkpoint), indent=2))
        return
    out = out or Path(tempfile.mkdtemp(prefix="bench_agent_state_"))
    cfg = DemoConfig(n_agents=agents, success_rate=success_rate, profile=profile, duration_s=duration, out=out)
    stop, samples = threading.Event(), {}
    sampler = threading.Thread(target=sample_rss, args=(stop, samples), daemon=True)
    sampler.start()
    began = time.monotonic()
    res = run_demo(cfg, progress=ProgressLine(period_s=30.0))
    stop.set()
    sampler.join()
    held = {}
    for a in range(agents):
        ckpt = out / "checkpoints" / f"agent_{a}.ckpt"
        rss = samples.get(a, [])
        held[str(a)] = {
            "checkpoint": breakdown(ckpt) if ckpt.exists() else None,
            "rss_peak_mb": round(max(r for r, _, _ in rss) / MB, 1) if rss else None,
            "rss_last_mb": round(rss[-1][0] / MB, 1) if rss else None,
            "uss_peak_mb": round(max(u for _, u, _ in rss) / MB, 1) if rss else None,
            "pss_peak_mb": round(max(q for _, _, q in rss) / MB, 1) if rss else None,
        }
    print(
        json.dumps(
            {
                "config": {"profile": profile, "agents": agents, "success_rate": success_rate, "mapping_s": duration},
                "exit_code": res.exit_code,
                "elapsed_s": round(time.monotonic() - began, 1),
                "load": [round(x, 2) for x in os.getloadavg()],
                "agents": held,
                "run": str(out),
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    typer.run(main)
