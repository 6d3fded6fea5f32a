"""Simulator and experiment machinery on a tiny scene: every method runs, same seed same numbers, bad input."""

import json
from dataclasses import replace

import pytest
import torch
from typer.testing import CliRunner

from udon_mesh.cli.main import app
from udon_mesh.config import DecoderConfig, MapConfig
from udon_mesh.consensus.config import ConsensusConfig
from udon_mesh.consensus.factory import METHODS
from udon_mesh.data.synthetic import SyntheticRoom
from udon_mesh.errors import ConfigError
from udon_mesh.evaluation.evaluate import EvalConfig
from udon_mesh.map.decoders import Decoders, save_decoders
from udon_mesh.sim.config import Partition, SimConfig, neighbours
from udon_mesh.sim.experiments import (
    PROFILES,
    base_config,
    equal_rounds_extra,
    setting_title,
    summarize,
    write_bandwidth,
)
from udon_mesh.sim.run import simulate
from udon_mesh.sim.simulator import Simulator


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim")
    torch.manual_seed(0)
    dec_path = root / "dec.pt"
    save_decoders(Decoders(DecoderConfig(), 32), dec_path, meta={"train_scenes": ["random init, tests only"]})
    ds = SyntheticRoom(n_frames=9, width=32, height=24, cache_dir=root / "cache")
    m = MapConfig()
    map_cfg = replace(
        m,
        grid=replace(m.grid, log2_table_size=11),
        decoder=replace(m.decoder, path=str(dec_path)),
        mapper=replace(m.mapper, rays_per_step=48),
    )
    return ds, map_cfg, dec_path, root


def cfg_for(map_cfg, method, **kw):
    base = dict(
        method=method,
        n_agents=3,
        success_rate=0.5,
        seed=1,
        consensus=ConsensusConfig(primal_steps=1, silent_edges="drop"),
        map=map_cfg,
        eval=EvalConfig(protocol="fast", mesh_voxel=0.2, n_samples=2000, cull_stride=3),
    )
    base.update(kw)
    return SimConfig(**base)


@pytest.mark.parametrize("method", METHODS)
def test_every_method_runs(tiny, method):
    ds, map_cfg, _, _ = tiny
    result = Simulator(cfg_for(map_cfg, method), ds).run()
    n_expected = 1 if method == "centralized" else 3
    assert len(result.agents) == n_expected
    assert all(torch.isfinite(a.mapper.theta).all() for a in result.agents)
    assert sum(a.mapper.steps for a in result.agents) == 9  # same compute budget: 9 frames x B = 1
    if method in ("none", "centralized"):
        assert result.messages_sent == 0
    else:
        assert result.messages_sent > 0 and 0 < result.messages_delivered <= result.messages_sent
        assert result.bytes_sent > 0 and result.bytes_raw_fp32 > result.bytes_sent
        # the plausibility bounds' defaults never touch an honest run (docs/security.md)
        assert all(
            a.protocol.bounds.clipped == 0 and a.protocol.rejections.count(reason="implausible") == 0
            for a in result.agents
        )


def test_same_seed_same_numbers_bit_for_bit(tiny):
    ds, map_cfg, _, _ = tiny
    a = Simulator(cfg_for(map_cfg, "udon"), ds).run()
    b = Simulator(cfg_for(map_cfg, "udon"), ds).run()
    assert a.losses == b.losses and a.bytes_sent == b.bytes_sent
    assert all(torch.equal(x.mapper.theta, y.mapper.theta) for x, y in zip(a.agents, b.agents))
    c = Simulator(cfg_for(map_cfg, "udon", seed=2), ds).run()
    assert c.losses != a.losses


def test_partition_blocks_an_agent(tiny):
    ds, map_cfg, _, _ = tiny
    cfg = cfg_for(map_cfg, "udon", success_rate=1.0, partitions=(Partition(2, 0.0, 100.0),))
    result = Simulator(cfg, ds).run()
    for (src, dst), e in result.edges.items():
        if 2 in (src, dst):
            assert e.delivered == 0
        else:
            assert e.delivered > 0


