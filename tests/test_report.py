"""Tables, plots and the run report (udon_mesh.evaluation.tables / plots / report)."""

from __future__ import annotations

import re
from pathlib import Path
from urllib.parse import unquote

import numpy as np
import pytest
import trimesh
from PIL import Image
from rich.console import Console

from udon_mesh.errors import ConfigError, DataError
from udon_mesh.evaluation.plots import (
    auto_scale,
    bar_chart,
    bar_charts_all_metrics,
    plot_consensus_distance,
    plot_losses,
)
from udon_mesh.evaluation.report import write_report
from udon_mesh.evaluation.tables import (
    MeanStd,
    edges_markdown,
    edges_rich_table,
    format_bytes,
    mean_std,
    metrics_markdown,
    metrics_rich_table,
)

GROUPS = ["20%", "10%", "5%", "1%"]
METHODS = ["none", "cadmm", "macim", "ramen", "udon", "centralized"]


def table_rows(markdown: str) -> dict[str, list[str]]:
    """Markdown table -> {first cell: other cells}, header and rule lines dropped."""
    rows = {}
    for line in (x for x in markdown.splitlines()[2:] if x.startswith("|")):
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", line)[1:-1]]
        rows[cells[0]] = cells[1:]
    return rows


def assert_png(path: Path, min_size: tuple[int, int] = (100, 100)) -> None:
    """A readable PNG of at least ``min_size`` px with something drawn on it (not one flat colour)."""
    assert path.is_file() and path.stat().st_size > 0
    with Image.open(path) as img:
        assert img.format == "PNG"
        assert img.size[0] >= min_size[0] and img.size[1] >= min_size[1]
        pixels = np.asarray(img.convert("L"))
    assert pixels.std() > 1.0


# -- tables ---------------------------------------------------------------------------------------------------
def test_mean_std_ignores_none_and_counts_it():
    rows = [
        {"artifacts_cm": 2.0, "holes_cm": None, "completion_ratio": 10.0},
        {"artifacts_cm": 4.0, "holes_cm": None, "completion_ratio": 30.0},
        {"artifacts_cm": None, "holes_cm": None, "completion_ratio": 0.0},
    ]
    out = mean_std(rows)
    assert out["artifacts_cm"] == MeanStd(3.0, 1.0, 2, 1)  # population std of (2, 4)
    assert out["holes_cm"] == MeanStd(None, None, 0, 3)
    assert out["completion_ratio"].mean == pytest.approx(40.0 / 3)
    assert out["completion_ratio"].n_none == 0
    assert mean_std([{"artifacts_cm": 1.5}], keys=("artifacts_cm", "holes_cm"))["holes_cm"].n_none == 1


def test_metrics_markdown_bolds_best_per_column_and_formats_values():
    rows = {
        "ramen": {"artifacts_cm": (4.4, 3.271), "holes_cm": 7.0, "completion_ratio": 80.0},
        "udon": {"artifacts_cm": (2.0, 0.5), "holes_cm": None, "completion_ratio": 91.234},
        "none": {"artifacts_cm": None, "holes_cm": 9.5, "completion_ratio": 91.2349},
    }
    md = metrics_markdown(rows, protocol="coslam")
    table, caption = md.split("\n\n")
    assert caption.startswith("Scored under the `coslam` protocol: Co-SLAM")
    header = md.splitlines()[0]
    assert "Artifacts (cm) ↓" in header and "Holes (cm) ↓" in header and "Completion ratio (%) ↑" in header
    cells = table_rows(md)
    assert cells["ramen"] == ["4.40 ± 3.27", "**7.00**", "80.00"]  # lowest holes
    assert cells["udon"] == ["**2.00 ± 0.50**", "—", "**91.23**"]  # lowest artifacts, highest completion
    assert cells["none"] == ["—", "9.50", "**91.23**"]  # a tie as printed: both bold
    # every line has the same width, so the table also lines up in a plain text viewer
    assert len({len(line) for line in table.splitlines()}) == 1


def test_metrics_markdown_with_mean_std_rows_reports_missing_runs():
    runs = [
        {"artifacts_cm": a, "holes_cm": h, "completion_ratio": c}
        for a, h, c in ((1.0, 2.0, 50.0), (None, None, 0.0), (3.0, 4.0, 70.0))
    ]
    md = metrics_markdown({"udon": mean_std(runs), "single": {"artifacts_cm": 5.0}}, protocol="fast")
    cells = table_rows(md)
    assert cells["udon"][0] == "**2.00 ± 1.00** (1/3 missing)"
    assert cells["udon"][2] == "40.00 ± 29.44"  # the empty run's 0.0 counts; alone in its column: not bold
    assert cells["single"] == ["5.00", "—", "—"]


def test_metrics_table_without_competition_bolds_nothing_and_escapes_pipes():
    md = metrics_markdown(
        {"agent|0": {"artifacts_cm": 1.0, "holes_cm": 2.0, "completion_ratio": 3.0}},
        name_header="Agent",
        protocol="nice-slam",
    )
    assert "**" not in md and "agent\\|0" in md and md.startswith("| Agent")
    with pytest.raises(ValueError, match="unknown metric 'accuracy'"):
        metrics_markdown({"a": {}}, keys=("accuracy",), protocol="coslam")
    with pytest.raises(ConfigError, match="unknown evaluation protocol 'icp'; use one of: coslam, nice-slam, fast"):
        metrics_markdown({"a": {}}, protocol="icp")


