"""A run's report as one folder: ``report.md`` plus PNGs under ``figures/``, linked relatively so the folder
can be moved or pushed to GitHub as is.

Sections, each left out when its input is None: metrics (the paper's Table I layout), per-edge
communication, loss curves (Fig. 6 layout), mesh pictures (a top view per mesh on shared axes; the "fused"
mesh, when there is one, larger in top and perspective view), extra figures, notes. The text is the same for
the same inputs except the "Generated" line. Every file is replaced atomically, so a collector can refresh the
report while someone reads it.
"""

from __future__ import annotations

import datetime as dt
import re
import shutil
import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np
import trimesh

from udon_mesh.errors import DataError
from udon_mesh.evaluation.pictures import render_mesh_grid, render_mesh_picture
from udon_mesh.evaluation.plots import atomic_output, plot_losses
from udon_mesh.evaluation.tables import edges_markdown, metrics_markdown

REPORT_NAME = "report.md"
FIGURES_DIR = "figures"
FUSED = "fused"  # the mesh name drawn larger
METRICS_LEGEND = (
    "Artifacts: mean distance from the reconstruction to the ground truth; Holes: mean distance from the "
    "ground truth to the reconstruction; Completion ratio: share of the ground truth within 5 cm of the "
    "reconstruction. Best value per column in bold; — = no value (empty mesh)."
)


def _link(out_dir: Path, path: Path) -> str:
    """Relative, URL-quoted link from report.md to ``path`` (inside ``out_dir``)."""
    return quote(path.resolve().relative_to(out_dir.resolve()).as_posix())


def _image(out_dir: Path, caption: str, path: Path) -> str:
    alt = caption.replace("[", "\\[").replace("]", "\\]")
    return f"![{alt}]({_link(out_dir, path)})"


def _file_name(index: int, caption: str, suffix: str) -> str:
    """A safe, unique file name for the ``index``-th extra figure: ``extra_<index>_<caption><suffix>``."""
    stem = re.sub(r"[^A-Za-z0-9_-]+", "_", caption).strip("_") or "figure"
    return f"extra_{index:02d}_{stem}{suffix}"


def _copy_in(out_dir: Path, index: int, caption: str, source: Path) -> Path:
    """``source`` itself when it lies inside ``out_dir``, else an atomic copy under ``figures/``."""
    source = Path(source)
    if not source.is_file():
        raise DataError(f"extra image {caption!r}: {source} is not a file; pass the path of an existing picture")
    try:
        source.resolve().relative_to(out_dir.resolve())
        return source
    except ValueError:
        pass
    target = out_dir / FIGURES_DIR / _file_name(index, caption, source.suffix)
    with atomic_output(target) as tmp:
        shutil.copyfile(source, tmp)
    return target


def _mesh_section(
    out_dir: Path, meshes: Mapping[str, trimesh.Trimesh], trajectories: Sequence[np.ndarray] | None
) -> list[str]:
    figures = out_dir / FIGURES_DIR
    lines = ["## Meshes", ""]
    with atomic_output(figures / "meshes_top.png") as tmp:
        render_mesh_grid(dict(meshes), tmp, views=("top",), trajectories=trajectories)
    lines += [
        f"Top view of every map ({', '.join(map(str, meshes))}), same axes; ceilings cut away.",
        "",
        _image(out_dir, "Meshes, top view", figures / "meshes_top.png"),
        "",
    ]
    if FUSED in meshes:
        with atomic_output(figures / "fused.png") as tmp:
            render_mesh_picture(meshes[FUSED], tmp, title="Fused map", trajectories=trajectories)
        lines += ["### Fused map", "", _image(out_dir, "Fused map", figures / "fused.png"), ""]
    return lines


def _notes(notes: Sequence[str]) -> list[str]:
    lines = ["## Notes", ""]
    for note in notes:
        first, *rest = str(note).splitlines() or [""]
        lines.append(f"- {first}")
        lines += [f"  {r}" for r in rest]
    return lines + [""]


def write_report(
    out_dir: str | Path,
    *,
    title: str,
    metrics: Mapping[str, Mapping[str, Any]],
    protocol: str,
    edges: Sequence[Mapping[str, Any]] | None,
    losses: Mapping[str, Mapping[str, Sequence[float]]] | None,
    meshes: Mapping[str, trimesh.Trimesh] | None,
    trajectories: Sequence[np.ndarray] | None = None,
    notes: Sequence[str] | None = None,
    extra_images: Mapping[str, str | Path] | None = None,
) -> Path:
    """Write ``out_dir/report.md`` (figures under ``out_dir/figures/``) and return its path.

    ``metrics[name]``: metric values as in ``tables.metrics_markdown`` (floats, None, (mean, std), MeanStd);
    ``protocol``: the evaluation protocol that scored them (named under the table).
    ``edges``: edge dicts as in ``tables.edges_markdown``. ``losses``: as in ``plots.plot_losses``.
    ``meshes[name]``: a mesh per agent (and "fused"); empty meshes draw as "empty mesh".
    ``trajectories``: [n, 3] world positions per agent, drawn on the top views.
    ``extra_images[caption]``: PNGs made elsewhere; copied under ``figures/`` unless already in ``out_dir``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    figures = out_dir / FIGURES_DIR
    stamp = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
    lines = [f"# {title}", "", f"Generated: {stamp}", ""]

    lines += ["## Reconstruction metrics", ""]
    legend = textwrap.fill(METRICS_LEGEND, width=110)  # one paragraph on GitHub, readable in a text viewer
    lines += [metrics_markdown(metrics, protocol=protocol), "", legend, ""] if metrics else ["No metrics.", ""]
    if edges is not None:
        lines += ["## Communication", ""]
        lines += [edges_markdown(edges), ""] if edges else ["No edges.", ""]
    if losses is not None:
        plot_losses(losses, figures / "losses.png", title=title)
        lines += ["## Loss curves", "", _image(out_dir, "Loss curves", figures / "losses.png"), ""]
    if meshes:
        lines += _mesh_section(out_dir, meshes, trajectories)
    if extra_images:
        lines += ["## Figures", ""]
        for index, (caption, source) in enumerate(extra_images.items()):
            path = _copy_in(out_dir, index, str(caption), Path(source))
            lines += [f"### {caption}", "", _image(out_dir, str(caption), path), ""]
    if notes:
        lines += _notes(notes)

    report = out_dir / REPORT_NAME
    with atomic_output(report) as tmp:
        tmp.write_text("\n".join(lines).rstrip("\n") + "\n", encoding="utf-8")
    return report
