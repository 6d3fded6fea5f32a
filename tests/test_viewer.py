"""The live viewer in a real browser: headless Chromium (Debian's `chromium`, driven by playwright) opens the page
that the collector serves for a tiny team's checkpoints, and the screenshots must show the fused mesh. How soon
the mesh is on screen is a benchmark's figure (benchmarks/bench_viewer_first_mesh.py), not this test's."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest
import torch
from procs.browser import MESH_PIXELS, MISSING, available, browser_page, shot
from procs.first_mesh import show_first_snapshot
from procs.harness import free_port
from procs.quick_team import train_checkpoints, write_team

from udon_mesh.agent.config import load_team_config

pytestmark = pytest.mark.skipif(not available(), reason=MISSING)


@pytest.fixture(scope="module")
def team(tmp_path_factory):
    """A 2-agent quick-profile team whose maps are trained in-process and saved as checkpoints."""
    folder = tmp_path_factory.mktemp("team")
    old, threads = os.environ.get("UDON_CACHE"), torch.get_num_threads()
    os.environ["UDON_CACHE"] = str(folder / "cache")
    torch.set_num_threads(1)
    config = write_team(folder)
    train_checkpoints(config)
    yield config
    torch.set_num_threads(threads)
    if old is None:
        os.environ.pop("UDON_CACHE", None)
    else:
        os.environ["UDON_CACHE"] = old


def test_fused_mesh_is_on_screen_after_the_first_snapshot(team, tmp_path):
    seen = show_first_snapshot(team, tmp_path)
    print(
        f"fused mesh on screen {seen.on_screen_s:.1f} s after the snapshot (meshing and scoring {seen.meshed_s:.1f} "
        f"s, the page {seen.page_s:.1f} s); it covers {100 * seen.mesh_share:.1f} % of the scene region"
    )
    assert seen.mesh_share > MESH_PIXELS  # unticking the fused layer takes pixels away: the mesh was drawn
    assert seen.rest_share < seen.mesh_share  # and with it gone the page is (nearly) the blank one again


@pytest.mark.slow
def test_udon_collect_viewer_serves_the_team(team, tmp_path):
    """`udon-collect --from-checkpoints --viewer`: the page lists the layers and the tables, and refreshes."""
    port = free_port()
    cfg = load_team_config(team)
    cmd = [
        sys.executable,
        "-m",
        "udon_mesh.cli.collect",
        "--config",
        str(team),
        "--from-checkpoints",
        str(cfg.checkpoint_dir()),
        "--out",
        str(tmp_path / "out"),
        "--viewer",
        "--viewer-port",
        str(port),
        "--mesh-voxel",
        "0.1",
        "--samples",
        "5000",
        "--no-report",
        "--watch",
        "2",
    ]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    try:
        line = ""
        deadline = time.monotonic() + 120
        while "viewer at" not in line:
            assert time.monotonic() < deadline and proc.poll() is None, f"no viewer line from {cmd}"
            line = proc.stderr.readline()
        url = line.split("viewer at ")[1].split()[0]
        assert url == f"http://127.0.0.1:{port}"
        with browser_page(url, "refreshed") as page:
            for label in ("fused", "agent 0", "agent 1", "trajectories"):
                assert page.get_by_role("checkbox", name=label, exact=True).is_checked() == (
                    label not in ("agent 0", "agent 1")
                )
            assert page.get_by_text("no link counters").count() == 1  # checkpoints carry no status messages
            assert page.get_by_text("completion %").count() == 1  # the synthetic room has a ground-truth mesh
            shot(page, tmp_path / "cli.png")
    finally:
        proc.terminate()
        proc.wait(timeout=30)
