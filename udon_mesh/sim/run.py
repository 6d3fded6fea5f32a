"""``udon sim``'s job: simulate a team, score every agent's map and the fused map, write the results.

Writes into ``out``: metrics.json, losses.csv, consensus_distance.csv, meshes/agent_<i>.ply, meshes/fused.ply,
config.json and report.md (with pictures).
"""

from __future__ import annotations

import csv
import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import torch

from transport.link import format_rate
from udon_mesh.consensus.fusion import fuse_maps
from udon_mesh.consensus.udon import UdonAgent, edge_dual_balance
from udon_mesh.data.frame import RGBDDataset
from udon_mesh.evaluation.evaluate import Scorer
from udon_mesh.evaluation.meshing import save_ply
from udon_mesh.evaluation.tables import mean_std
from udon_mesh.exchange.carried import starved_notes
from udon_mesh.map.field import NeuralField
from udon_mesh.sim.config import SimConfig
from udon_mesh.sim.simulator import EdgeStats, SimResult, Simulator

METRICS = ("artifacts_cm", "holes_cm", "completion_ratio")


def fused_field(result: SimResult, cfg: SimConfig) -> NeuralField:
    """A field holding the uncertainty-weighted fusion of every agent's map (Eq. 7's target, N agents)."""
    beta_l, beta_u = cfg.consensus.weight_bounds
    theta = fuse_maps(
        [a.mapper.theta.detach() for a in result.agents], [a.mapper.counters for a in result.agents], beta_l, beta_u
    )
    field = result.agents[0].mapper.field
    fused = NeuralField(field.cfg, field.bounds, field.decoders).to(theta.device)
    with torch.no_grad():
        fused.grid.table.copy_(theta)
    return fused


def simulate(
    cfg: SimConfig,
    dataset: RGBDDataset,
    out: Path | None = None,
    progress: Callable[[int, int], None] | None = None,
    write_report: bool = True,
    threads: int | None = None,
) -> dict:
    """Run the team, score it and (when ``out`` is given) write every output. Returns the metrics dict.
    ``threads``: torch threads (None: OMP_NUM_THREADS when set, else 2: more do not pay at these batch sizes)."""
    if threads is not None:
        torch.set_num_threads(threads)
    elif "OMP_NUM_THREADS" not in os.environ:
        torch.set_num_threads(2)
    start = time.time()
    result = Simulator(cfg, dataset).run(progress)
    sim_s = time.time() - start
    scorer = Scorer(dataset, range(len(dataset)), cfg.eval)  # the whole team's trajectory
    meshes, per_agent = {}, []
    for a in result.agents:
        mesh, m = scorer.score(a.mapper.field)
        meshes[f"agent {a.agent_id}"] = mesh
        per_agent.append({k: (m or {}).get(k) for k in METRICS})
    fused_metrics = None
    if len(result.agents) > 1:
        mesh, fm = scorer.score(fused_field(result, cfg))
        meshes["fused"] = mesh
        fused_metrics = {k: (fm or {}).get(k) for k in METRICS}
    stats = mean_std(per_agent, METRICS)
    metrics = {
        "method": cfg.method,
        "n_agents": cfg.n_agents,
        "success_rate": cfg.success_rate,
        "seed": cfg.seed,
        "protocol": cfg.eval.protocol,
        "per_agent": per_agent,
        "mean": {k: stats[k].mean for k in METRICS},
        "std": {k: stats[k].std for k in METRICS},
        "fused": fused_metrics if fused_metrics is not None else per_agent[0],
        "bytes_sent": result.bytes_sent,
        "bytes_control": result.bytes_control,
        "bytes_raw_fp32": result.bytes_raw_fp32,
        "messages_sent": result.messages_sent,
        "messages_delivered": result.messages_delivered,
        "bytes_per_sent_message": _per(result.bytes_sent, result.messages_sent),
        "bytes_per_delivered_message": _per(
            sum(e.bytes_delivered for e in result.edges.values()), result.messages_delivered
        ),
        "raw_bytes_per_message": result.bytes_raw_fp32 // max(1, result.messages_sent),
        "entries_per_sent_message": _per(result.entries_sent, result.messages_sent),
        "compression_vs_raw_fp32": _per(result.bytes_raw_fp32, result.bytes_sent),
        "rounds": [a.agent.round for a in result.agents],
        "theta_norm": [round(float(torch.linalg.vector_norm(a.mapper.theta.detach())), 3) for a in result.agents],
        # UDON: |p_ij|, |p_ji|, |p_ij + p_ji| per edge (they cancel when both ends step on the same two maps)
        "edge_duals": edge_dual_balance(
            {a.agent_id: a.agent.duals for a in result.agents if isinstance(a.agent, UdonAgent)}
        ),
        "primal_steps": [a.mapper.steps for a in result.agents],
        "codec_s": round(result.codec_s, 3),
        "mapping_s": round(result.mapping_s, 3),
        "wall_s": round(time.time() - start, 2),
        "sim_wall_s": round(sim_s, 2),
        # edges whose link did not carry their maps (carried.py): a budget beyond what --rate carries in a round
        "link_notes": starved_notes(e.carried for e in result.edges.values() if e.carried),
    }
    if out is not None:
        write_outputs(out, cfg, metrics, result, meshes, write_report)
    return metrics


