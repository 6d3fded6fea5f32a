"""Issue 17's targets for the real-link runs of benchmarks/bench_netns.py: each capped scenario of one coding against
the uncapped team, run first and (with capped scenarios) again last, so that the references bracket the capped runs
in time on a machine whose speed drifts."""

from __future__ import annotations

import statistics
from typing import Any

REFERENCES = ("uncapped", "uncapped_again")  # the uncapped team first and, with capped scenarios, last


def targets(runs: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Per capped scenario of one coding, against its uncapped runs (the mean of the first and the last, which
    bracket the capped ones in time): issue 17's targets with the numbers."""
    bases = [r for name, r in runs.items() if name in REFERENCES]
    rpm = [r["rounds_per_min_mean"] for r in bases if r["rounds_per_min_mean"]]
    fused = [r["fused"]["completion_ratio"] for r in bases if r["fused"]]
    base_rpm, base_fused = (statistics.fmean(v) if v else None for v in (rpm, fused))
    out: dict[str, Any] = {}
    if len(bases) == 2:  # how far the machine drifted over the run: the yardstick of the rounds ratios
        first, last = (r["rounds_per_min_mean"] for r in bases)
        out["uncapped_drift"] = {
            "rounds_per_min": [first, last],
            "last_vs_first": round(last / first, 3) if first and last else None,
        }
    for name, r in runs.items():
        if name in REFERENCES:
            continue
        rpm = r["rounds_per_min_mean"]
        ratio = None if not base_rpm or rpm is None else round(rpm / base_rpm, 3)
        comp = None if base_fused is None or not r["fused"] else round(r["fused"]["completion_ratio"] - base_fused, 2)
        growth = max((v["growth_pct"] for v in r["rss_mb"].values()), default=None)
        age = r["max_newest_map_age_s"]
        out[name] = {
            "zero_transport_closes": sum(r["zenoh_transport_closes"].values()) == 0,
            "newest_map_at_most_10s_old": age is not None and age <= 10.0,
            "max_newest_map_age_s": age,
            "rounds_per_min_vs_uncapped": ratio,
            "rounds_within_10pct": ratio is not None and ratio >= 0.9,
            "fused_completion_points_vs_uncapped": comp,
            "fused_within_1_point": comp is not None and comp >= -1.0,
            "max_rss_growth_pct": growth,
        }
        if name == "cut":
            ph = r["cut"]["delivered_per_min_by_phase"]
            out[name]["other_edges_during_vs_before"] = {
                e: round(ph[e]["during"] / ph[e]["before"], 3)
                if ph[e]["before"] and ph[e]["during"] is not None
                else None
                for e in ("0->1", "1->0")
            }
    return out
