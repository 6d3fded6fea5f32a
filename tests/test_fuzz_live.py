"""A live udon-agent under a few hundred bad messages over loopback Zenoh (benchmarks/bench_fuzz.py, small).

One module-scoped run: a reference agent and a fuzzed agent (real `udon-agent` processes, tiny map), the fuzzer
on a raw Zenoh session in this process, paced on the agent's signed status messages (never on sleeps). Every
process is stopped by the benchmark's own clean-up, also when it fails.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
from bench_fuzz import FuzzConfig, run, write_team  # noqa: E402
from procs.fuzz_messages import Shadow  # noqa: E402

from transport.parts import BadPart, Part, PartReceiver, encode_part  # noqa: E402
from udon_mesh.agent.config import load_team_config  # noqa: E402
from udon_mesh.data.registry import open_dataset  # noqa: E402

pytestmark = pytest.mark.timeout(180)
MESSAGES = 300  # >= procs.fuzz_messages.OVERSIZE_EVERY, so one oversize message is among them


@pytest.fixture(scope="module")
def fuzzed(tmp_path_factory):
    old = os.environ.get("UDON_CACHE")
    os.environ["UDON_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    try:
        yield run(FuzzConfig(messages=MESSAGES, out=tmp_path_factory.mktemp("fuzz"), seed=5))
    finally:
        if old is None:
            os.environ.pop("UDON_CACHE", None)
        else:
            os.environ["UDON_CACHE"] = old


def test_agent_survives_with_the_reference_map_and_counts_each_rejection_under_its_reason(fuzzed):
    res = fuzzed
    assert res["agent_exit"] == 0 and res["reference_exit"] == 0, res["run_folder"]
    assert not res["agent_log"]["traceback"] and res["agent_log"]["stop"] == [f"{res['rounds']} rounds done"]
    assert res["sent"] == MESSAGES and not res["agent_stopped_before_the_fuzzer"] and not res["stalled_batches"]
    assert res["map_identical"], res["final_round"]
    assert res["dropped_by_queue"] == 0
    # per (peer, reason) exactly what the codec says of each message
    assert res["counted_as_expected"], (res["by_reason"], res["expected_by_reason"])
    deep = {
        "oversize",
        "truncated",
        "bad_signature",
        "wrong_sender",
        "replay",
        "stale",
        "bad_body",
        "bad_payload",
        "bad_compression",
        "non_finite",
        "index_range",
        "index_order",
        "oversize_decompressed",
        "bad_shape",
    }
    assert deep <= set(res["by_reason"]), sorted(deep - set(res["by_reason"]))


def test_every_message_shows_in_the_status_as_rejected_ignored_or_malformed(fuzzed):
    res = fuzzed
    assert res["ignored"] > 0 and res["malformed_keys"] > 0, "the probes (old link tables, bad keys) were not sent"
    assert res["ignored_as_expected"] and res["malformed_as_expected"], (res["ignored"], res["malformed_keys"])
    assert res["bad_parts_as_expected"], res["bad_parts"]
    assert res["every_message_accounted"], (
        res["sent"],
        res["rejected"],
        res["ignored"],
        res["malformed_keys"],
        res["dropped_by_queue"],
    )


def test_a_map_cut_to_nothing_is_a_bad_part_to_the_agent_and_to_the_fuzzer(tmp_path):
    """No part carries an empty message (a part holds at least one byte), so Node counts a 0-byte map in
    ``bad_parts`` before the codec sees it; the fuzzer's shadow must expect just that (bench_fuzz once waited for a
    "truncated" that never came)."""
    with pytest.raises(BadPart):
        PartReceiver(1024).on_part(1, encode_part(Part(stream=1, message=1, offset=0, total=0, data=b"")))
    team = load_team_config(write_team(tmp_path))
    initial = team.initial_map(open_dataset("tiny", config_path=team.file).bounds)
    shadow = Shadow(team, team.transport.team_key(), initial)
    assert shadow.outcome("map", 1, b"") == "bad_part"
    assert shadow.outcome("map", 1, b"x") == "truncated"