def _per(a: float, b: float) -> float | None:
    return round(a / b, 3) if b else None


def write_outputs(out: Path, cfg: SimConfig, metrics: dict, result: SimResult, meshes: dict, report: bool) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    (out / "config.json").write_text(json.dumps(asdict(cfg), indent=2, default=str) + "\n")
    with open(out / "losses.csv", "w", newline="") as f:
        cols = ["agent", "round", "time_s", "reconstruction", "dual", "l2", "dual_norm", "heard"]
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        w.writerows(result.losses)
    with open(out / "consensus_distance.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time_s", "consensus_distance"])
        w.writerows(result.consensus_distance)
    (out / "meshes").mkdir(exist_ok=True)
    for name, mesh in meshes.items():
        save_ply(mesh, out / "meshes" / f"{name.replace(' ', '_')}.ply")
    if report:
        from udon_mesh.evaluation.report import write_report  # matplotlib is heavy; only when reporting

        rows = {f"agent {i}": m for i, m in enumerate(metrics["per_agent"])}
        if len(result.agents) > 1:
            rows["fused"] = metrics["fused"]
        edges = [_edge_row(cfg, e, result.losses[-1]["time_s"]) for e in result.edges.values()]
        losses: dict[str, dict[str, list[float]]] = {}
        for row in result.losses:
            series = losses.setdefault(f"agent {row['agent']}", {"reconstruction": [], "dual": [], "l2": []})
            for k in series:
                series[k].append(row[k])
        write_report(
            out,
            title=f"udon sim: {cfg.method}, {cfg.n_agents} agents, {100 * cfg.success_rate:g}% success",
            metrics=rows,
            protocol=cfg.eval.protocol,
            edges=edges,
            losses=losses,
            meshes=meshes,
            notes=metrics["link_notes"],
        )


def _edge_row(cfg: SimConfig, e: EdgeStats, end_s: float) -> dict:
    """One row of the report's edge table (udon_mesh.evaluation.tables); ``end_s``: the run's last simulated time."""
    return {
        "src": e.src,
        "dst": e.dst,
        "policy": _policy_text(cfg),
        "offered": e.offered,
        "delivered": e.delivered,
        "dropped": e.dropped,
        "replaced": e.carried.replaced if e.carried else 0,
        "rejected": e.rejected,
        "bytes": e.bytes_delivered,
        "last_contact_s": None if e.last_delivery_s is None else max(0.0, end_s - e.last_delivery_s),
    }


def _policy_text(cfg: SimConfig) -> str:
    """Every map link's policy in the report's edge table: success, and the declared rate and budget if any."""
    rate = "" if cfg.rate_bytes_per_s is None else f", {format_rate(cfg.rate_bytes_per_s)}"
    budget = "" if cfg.map_budget is None else f", {cfg.map_budget} B a message"
    return f"success {cfg.success_rate:g}{rate}{budget}"