def test_graphs():
    assert neighbours(SimConfig(n_agents=4, graph="ring"))[0] == [1, 3]
    assert neighbours(SimConfig(n_agents=4, graph="line"))[0] == [1]
    assert neighbours(SimConfig(n_agents=3, graph="edges", edges=((0, 2),)))[1] == []
    assert neighbours(SimConfig(n_agents=3))[1] == [0, 2]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(method="admm"), "unknown method 'admm'"),
        (dict(n_agents=0), "between 1 and 64"),
        (dict(method="udon", n_agents=1), "at least 2 agents"),
        (dict(success_rate=5.0), "probability"),
        (dict(graph="star"), "unknown graph"),
        (dict(graph="edges"), "needs an edge list"),
        (dict(speeds=(1.0,)), "needs 3 positive"),
        (dict(frames_per_round=0), "frames-per-round"),
    ],
)
def test_bad_config_is_a_clear_error(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        SimConfig(**kwargs)


def test_cli_sim_writes_outputs_and_bad_input_is_clean(tiny, tmp_path, monkeypatch):
    ds, _, dec_path, root = tiny
    monkeypatch.setenv("UDON_CACHE", str(root / "cli-cache"))
    runner = CliRunner()
    bad = runner.invoke(app, ["sim", "--method", "nope", "--out", str(tmp_path / "x")])
    assert bad.exit_code == 2 and "unknown method 'nope'" in bad.output and "Traceback" not in bad.output
    bad = runner.invoke(app, ["sim", "--success-rate", "-1", "--out", str(tmp_path / "x")])
    assert bad.exit_code == 2 and "probability" in bad.output
    bad = runner.invoke(app, ["sim", "--dataset", "no-such-scene", "--out", str(tmp_path / "x")])
    assert bad.exit_code == 2 and "no-such-scene" in bad.output
    bad = runner.invoke(app, ["sim", "--schedule", "jacobi", "--out", str(tmp_path / "x")])
    assert bad.exit_code == 2 and "asynchronous, synchronous" in bad.output and "Traceback" not in bad.output
    bad = runner.invoke(app, ["sim", "--frames", "5:2", "--out", str(tmp_path / "x")])
    assert bad.exit_code == 2 and "selects no frames" in bad.output and "Traceback" not in bad.output


def test_agents_experiment_gives_every_team_size_the_rounds_per_agent_of_table_one():
    assert [equal_rounds_extra(300, n) for n in (3, 4, 6, 8)] == [0, 25, 50, 63]  # 100 rounds per agent each
    assert equal_rounds_extra(24, 2) == 0  # a smaller team already has more rounds per agent
    cfg = base_config(PROFILES["cpu"], "udon", 8, 0.05, 0, equal_rounds_extra(300, 8))
    assert cfg.extra_rounds == 63 and cfg.consensus.primal_steps == PROFILES["cpu"].primal_steps


def test_a_profiles_rho_reaches_every_methods_consensus_and_defaults_to_the_authors():
    assert base_config(PROFILES["cpu"], "cadmm", 3, 0.2, 0).consensus.rho == ConsensusConfig().rho == 1e-4
    weaker = replace(PROFILES["cpu"], rho=1e-5)
    assert {base_config(weaker, m, 3, 0.2, 0).consensus.rho for m in ("cadmm", "ramen", "udon")} == {1e-5}


def test_simulate_reports_each_edges_duals_and_the_map_norms(tiny):
    ds, map_cfg, _, _ = tiny
    metrics = simulate(cfg_for(map_cfg, "udon", success_rate=1.0), ds)
    rows = metrics["edge_duals"]
    assert [r["edge"] for r in rows] == [[0, 1], [0, 2], [1, 2]]
    assert all(r["norm_ij"] > 0 and r["norm_ji"] > 0 and r["norm_sum"] >= 0 for r in rows)
    assert len(metrics["theta_norm"]) == 3 and all(n > 0 for n in metrics["theta_norm"])
    assert simulate(cfg_for(map_cfg, "macim"), ds)["edge_duals"] == []  # no duals


def test_cli_sim_frames_picks_the_trajectory_the_team_shares_out(tiny, tmp_path, monkeypatch):
    _, _, _, root = tiny
    monkeypatch.setenv("UDON_CACHE", str(root / "cli-cache"))
    out = tmp_path / "sim"
    res = CliRunner().invoke(
        app,
        [
            "sim",
            "--frames",
            "0:12",
            "--stride",
            "2",
            "--agents",
            "2",
            "--rays",
            "32",
            "-B",
            "1",
            "--success-rate",
            "1.0",
            "--mesh-voxel",
            "0.2",
            "--no-report",
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["rounds"] == [3, 3]  # frames 0, 2, ..., 10 split between two agents, one round per frame
    assert [e["edge"] for e in metrics["edge_duals"]] == [[0, 1]]


def test_a_synchronous_schedule_pairs_the_same_two_maps_at_both_ends_of_an_edge(tiny):
    """At 100 % with equal speeds and exact coding both ends of an edge step on (Theta_i^t, Theta_j^t): Eq. (6)'s two
    steps are negatives of each other, so the edge's duals cancel to rounding; in the asynchronous schedule they do
    not. (With the lattice coding each end pairs its exact map with the other's coded one: no exact cancelling.)"""
    ds, map_cfg, _, _ = tiny
    for schedule in ("synchronous", "asynchronous"):
        metrics = simulate(cfg_for(map_cfg, "udon", success_rate=1.0, schedule=schedule, quantize="none"), ds)
        assert metrics["rounds"] == [3, 3, 3]
        ratios = [r["norm_sum"] / r["norm_ij"] for r in metrics["edge_duals"]]
        assert len(ratios) == 3 and all(r["norm_ij"] > 0 for r in metrics["edge_duals"])
        if schedule == "synchronous":
            assert max(ratios) < 1e-5, ratios
        else:
            assert min(ratios) > 0.01, ratios
    with pytest.raises(ConfigError, match="schedule"):
        cfg_for(map_cfg, "udon", schedule="jacobi")


def test_symmetric_links_deliver_or_lose_an_edges_two_maps_of_a_round_together(tiny):
    ds, map_cfg, _, _ = tiny

    def delivered(result):  # per directed edge: how many of its maps arrived
        return {e: s.delivered for e, s in result.edges.items()}

    sym = delivered(Simulator(cfg_for(map_cfg, "macim", symmetric_links=True), ds).run())
    assert all(sym[(i, j)] == sym[(j, i)] for i, j in sym)
    indep = delivered(Simulator(cfg_for(map_cfg, "macim", symmetric_links=False), ds).run())
    assert any(indep[(i, j)] != indep[(j, i)] for i, j in indep)  # independent draws (same seed) differ


def test_a_byte_budget_caps_every_map_message_and_the_rest_comes_later(tiny):
    """--budget: every map message the links saw fits the budget, the budget binds, and the team still learns from
    its peers (its maps differ from no communication)."""
    ds, map_cfg, _, _ = tiny
    budget = 3000
    # exact coding: this tiny run moves the map by less than half a lattice step (nothing would be owed)
    sim = Simulator(cfg_for(map_cfg, "udon", success_rate=1.0, map_budget=budget, extra_rounds=4, quantize="none"), ds)
    sizes = []
    for (_, _, channel), link in sim.links.items():
        offer = link.offer
        link.offer = lambda data, now, offer=offer, ch=channel: (sizes.append((ch, len(data))), offer(data, now))[1]
    result = sim.run()
    map_sizes = [n for ch, n in sizes if ch == "map"]
    assert map_sizes and max(map_sizes) <= budget
    lonely = Simulator(cfg_for(map_cfg, "none", success_rate=1.0, extra_rounds=4), ds).run()
    assert not torch.equal(result.agents[0].mapper.theta, lonely.agents[0].mapper.theta)
    assert max(map_sizes) > 0.8 * budget  # the budget bound: the first messages left entries out for later
    sides = [s for a in result.agents for s in a.protocol.stats.values()]
    assert result.entries_sent == sum(s.entries_sent for s in sides) > 0


def test_a_budget_beyond_what_the_rate_carries_in_a_round_is_named_in_the_report(tiny, tmp_path):
    """A link whose declared rate carries a fifth of a message a round keeps only the newest map: the report's edge
    table counts the replaced maps and a note names the edge, what a message needs and what the rate carries; the
    same budget on an unlimited link gets no note."""
    ds, map_cfg, _, _ = tiny
    kw = dict(success_rate=1.0, map_budget=3000, extra_rounds=4, quantize="none")
    metrics = simulate(cfg_for(map_cfg, "udon", rate_bytes_per_s=600.0, **kw), ds, tmp_path / "slow")
    assert len(metrics["link_notes"]) == 6 + 1  # every directed edge of the 3-agent team, then what to do
    assert "edge 0 -> 1 did not carry its maps" in metrics["link_notes"][0]
    assert "its declared rate is 600 B/s" in metrics["link_notes"][0] and "--budget" in metrics["link_notes"][-1]
    report = (tmp_path / "slow" / "report.md").read_text()
    assert "| replaced |" in report.replace("  ", " ") and "did not carry its maps" in report
    assert simulate(cfg_for(map_cfg, "udon", **kw), ds)["link_notes"] == []


def test_the_default_driver_is_the_authors_and_a_collapsing_combination_is_refused(tiny):
    ds, map_cfg, _, _ = tiny
    cfg = SimConfig()
    assert (cfg.schedule, cfg.symmetric_links, cfg.consensus.silent_edges) == ("synchronous", True, "drop")
    anchor = ConsensusConfig(primal_steps=1, silent_edges="anchor")
    with pytest.raises(ConfigError, match="collapse"):
        cfg_for(map_cfg, "udon", consensus=anchor)  # synchronous + anchor on lossy links
    cfg_for(map_cfg, "udon", consensus=anchor, schedule="asynchronous")  # the daemons' rounds: fine
    cfg_for(map_cfg, "udon", consensus=anchor, success_rate=1.0)  # anchor is drop when every edge is heard


def test_a_table_title_names_a_driver_other_than_the_authors():
    cpu = PROFILES["cpu"]
    assert setting_title("synthetic-room", cpu) == "synthetic-room, cpu profile"
    daemons = replace(cpu, schedule="asynchronous", silent_edges="anchor")
    assert setting_title("room", daemons) == "room, cpu profile; asynchronous rounds, UDON silent edges anchor"
    assert setting_title("room", replace(cpu, symmetric_links=False)) == "room, cpu profile; a draw per direction"


def test_the_authors_cadence_maps_every_kth_frame_and_gives_the_first_round_more_steps(tiny):
    """frames_per_round = 2 over 3 frames per agent: 2 rounds (frames 2 + 1), the first of 4 steps, then B = 1."""
    ds, map_cfg, _, _ = tiny
    result = Simulator(cfg_for(map_cfg, "udon", frames_per_round=2, first_round_steps=4), ds).run()
    for a in result.agents:
        assert a.agent.round == 2 and a.cursor == 3 and a.mapper.frames_seen == 3
        assert a.mapper.steps == 4 + 1
    rounds = [row["round"] for row in result.losses if row["agent"] == 0]
    assert rounds == [0, 1]


def _bandwidth_run(group: str, method: str, delivered: int) -> dict:
    metrics = {"artifacts_cm": 5.0, "holes_cm": 7.0, "completion_ratio": 31.0}
    return {
        "group": group,
        "method": method,
        "metrics": {
            "per_agent": [metrics] * 3,
            "fused": {"completion_ratio": 31.5},
            "bytes_sent": 9000 * delivered,
            "messages_delivered": delivered,
            "bytes_per_delivered_message": 9000 if delivered else None,
        },
    }


@pytest.mark.parametrize("delivered", [0, 4])
def test_the_bandwidth_table_says_when_no_map_message_got_through(tmp_path, delivered):
    """A tiny run at 5 % (``--quick``) may deliver nothing: its rows are no communication's, and table.md says so
    rather than print the same numbers for every budget."""
    results = [_bandwidth_run("5% 16 kB", "udon", delivered), _bandwidth_run("5% none", "none", 0)]
    write_bandwidth(tmp_path, summarize("bandwidth", PROFILES["quick"], results), "fast")
    table = (tmp_path / "table.md").read_text()
    assert ("1 of 1 communicating rows delivered no map message" in table) is (delivered == 0)
    assert ("| 5% 16 kB | udon | 9,000 |" in table) is (delivered > 0)
