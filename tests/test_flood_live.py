"""A running udon-agent under an outsider's junk flood over loopback Zenoh (benchmarks/bench_flood.py, small).

Two real `udon-agent` processes map and exchange at 100 %; a raw Zenoh session without the team key puts 64 MiB
of junk on agent 0's keys (as its peer, as a stranger, as itself, link tables, keys outside the layout, some over
their kind's limit, a few over Zenoh's own). The benchmark's own clean-up stops every process, also when it fails.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
from bench_flood import FloodConfig, outcomes, run  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


@pytest.fixture(scope="module")
def flooded(tmp_path_factory):
    old = os.environ.get("UDON_CACHE")
    os.environ["UDON_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    try:
        res = run(FloodConfig(gib=64 / 1024, rate_mib_s=64, window_s=8, out=tmp_path_factory.mktemp("flood")))
        yield res, outcomes(res)
    finally:
        if old is None:
            os.environ.pop("UDON_CACHE", None)
        else:
            os.environ["UDON_CACHE"] = old


def test_the_flooded_agent_maps_on_and_accepts_nothing(flooded):
    res, out = flooded
    assert "error" not in res and out["no_crash"], res["run_folder"]
    assert out["accepted_from_outsider"] == 0
    assert out["queue_overflow"] == {}  # no genuine map pushed out of a queue
    assert out["genuine_maps_per_min"]["flood"] > 0 and out["genuine_maps_per_min"]["after"] > 0


def test_every_junk_message_that_reaches_the_gate_is_counted(flooded):
    res, out = flooded
    assert out["junk_messages"] > 20 and out["junk_reaching_the_gate"] < out["junk_messages"]  # some over Zenoh's
    assert out["junk_counted"] == out["junk_reaching_the_gate"], (res["victim_after"], res["junk"])
