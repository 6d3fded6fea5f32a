"""Where an agent's Artifacts and Completion come from: space its own frames observed, or space only its peers
observed.

Run: ``.venv/bin/python benchmarks/metrics_by_view.py RUN_DIR [RUN_DIR ...]`` on ``udon sim`` / ``udon bench``
run folders (config.json, metrics.json, meshes/agent_<i>.ply; synthetic-room runs, or ``--dataset NAME``);
prints one JSON object (a list of runs) and a table on stderr.

Artifacts (paper; NICE-SLAM accuracy) is the mean distance from samples of an agent's mesh to the nearest
ground-truth sample. This script redoes that computation as ``evaluation.metrics.reconstruction_metrics`` does
(the run's EvalConfig: the GT culled to the team's trajectory, the same sample counts and seeds, the saved mesh)
and splits the mean into two additive parts by where each mesh sample lies: inside the space the agent's *own*
frames observed (frustum + occlusion, ``evaluation.observed.observed_mask_fn``, every ``cull_stride``-th own
frame) or only in space its peers' frames observed. ``artifacts_cm`` = ``own_cm`` + ``peer_only_cm``. Also the
share of samples more than 5 cm from the GT in each part. ``check_artifacts_cm`` is metrics.json's value for
the agent: the two differ only by the PLY round trip of the mesh.

Completion ratio (the share of ground-truth samples within 5 cm of the mesh) splits the same way by where each GT
sample lies: ``completion_own_pct`` over the GT samples the agent's own frames observed, ``completion_peer_only_pct``
over the rest (``gt_own_share`` of the samples are its own), so ``completion_ratio`` = ``gt_own_share`` x own + (1 -
``gt_own_share``) x peer-only. Peer-only space is what the exchange has to bring: a map there comes from the peers.
"""

from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path

import numpy as np
import torch
import trimesh
import typer

from udon_mesh.data.registry import open_dataset
from udon_mesh.data.splits import SplitConfig, agent_frames
from udon_mesh.evaluation.evaluate import EvalConfig, Scorer
from udon_mesh.evaluation.metrics import nearest_distances, sample_surface
from udon_mesh.evaluation.observed import observed_mask_fn

FAR_M = 0.05  # "far" samples: beyond the completion tolerance


def split_run(run: Path, dataset_name: str) -> dict:
    cfg = json.loads((run / "config.json").read_text())
    metrics = json.loads((run / "metrics.json").read_text())
    saved = cfg["eval"]  # runs from before the protocols were scored the fast way, cull_gt a mode string
    ev = EvalConfig(**{"protocol": "fast", **saved, "cull_gt": saved.get("cull_gt", True) not in ("none", False)})
    split = SplitConfig(
        mode=cfg["split"]["mode"], ranges=tuple(tuple(r) for r in cfg["split"]["ranges"]), stride=cfg["split"]["stride"]
    )
    ds = open_dataset(dataset_name)
    scorer = Scorer(ds, range(len(ds)), ev)  # the simulator's: the whole team's trajectory
    gt_rng = np.random.default_rng(np.random.SeedSequence(ev.seed).spawn(2)[1])
    gt_pts = sample_surface(scorer.gt, ev.n_samples, gt_rng)  # [n, 3], as reconstruction_metrics
    n = cfg["n_agents"]
    agents = []
    for a in range(n):
        own = agent_frames(len(ds), n, a, split)[:: ev.cull_stride or scorer.protocol.default_stride]
        seen = observed_mask_fn(ds.poses()[own], ds.intrinsics, [ds[i].depth for i in own], ev.mask_margin)
        mesh = trimesh.load(run / "meshes" / f"agent_{a}.ply", process=False)
        rec_rng = np.random.default_rng(np.random.SeedSequence(ev.seed).spawn(2)[0])
        pts = sample_surface(mesh, ev.n_samples, rec_rng)  # [n, 3]
        d = nearest_distances(pts, gt_pts)  # [n] metres
        in_own = seen(torch.as_tensor(pts)).numpy()  # [n] bool
        near = nearest_distances(gt_pts, pts) < ev.threshold  # [n] GT samples the mesh completes
        gt_own = seen(torch.as_tensor(gt_pts)).numpy()  # [n] bool
        agents.append(
            {
                "agent": a,
                "artifacts_cm": float(d.mean() * 100),
                "own_cm": float((d * in_own).mean() * 100),
                "peer_only_cm": float((d * ~in_own).mean() * 100),
                "own_share": float(in_own.mean()),
                "far_own_pct": float(np.mean((d > FAR_M) & in_own) * 100),
                "far_peer_only_pct": float(np.mean((d > FAR_M) & ~in_own) * 100),
                "check_artifacts_cm": metrics["per_agent"][a]["artifacts_cm"],
                "completion_ratio": float(near.mean() * 100),
                "gt_own_share": float(gt_own.mean()),
                "completion_own_pct": float(near[gt_own].mean() * 100) if gt_own.any() else None,
                "completion_peer_only_pct": float(near[~gt_own].mean() * 100) if not gt_own.all() else None,
                "check_completion_ratio": metrics["per_agent"][a]["completion_ratio"],
            }
        )
    keys = [k for k in agents[0] if k != "agent" and all(x[k] is not None for x in agents)]
    return {
        "run": str(run),
        "method": cfg["method"],
        "seed": cfg["seed"],
        "rounds": metrics.get("rounds"),
        "messages_delivered": metrics.get("messages_delivered"),
        "agents": agents,
        "mean": {k: statistics.fmean(x[k] for x in agents) for k in keys},
    }


def main(
    runs: list[Path] = typer.Argument(..., help="udon sim run folders"),
    dataset: str = typer.Option("synthetic-room", "--dataset", help="the runs' dataset (default: the built-in scene)"),
) -> None:
    """Split each run's Artifacts and Completion into own-view and peer-only parts (module doc)."""
    missing = [str(r) for r in runs if not (r / "config.json").is_file() or not (r / "meshes").is_dir()]
    if missing:
        sys.exit(f"not a finished udon sim run folder (config.json, meshes/): {', '.join(missing)}")
    out = [split_run(r, dataset) for r in runs]
    for r in out:
        m = r["mean"]
        print(
            f"{Path(r['run']).name:28s} artifacts {m['artifacts_cm']:5.2f} cm = own view {m['own_cm']:.2f} + "
            f"peer-only {m['peer_only_cm']:.2f} | > 5 cm: own {m['far_own_pct']:.1f} %, peer-only "
            f"{m['far_peer_only_pct']:.1f} % (metrics.json {m['check_artifacts_cm']:.2f}) | completion "
            f"{m['completion_ratio']:.2f} % = own view {m.get('completion_own_pct', float('nan')):.2f} % / peer-only "
            f"{m.get('completion_peer_only_pct', float('nan')):.2f} % (metrics.json {m['check_completion_ratio']:.2f})",
            file=sys.stderr,
        )
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    typer.run(main)
