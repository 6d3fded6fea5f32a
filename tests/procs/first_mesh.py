"""The viewer's first snapshot in a real browser: a quick team's checkpoints are collected and shown, screenshots
are taken until the scene changes, then the fused layer is unticked (the pixels that go away are the mesh's).
Shared by tests/test_viewer.py (the pixels are there) and benchmarks/bench_viewer_first_mesh.py (how soon)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from procs.browser import MESH_PIXELS, browser_page, changed, shot, wait_for
from procs.harness import free_port
from udon_mesh.agent.config import load_team_config
from udon_mesh.collect.collector import Collector, TeamView
from udon_mesh.collect.sources import CheckpointSource
from udon_mesh.collect.viewer import MapViewer, ViewerConfig
from udon_mesh.data.registry import open_dataset
from udon_mesh.demo import DATASET
from udon_mesh.evaluation.evaluate import EvalConfig


@dataclass(frozen=True)
class FirstMesh:
    meshed_s: float  # fetching, meshing and scoring the first snapshot
    page_s: float  # from viewer.show to the first screenshot with the mesh
    mesh_share: float  # share of the scene region that goes away when the fused layer is unticked
    rest_share: float  # share that differs between the unticked page and the blank one (should be small)

    @property
    def on_screen_s(self) -> float:
        return self.meshed_s + self.page_s


def show_first_snapshot(config: Path, folder: Path, timeout_s: float = 120.0) -> FirstMesh:
    """Collect ``config``'s checkpoints once, show them on a fresh page and measure; screenshots go to ``folder``."""
    cfg = load_team_config(config)
    source = CheckpointSource(cfg.checkpoint_dir(), team=cfg.name)
    collector = Collector(
        TeamView.from_team_config(cfg),
        open_dataset(DATASET, config_path=config),
        folder / "out",
        EvalConfig(mesh_voxel=0.1, n_samples=5000),
        report=False,
    )
    with (
        MapViewer(ViewerConfig(port=free_port())) as viewer,
        browser_page(viewer.url, "waiting for the first snapshot") as page,
    ):
        blank = shot(page, folder / "0_blank.png")  # connected, nothing collected yet
        began = time.monotonic()
        result = collector.write(source.fetch(), source="checkpoints")  # the first snapshot: mesh it, show it
        meshed_s = time.monotonic() - began
        viewer.show(result)
        shown, page_s = wait_for(page, folder / "1_shown.png", lambda im: changed(im, blank) > MESH_PIXELS, timeout_s)
        viewer.set_visible("fused", False)  # untick the fused layer: what is left is everything but the mesh
        hidden, _ = wait_for(page, folder / "2_hidden.png", lambda im: changed(im, shown) > MESH_PIXELS, timeout_s)
    return FirstMesh(meshed_s, page_s, changed(shown, hidden), changed(hidden, blank))