def test_edges_markdown_and_rich_tables():
    edges = [
        {
            "src": 0,
            "dst": 1,
            "policy": "up p=0.05 unlimited 0ms",
            "offered": 40,
            "delivered": 2,
            "dropped": 37,
            "replaced": 1,
            "rejected": 1,
            "bytes": 1_234_567,
            "last_contact_s": 3.25,
        },
        {
            "src": 1,
            "dst": 0,
            "policy": "DOWN",
            "offered": 5,
            "delivered": 0,
            "dropped": 5,
            "rejected": 0,
            "bytes": 0,
            "last_contact_s": None,
        },
    ]
    md = edges_markdown(edges)
    assert md.splitlines()[0].split("|")[1:-1] == [
        f" {h} "
        for h in (
            "src",
            "dst",
            "policy                 ",
            "offered",
            "delivered",
            "dropped",
            "replaced",
            "rejected",
            "  bytes",
            "last contact",
        )
    ]
    cells = table_rows(md)
    assert cells["0"] == ["1", "up p=0.05 unlimited 0ms", "40", "2", "37", "1", "1", "1.23 MB", "3.2 s ago"]
    assert cells["1"][-2:] == ["0 B", "never"]
    assert [format_bytes(n) for n in (999, 12_345, 5.5e7, 2e9)] == ["999 B", "12.3 kB", "55.0 MB", "2.00 GB"]

    console = Console(width=200, record=True, color_system=None)
    console.print(edges_rich_table(edges, title="links"))
    console.print(
        metrics_rich_table({"udon [bold]": {"artifacts_cm": 1.0}, "x": {"artifacts_cm": 2.0}}, protocol="fast")
    )
    text = console.export_text()
    words = " ".join(text.split())  # the caption wraps at the table's width
    assert "Scored under the `fast` protocol" in words and "not with published numbers" in words
    assert "links" in text and "1.23 MB" in text and "never" in text
    assert "udon [bold]" in text  # names are text, never rich markup


# -- plots ----------------------------------------------------------------------------------------------------
def test_auto_scale_picks_linear_log_or_symlog():
    assert auto_scale([]) == ("linear", {})
    assert auto_scale([0.0, 0.0]) == ("linear", {})
    assert auto_scale([1.0, 0.5, 0.1]) == ("linear", {})
    assert auto_scale(np.logspace(0, -6, 50))[0] == "log"
    name, kwargs = auto_scale(np.concatenate([-np.logspace(-3, 3, 50), [np.inf, np.nan]]))
    assert name == "symlog" and 0 < kwargs["linthresh"] < 1e-2


def test_plot_losses_writes_pngs_including_symlog_and_empty(tmp_path):
    it = np.arange(200)
    series = {
        "udon": {
            "reconstruction": list(np.exp(-it / 40) + 0.01),
            "dual": list(-1e-3 * np.exp(it / 20)),
            "l2": list(np.exp(-it / 15)),
        },
        "none": {"reconstruction": list(np.exp(-it / 30) + 0.02)},  # no consensus terms
    }
    for log_y in ("auto", "linear", "symlog"):
        path = plot_losses(series, tmp_path / f"losses_{log_y}.png", title="Fig. 6", log_y=log_y)
        assert_png(path)
    assert_png(plot_losses({}, tmp_path / "empty.png"))
    assert_png(plot_losses({"a": {"dual": []}}, tmp_path / "empty_component.png"))
    with pytest.raises(ValueError, match="unknown loss component"):
        plot_losses({"udon": {"recon": [1.0]}}, tmp_path / "bad.png")
    with pytest.raises(ValueError, match="log_y"):
        plot_losses(series, tmp_path / "bad.png", log_y="loglog")
    assert not list(tmp_path.glob(".*"))  # no temporary files left behind


def test_bar_charts_write_pngs(tmp_path):
    rng = np.random.default_rng(0)
    values = {(g, m): (float(rng.random() * 5), float(rng.random())) for g in GROUPS for m in METHODS}
    values[("1%", "macim")] = None
    values[("5%", "none")] = 2.5
    del values[("5%", "udon")]
    assert_png(bar_chart(GROUPS, METHODS, values, "Artifacts (cm) ↓", tmp_path / "bar.png", title="Fig. 3"))

    runs = {
        (g, m): mean_std(
            [
                {
                    "artifacts_cm": float(rng.random()),
                    "holes_cm": None if m == "none" else 1.0,
                    "completion_ratio": float(rng.random() * 100),
                }
                for _ in range(3)
            ]
        )
        for g in ("4 agents", "6 agents", "8 agents")
        for m in METHODS
    }
    path = bar_charts_all_metrics(["4 agents", "6 agents", "8 agents"], METHODS, runs, tmp_path / "all.png")
    assert_png(path, min_size=(1200, 400))  # three panels side by side


