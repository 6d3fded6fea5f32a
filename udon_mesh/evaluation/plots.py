"""Plots of plain data written to PNG (matplotlib Agg, no pyplot state): loss curves (paper Fig. 6), grouped
bar charts with error bars (paper Figs. 3 and 4) and a scalar over time with event markers (survival runs).

Each function returns the path it wrote. Files are written atomically (temporary file + rename in the same
folder), so a reader refreshing a report never sees half a PNG. The paper's methods keep one colour in every
figure.

Y scales: ``log_y="auto"`` looks at the finite non-zero magnitudes of a panel; when they span more than
``LOG_RANGE`` (ratio of the largest to the 5th percentile) it uses a log scale, or a symlog scale when some
values are <= 0 (UDON's dual term is negative and can grow by orders of magnitude), else a linear one.
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from udon_mesh.evaluation.tables import METRIC_KEYS, MeanStd, column

DPI = 100
LOG_RANGE = 1e3  # three decades between the 5th percentile and the largest magnitude switch to a log scale
SCALES = ("auto", "linear", "log", "symlog")
LOSS_PANELS = (  # (component key, panel title), top to bottom as in the paper's Fig. 6
    ("reconstruction", "Reconstruction loss"),
    ("dual", "Dual variable loss"),
    ("l2", "L2 consensus loss"),
)
METHOD_COLORS = {  # the methods of the paper's figures keep one colour everywhere
    "none": "#7f7f7f",
    "cadmm": "#1f77b4",
    "macim": "#ff7f0e",
    "ramen": "#2ca02c",
    "udon": "#d62728",
    "centralized": "#9467bd",
}
OTHER_COLORS = ("#8c564b", "#e377c2", "#17becf", "#bcbd22", "#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd")


@contextmanager
def atomic_output(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path next to ``path`` (same suffix); on success it replaces ``path`` in one rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=path.suffix)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; a report is for reading by others
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_figure(fig: Figure, path: str | Path) -> Path:
    """Write ``fig`` as a PNG at ``path`` atomically."""
    FigureCanvasAgg(fig)
    with atomic_output(path) as tmp:
        fig.savefig(tmp, dpi=DPI, format="png")
    return Path(path)


def colors_for(names: Sequence[str]) -> dict[str, str]:
    """A colour per name: the paper's methods by name, everything else in order from a fixed palette."""
    others = iter(OTHER_COLORS * (len(names) // len(OTHER_COLORS) + 1))
    return {n: METHOD_COLORS.get(str(n).lower()) or next(others) for n in names}


def auto_scale(values: Any) -> tuple[str, dict[str, float]]:
    """(scale name, keyword arguments of ``Axes.set_yscale``) for ``values``, see the module docstring."""
    v = np.asarray(values, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    mag = np.abs(v[v != 0])
    if len(mag) == 0:
        return "linear", {}
    low = float(np.percentile(mag, 5))
    if mag.max() / low <= LOG_RANGE:
        return "linear", {}
    if (v > 0).all():
        return "log", {}
    return "symlog", {"linthresh": low}


def _set_scale(ax: Axes, values: Any, log_y: str) -> None:
    if log_y not in SCALES:
        raise ValueError(f"log_y must be one of {', '.join(SCALES)}, got {log_y!r}")
    name, kwargs = auto_scale(values) if log_y == "auto" else (log_y, {})
    ax.set_yscale(name, **kwargs)


def _no_data(ax: Axes) -> None:
    ax.text(0.5, 0.5, "no data", transform=ax.transAxes, ha="center", va="center", color="0.5")


def _finite(values: Sequence[float]) -> np.ndarray:
    """[n] float array with +-inf turned into NaN (a gap in the line, not a broken autoscale)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    return np.where(np.isfinite(v), v, np.nan)


def plot_losses(
    series: Mapping[str, Mapping[str, Sequence[float]]],
    path: str | Path,
    title: str | None = None,
    log_y: str = "auto",
) -> Path:
    """Three stacked panels (reconstruction, dual, l2) with one line per method or agent over iterations.

    ``series[name][component]``: values per iteration (x = index); a name may lack components (the "none"
    baseline has no dual or l2 terms). ``log_y``: "auto", "linear", "log" or "symlog", for every panel.
    """
    known = {key for key, _ in LOSS_PANELS}
    for name, components in series.items():
        unknown = set(components) - known
        if unknown:
            raise ValueError(
                f"unknown loss component(s) {sorted(unknown)} for {name!r}; use {', '.join(sorted(known))}"
            )
    colors = colors_for(list(series))
    fig = Figure(figsize=(8, 9), dpi=DPI)
    axes = fig.subplots(len(LOSS_PANELS), 1, sharex=True)
    for ax, (key, panel_title) in zip(axes, LOSS_PANELS):
        lines = {n: _finite(c[key]) for n, c in series.items() if key in c and len(c[key])}
        for name, y in lines.items():
            ax.plot(np.arange(len(y)), y, color=colors[name], linewidth=1.2, label=str(name))
        if lines:
            _set_scale(ax, np.concatenate(list(lines.values())), log_y)
            ax.legend(loc="upper right", fontsize=8)
        else:
            _no_data(ax)
        ax.set_title(panel_title)
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("Iteration")
    axes[-1].xaxis.set_major_locator(MaxNLocator(integer=True))
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path)


def _mean_err(value: Any) -> tuple[float | None, float | None]:
    """(mean, std) of a bar value: float, (mean, std), MeanStd or None."""
    if isinstance(value, MeanStd):
        return value.mean, value.std
    if isinstance(value, (tuple, list)):
        return value[0], value[1]
    return (None if value is None else float(value)), None


def _draw_bars(
    ax: Axes,
    groups: Sequence[str],
    methods: Sequence[str],
    values: Mapping[tuple[str, str], Any],
    metric_label: str,
    colors: Mapping[str, str],
) -> None:
    """Grouped bars on ``ax``: one cluster per group, one bar per method; missing values read "n/a"."""
    width = 0.8 / max(len(methods), 1)
    x = np.arange(len(groups), dtype=np.float64)
    for k, method in enumerate(methods):
        xs = x - 0.4 + width * (k + 0.5)
        means, errs = zip(*(_mean_err(values.get((g, method))) for g in groups)) if groups else ((), ())
        heights = [np.nan if m is None or not math.isfinite(m) else m for m in means]
        yerr = [0.0 if e is None or not math.isfinite(e) else e for e in errs]
        ax.bar(
            xs,
            heights,
            width,
            yerr=yerr,
            capsize=3,
            color=colors[method],
            label=str(method),
            error_kw={"elinewidth": 1.0},
        )
        for xi, h in zip(xs, heights):
            if np.isnan(h):
                ax.text(xi, 0, "n/a", rotation=90, ha="center", va="bottom", fontsize=7, color="0.4")
    ax.set_xticks(x, [str(g) for g in groups])
    ax.set_ylabel(metric_label)
    ax.grid(True, axis="y", alpha=0.3)
    ax.set_axisbelow(True)
    if not groups or not methods:
        _no_data(ax)


def bar_chart(
    groups: Sequence[str],
    methods: Sequence[str],
    values: Mapping[tuple[str, str], Any],
    metric_label: str,
    path: str | Path,
    title: str | None = None,
) -> Path:
    """Grouped bars with error bars, e.g. groups = success rates ("20%", ..., "1%") or team sizes.

    ``values[(group, method)]``: a float, (mean, std), :class:`MeanStd` or None (drawn as "n/a"; a missing
    pair is the same).
    """
    fig = Figure(figsize=(max(6.0, 1.2 * len(groups) * max(len(methods), 1) / 3), 4.5), dpi=DPI)
    ax = fig.add_subplot(1, 1, 1)
    _draw_bars(ax, groups, methods, values, metric_label, colors_for(list(methods)))
    if methods:
        ax.legend(fontsize=8, ncols=min(len(methods), 6), loc="upper center", bbox_to_anchor=(0.5, -0.1))
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return save_figure(fig, path)


def bar_charts_all_metrics(
    groups: Sequence[str],
    methods: Sequence[str],
    values: Mapping[tuple[str, str], Mapping[str, Any]],
    path: str | Path,
    title: str | None = None,
    keys: Sequence[str] = METRIC_KEYS,
) -> Path:
    """One figure, one :func:`bar_chart` panel per metric (Artifacts, Holes, Completion ratio), one legend.

    ``values[(group, method)][key]``: as in :func:`bar_chart`, e.g. the output of ``tables.mean_std``.
    """
    colors = colors_for(list(methods))
    fig = Figure(figsize=(5.0 * len(keys), 4.8), dpi=DPI)
    axes = fig.subplots(1, len(keys), squeeze=False)[0]
    for ax, key in zip(axes, keys):
        per_key = {gm: v.get(key) for gm, v in values.items() if v is not None}
        _draw_bars(ax, groups, methods, per_key, column(key).header, colors)
    if methods:
        handles, labels = axes[0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="lower center", ncols=min(len(methods), 6), fontsize=9)
    if title:
        fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.08 if methods else 0, 1, 1))
    return save_figure(fig, path)


def plot_consensus_distance(
    times: Sequence[float],
    values_by_label: Mapping[str, Sequence[float]],
    path: str | Path,
    events: Sequence[tuple[float, str]] | None = None,
    ylabel: str = "consensus distance",
    title: str | None = None,
    log_y: str = "auto",
) -> Path:
    """A scalar over time, one line per label, with vertical event markers ``(time, "kill agent 1")``.

    Every ``values_by_label[label]`` has one value per entry of ``times`` (seconds).
    """
    t = np.asarray(times, dtype=np.float64).ravel()  # [n]
    for label, values in values_by_label.items():
        if len(values) != len(t):
            raise ValueError(f"{label!r} has {len(values)} values for {len(t)} times; give one value per time")
    colors = colors_for(list(values_by_label))
    fig = Figure(figsize=(9, 4.5), dpi=DPI)
    ax = fig.add_subplot(1, 1, 1)
    lines = {label: _finite(v) for label, v in values_by_label.items() if len(v)}
    for label, y in lines.items():
        ax.plot(t, y, color=colors[label], linewidth=1.2, label=str(label))
    if lines:
        _set_scale(ax, np.concatenate(list(lines.values())), log_y)
        ax.legend(loc="upper right", fontsize=8)
    else:
        _no_data(ax)
    for when, text in events or ():
        ax.axvline(when, color="0.3", linestyle="--", linewidth=0.9)
        # x in data units, y in axes units: the label sits at the top of the marker whatever the y scale
        ax.text(
            when,
            0.98,
            f" {text}",
            transform=ax.get_xaxis_transform(),
            rotation=90,
            ha="left",
            va="top",
            fontsize=8,
            color="0.2",
        )
    ax.set_xlabel("time (s)")
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_rate_quality(
    series: Mapping[str, Sequence[tuple[float, float]]],
    references: Mapping[str, float],
    path: str | Path,
    ylabel: str = "completion ratio (%)",
    title: str | None = None,
) -> Path:
    """Quality against bytes per delivered message (log x): ``series[label]`` = [(bytes, value), ...], one line
    each; ``references[label]`` = a value drawn as a dashed horizontal line (e.g. no communication)."""
    colors = colors_for(list(series) + list(references))
    fig = Figure(figsize=(8, 4.5), dpi=DPI)
    ax = fig.add_subplot(1, 1, 1)
    for label, points in series.items():
        pts = sorted((x, y) for x, y in points if x and y is not None and np.isfinite(x) and np.isfinite(y))
        if pts:
            ax.plot([x for x, _ in pts], [y for _, y in pts], marker="o", color=colors[label], label=str(label))
    for label, y in references.items():
        if y is not None and np.isfinite(y):
            ax.axhline(y, color=colors[label], linestyle="--", linewidth=1.0, label=str(label))
    ax.set_xscale("log")
    ax.set_xlabel("bytes per delivered map message")
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3, which="both")
    if series or references:
        ax.legend(loc="lower right", fontsize=8)
    else:
        _no_data(ax)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return save_figure(fig, path)
