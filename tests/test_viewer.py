"""The live viewer in a real browser: headless Chromium (Debian's `chromium`, driven by playwright) opens the page
that the collector serves for a tiny team's checkpoints, and the screenshots must show the fused mesh."""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from procs.harness import free_port
from procs.quick_team import train_checkpoints, write_team

from udon_mesh.agent.config import load_team_config
from udon_mesh.collect.collector import Collector, TeamView
from udon_mesh.collect.sources import CheckpointSource
from udon_mesh.collect.viewer import MapViewer, ViewerConfig
from udon_mesh.data.registry import open_dataset
from udon_mesh.demo import DATASET
from udon_mesh.evaluation.evaluate import EvalConfig

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
try:
    from playwright.sync_api import sync_playwright
except ImportError:  # the [test] extra brings it
    sync_playwright = None
pytestmark = pytest.mark.skipif(
    CHROMIUM is None or sync_playwright is None,
    reason="no headless browser: apt-get install chromium, pip install playwright",
)
# Headless Chromium as root on a closed network: no sandbox, no background fetches, WebGL in software.
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
VIEW = (960, 640)  # viewport; viser's control panel covers the right ~330 px, the scene is measured left of it
SCENE = (slice(170, 640), slice(0, 600))  # rows, columns of the screenshot compared (below the notification)
MESH_PIXELS = 0.01  # the mesh must change at least 1 % of that region
FIRST_MESH_S = 10.0  # the target: the fused mesh on screen within 10 s of the first snapshot, on an idle machine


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


@contextlib.contextmanager
def browser_page(url: str, ready: str):
    """A page of headless Chromium at ``url`` once it shows the text ``ready`` (playwright gives the browser a
    fresh profile)."""
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": VIEW[0], "height": VIEW[1]})
            page.goto(url)
            page.get_by_text(ready).wait_for(timeout=90_000)
            yield page
        finally:
            browser.close()


def shot(page, path: Path) -> np.ndarray:
    """A screenshot [H, W, 3] int (also saved at ``path`` to look at when a test fails)."""
    png = page.screenshot(timeout=180_000)  # the first frame with a new kind of node can take long in software
    path.write_bytes(png)
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)


def changed(a: np.ndarray, b: np.ndarray) -> float:
    """Share of the scene region whose colour differs by more than 30 levels in some channel."""
    return float((np.abs(a[SCENE] - b[SCENE]).max(axis=-1) > 30).mean())


def wait_for(page, path: Path, test, timeout: float) -> tuple[np.ndarray, float]:
    """Screenshots until ``test(image)`` holds; (the image, seconds it took); fails after ``timeout``."""
    start = time.monotonic()
    while True:
        img = shot(page, path)
        if test(img):
            return img, time.monotonic() - start
        assert time.monotonic() - start < timeout, f"the page did not change as expected within {timeout} s ({path})"
        time.sleep(0.2)


def test_fused_mesh_is_on_screen_within_10_s_of_the_first_snapshot(team, tmp_path):
    cfg = load_team_config(team)
    source = CheckpointSource(cfg.checkpoint_dir(), team=cfg.name)
    collector = Collector(
        TeamView.from_team_config(cfg),
        open_dataset(DATASET, config_path=team),
        tmp_path / "out",
        EvalConfig(mesh_voxel=0.1, n_samples=5000),
        report=False,
    )
    with (
        MapViewer(ViewerConfig(port=free_port())) as viewer,
        browser_page(viewer.url, "waiting for the first snapshot") as page,
    ):
        blank = shot(page, tmp_path / "0_blank.png")  # connected, nothing collected yet
        began = time.monotonic()
        result = collector.write(source.fetch(), source="checkpoints")  # the first snapshot: mesh it, show it
        meshed_s = time.monotonic() - began
        viewer.show(result)
        shown, waited = wait_for(page, tmp_path / "1_shown.png", lambda img: changed(img, blank) > MESH_PIXELS, 60)
        first_mesh_s = time.monotonic() - began
        viewer.set_visible("fused", False)  # untick the fused layer: what is left is everything but the mesh
        hidden, _ = wait_for(page, tmp_path / "2_hidden.png", lambda img: changed(img, shown) > MESH_PIXELS, 30)
    mesh_share = changed(shown, hidden)
    print(
        f"fused mesh on screen {first_mesh_s:.1f} s after the snapshot (meshing and scoring {meshed_s:.1f} s, "
        f"the page {waited:.1f} s); it covers {100 * mesh_share:.1f} % of the scene region"
    )
    assert mesh_share > MESH_PIXELS and changed(hidden, blank) < mesh_share  # the pixels are the mesh's
    # Meshing and software WebGL share the cores with whatever else runs: at a 1-minute load average of L on
    # N cores the target's 10 s stretch by L / N (measured at load 5-8 on 2 cores: 8-14 s meshing, 9-15 s page).
    budget = FIRST_MESH_S * max(1.0, os.getloadavg()[0] / (os.cpu_count() or 1))
    assert first_mesh_s < budget, f"{first_mesh_s:.1f} s > {budget:.1f} s (10 s at load {os.getloadavg()[0]:.1f})"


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