def test_plot_consensus_distance_with_events(tmp_path):
    t = np.linspace(0.0, 60.0, 121)
    values = {"udon": np.exp(-t / 10) + (t > 30), "ramen": np.exp(-t / 20)}
    events = [(20.0, "kill agent 1"), (30.0, "restart"), (40.0, "partition"), (50.0, "heal")]
    assert_png(plot_consensus_distance(t, values, tmp_path / "cd.png", events=events))
    assert_png(plot_consensus_distance([], {}, tmp_path / "cd_empty.png", events=events))
    with pytest.raises(ValueError, match="one value per time"):
        plot_consensus_distance(t, {"udon": [1.0, 2.0]}, tmp_path / "bad.png")


# -- report ---------------------------------------------------------------------------------------------------
def colored(mesh: trimesh.Trimesh, rgb: tuple[int, int, int]) -> trimesh.Trimesh:
    mesh.visual.vertex_colors = np.tile(np.array([*rgb, 255], dtype=np.uint8), (len(mesh.vertices), 1))
    return mesh


def image_links(markdown: str) -> list[str]:
    return re.findall(r"!\[[^\]]*\]\(([^)]+)\)", markdown)


def test_write_report_sections_and_relative_images(tmp_path):
    out = tmp_path / "run"
    extra = plot_consensus_distance([0.0, 1.0], {"udon": [1.0, 0.5]}, tmp_path / "elsewhere" / "cd.png")
    meshes = {
        "agent 0": colored(trimesh.creation.box(extents=(1.0, 1.0, 0.5)), (200, 30, 30)),
        "agent 1": colored(trimesh.creation.icosphere(subdivisions=2, radius=0.4), (30, 200, 30)),
        "empty": trimesh.Trimesh(),
        "fused": colored(trimesh.creation.icosphere(subdivisions=2, radius=0.6), (30, 30, 200)),
    }
    kwargs = dict(
        title="Team run",
        metrics={
            "agent 0": {"artifacts_cm": 2.0, "holes_cm": 3.0, "completion_ratio": 70.0},
            "fused": {"artifacts_cm": 1.0, "holes_cm": None, "completion_ratio": 90.0},
        },
        protocol="coslam",
        edges=[
            {
                "src": 0,
                "dst": 1,
                "policy": "up p=1 unlimited 0ms",
                "offered": 3,
                "delivered": 3,
                "dropped": 0,
                "rejected": 0,
                "bytes": 2048,
                "last_contact_s": 0.5,
            }
        ],
        losses={"agent 0": {"reconstruction": [1.0, 0.5, 0.2], "dual": [0.0, -1.0, -100.0], "l2": [1.0, 0.1, 0.01]}},
        meshes=meshes,
        trajectories=[np.array([[-0.5, -0.5, 0.0], [0.5, 0.5, 0.0]])],
        notes=["seed 0", "two lines\nof text"],
        extra_images={"Consensus distance": extra},
    )
    report = write_report(out, **kwargs)
    assert report == out / "report.md"
    text = report.read_text(encoding="utf-8")
    lines = text.splitlines()
    assert lines[0] == "# Team run" and lines[2].startswith("Generated: ")
    for section in (
        "## Reconstruction metrics",
        "## Communication",
        "## Loss curves",
        "## Meshes",
        "### Fused map",
        "## Figures",
        "### Consensus distance",
        "## Notes",
    ):
        assert section in lines, section
    assert re.search(r"^\| fused +\| +\*\*1\.00\*\* \| +— \| +\*\*90\.00\*\* \|$", text, re.M)
    assert "2.05 kB" in text
    assert "Scored under the `coslam` protocol" in text
    assert "- two lines\n  of text" in text

    links = image_links(text)
    assert len(links) == 4
    for link in links:
        assert not Path(link).is_absolute() and ".." not in link
        assert_png(out / unquote(link))
    with Image.open(out / "figures" / "meshes_top.png") as img:
        assert img.size == (1600, 400)  # one 400 px column per mesh

    # The folder can be moved; a rewrite changes nothing but the timestamp and leaves no temporary files.
    moved = tmp_path / "moved"
    out.rename(moved)
    assert all((moved / unquote(link)).is_file() for link in links)
    again = write_report(moved, **kwargs).read_text(encoding="utf-8").splitlines()
    assert again[:2] == lines[:2] and again[3:] == lines[3:]
    assert not [p for p in moved.rglob(".*")]


def test_write_report_minimal_and_bad_extra_image(tmp_path):
    text = write_report(
        tmp_path, title="Empty", metrics={}, protocol="fast", edges=[], losses=None, meshes=None
    ).read_text()
    assert "No metrics." in text and "No edges." in text
    assert "## Loss curves" not in text and "## Meshes" not in text and image_links(text) == []
    assert not (tmp_path / "figures").exists()
    with pytest.raises(DataError, match="not a file"):
        write_report(
            tmp_path,
            title="x",
            metrics={},
            protocol="fast",
            edges=None,
            losses=None,
            meshes=None,
            extra_images={"missing": tmp_path / "nope.png"},
        )
