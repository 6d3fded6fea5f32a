"""``udon data``: look at a dataset before mapping it (frame count, depth, bounds, the agents' split, a preview)."""

from __future__ import annotations

import contextlib
import warnings
from pathlib import Path

import numpy as np
import typer
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from udon_common.conf import parse_dataclass
from udon_mesh.cli.common import CONFIG_OPTION, default_config_path, user_errors
from udon_mesh.data.bounds import sample_indices, up_axis
from udon_mesh.data.frame import RGBDDataset
from udon_mesh.data.images import DataWarning
from udon_mesh.data.registry import KINDS, open_dataset
from udon_mesh.data.replica_writer import write_replica_layout
from udon_mesh.data.splits import SplitConfig, all_agent_frames, parse_ranges
from udon_mesh.errors import UdonError

N_STATS_FRAMES = 8  # frames read for the depth statistics of `info`
AXES = "xyz"

app = typer.Typer(
    help="Inspect datasets (frames, depth, bounds, the agents' split, a preview image) and export them.",
    no_args_is_help=True,
)

DATASET_ARG = typer.Argument(..., help="A [datasets.NAME] of agents.toml, 'synthetic-room', or a dataset folder.")
KIND_OPTION = typer.Option(None, "--kind", help=f"Layout of a dataset folder ({', '.join(KINDS)}); default: detected.")
DOWNSCALE_OPTION = typer.Option(None, "--downscale", help="Shrink images and intrinsics by this factor (e.g. 4).")
AGENTS_OPTION = typer.Option(3, "--agents", "-n", help="Number of agents sharing the trajectory (UDON: 3).")
RANGES_OPTION = typer.Option(
    None, "--ranges", help="Explicit [start, end) frames per agent, e.g. 0:300,300:600 (default: equal chunks)."
)
STRIDE_OPTION = typer.Option(1, "--stride", help="Each agent keeps every STRIDE-th frame of its share.")


@app.command()
@user_errors
def info(
    dataset: str = DATASET_ARG,
    config: Path | None = CONFIG_OPTION,
    kind: str | None = KIND_OPTION,
    downscale: float | None = DOWNSCALE_OPTION,
    agents: int = AGENTS_OPTION,
    ranges: str | None = RANGES_OPTION,
    stride: int = STRIDE_OPTION,
) -> None:
    """Print frame count, resolution, depth range, scene bounds and each agent's frames."""
    with _data_warnings():
        ds = open_dataset(dataset, config_path=default_config_path(config), kind=kind, downscale=downscale)
        split = _split_config(ranges, stride)
        frames = all_agent_frames(len(ds), agents, split)
        print_info(ds, frames, split, Console())


@app.command()
@user_errors
def preview(
    dataset: str = DATASET_ARG,
    out: Path = typer.Option(Path("preview.png"), "--out", "-o", help="PNG file to write."),
    config: Path | None = CONFIG_OPTION,
    kind: str | None = KIND_OPTION,
    downscale: float | None = DOWNSCALE_OPTION,
    agents: int = AGENTS_OPTION,
    ranges: str | None = RANGES_OPTION,
    stride: int = STRIDE_OPTION,
    n_frames: int = typer.Option(4, "--frames", help="How many RGB / depth frames to show."),
) -> None:
    """Write a contact sheet: a few RGB and depth frames, and the agents' trajectories seen from above."""
    if not out.parent.is_dir():
        raise UdonError(f"cannot write {out}: folder {out.parent} does not exist")
    if n_frames < 1:
        raise UdonError(f"--frames must be at least 1, got {n_frames}")
    with _data_warnings():
        ds = open_dataset(dataset, config_path=default_config_path(config), kind=kind, downscale=downscale)
        split = _split_config(ranges, stride)
        frames = all_agent_frames(len(ds), agents, split)
        write_preview(ds, frames, out, n_frames)
    typer.echo(f"wrote {out}")


@app.command()
@user_errors
def export(
    dataset: str = DATASET_ARG,
    out: Path = typer.Option(..., "--out", "-o", help="Folder to write (created; must be empty if it exists)."),
    layout: str = typer.Option("replica", "--layout", help="Layout to write: replica (NICE-SLAM / Co-SLAM)."),
    config: Path | None = CONFIG_OPTION,
    kind: str | None = KIND_OPTION,
    downscale: float | None = DOWNSCALE_OPTION,
) -> None:
    """Write a dataset in another system's layout: RGB, depth, poses, intrinsics and the GT mesh.

    `udon data export synthetic-room --out runs/room-replica` gives the built-in scene as a Replica folder that
    Co-SLAM, NICE-SLAM or MACIM read, and that every udon command takes as a dataset path
    (results/frameNNNNNN.jpg, results/depthNNNNNN.png at 6553.5 units per metre, traj.txt, cam_params.json,
    mesh.ply)."""
    if layout != "replica":
        raise UdonError(f"--layout {layout!r}: the layouts written are: replica")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UdonError(f"{out} exists and is not an empty folder; choose a new --out")
    with _data_warnings():
        ds = open_dataset(dataset, config_path=default_config_path(config), kind=kind, downscale=downscale)
        with Progress(console=Console(stderr=True), transient=True) as bar:
            task = bar.add_task(f"writing {len(ds)} frames", total=len(ds))
            write_replica_layout(ds, out, progress=lambda done, total: bar.update(task, completed=done))
    typer.echo(f"wrote {len(ds)} frames of {ds.name} in the {layout} layout to {out}")


def print_info(ds: RGBDDataset, agent_frames: list[list[int]], split: SplitConfig, console: Console) -> None:
    """The `info` tables of ``ds`` split into ``agent_frames`` (one index list per agent)."""
    intr = ds.intrinsics
    poses = ds.poses()  # [n, 4, 4]
    depth = np.concatenate([ds[i].depth.ravel() for i in sample_indices(len(ds), N_STATS_FRAMES)])
    valid = depth[depth > 0]
    b = ds.bounds
    table = Table(title=f"dataset {ds.name} ({type(ds).__name__})", show_header=False, title_justify="left")
    table.add_column(style="bold")
    table.add_column()
    table.add_row("frames", str(len(ds)))
    table.add_row(
        "resolution",
        f"{intr.width} x {intr.height} px, fx {intr.fx:.2f} fy {intr.fy:.2f} cx {intr.cx:.2f} cy {intr.cy:.2f}",
    )
    n_stats = min(len(ds), N_STATS_FRAMES)
    if valid.size:
        p1, p50, p99 = np.percentile(valid, [1, 50, 99])
        table.add_row(
            "depth",
            f"{valid.min():.2f} .. {valid.max():.2f} m (1% {p1:.2f}, median {p50:.2f}, "
            f"99% {p99:.2f}); {100 * valid.size / depth.size:.0f}% of pixels valid "
            f"in {n_stats} sampled frames",
        )
    else:
        table.add_row("depth", f"no valid depth in {n_stats} sampled frames")
    table.add_row("bounds", f"lo {_vec(b.lo)}  hi {_vec(b.hi)}  extent {_vec(b.extent)} m")
    table.add_row(
        "trajectory",
        f"{_path_length(poses):.2f} m, camera centres in "
        f"{_vec(poses[:, :3, 3].min(0))} .. {_vec(poses[:, :3, 3].max(0))}",
    )
    console.print(table)
    how = "equal chunks" if split.mode == "chunks" else "explicit ranges"
    agents = Table(title=f"split: {len(agent_frames)} agents, {how}, stride {split.stride}", title_justify="left")
    for col in ("agent", "frames", "first", "last", "path length"):
        agents.add_column(col, justify="right")
    for a, idx in enumerate(agent_frames):
        agents.add_row(str(a), str(len(idx)), str(idx[0]), str(idx[-1]), f"{_path_length(poses[idx]):.2f} m")
    console.print(agents)


def write_preview(ds: RGBDDataset, agent_frames: list[list[int]], out: Path, n_frames: int) -> None:
    """Contact sheet of ``n_frames`` RGB + depth frames (spread over the trajectory) and the top view."""
    shown = sample_indices(len(ds), n_frames)
    owner = {i: a for a, idx in enumerate(agent_frames) for i in idx}
    frames = [ds[i] for i in shown]
    depth_max = max(float(np.percentile(f.depth[f.depth > 0], 99)) if (f.depth > 0).any() else 1.0 for f in frames)
    cols = len(frames) + 2  # the top view takes two columns
    fig = Figure(figsize=(2.6 * cols, 4.6), layout="constrained")
    grid = fig.add_gridspec(2, cols)
    colours = [f"C{a % 10}" for a in range(len(agent_frames))]
    for c, f in enumerate(frames):
        tag = f"agent {owner[f.index]}" if f.index in owner else "no agent"
        ax = fig.add_subplot(grid[0, c])
        ax.imshow(f.rgb)
        ax.set_title(f"frame {f.index} ({tag})", fontsize=9, color=colours[owner[f.index]] if f.index in owner else "k")
        ax.axis("off")
        ax = fig.add_subplot(grid[1, c])
        masked = np.ma.masked_where(f.depth <= 0, f.depth)
        im = ax.imshow(masked, cmap="turbo", vmin=0.0, vmax=depth_max)
        ax.set_facecolor("black")
        ax.set_xticks([])
        ax.set_yticks([])
    fig.colorbar(im, ax=[fig.axes[2 * c + 1] for c in range(len(frames))], label="depth [m] (black: none)", shrink=0.8)
    ax = fig.add_subplot(grid[:, len(frames) :])
    poses = ds.poses()  # [n, 4, 4]
    (a0, a1), up = _top_view_axes(poses)
    b = ds.bounds
    ax.add_patch(
        Rectangle((b.lo[a0], b.lo[a1]), b.extent[a0], b.extent[a1], fill=False, ls="--", ec="0.5", label="bounds")
    )
    for a, idx in enumerate(agent_frames):
        xy = poses[idx][:, [a0, a1], 3]  # [m, 2]
        ax.plot(xy[:, 0], xy[:, 1], color=colours[a], lw=1.5, label=f"agent {a} ({len(idx)} frames)")
        ax.plot(xy[0, 0], xy[0, 1], "o", color=colours[a], ms=5)
    for f in frames:
        ax.annotate(str(f.index), f.c2w[[a0, a1], 3], fontsize=8, ha="center", va="bottom")
    ax.set_aspect("equal")
    ax.set_xlabel(f"{AXES[a0]} [m]")
    ax.set_ylabel(f"{AXES[a1]} [m]")
    ax.set_title(f"{ds.name}: trajectories from above ({up} up; o = start)", fontsize=9)
    ax.legend(fontsize=7, loc="best")
    try:
        fig.savefig(out, dpi=100)
    except OSError as err:
        raise UdonError(f"cannot write {out} ({err})") from None


def _top_view_axes(poses: np.ndarray) -> tuple[tuple[int, int], str]:
    """World axes (a, b) of an unmirrored view from above, and the up axis's name ("+z").

    Up is the world axis closest to the cameras' mean up direction (-y of OpenCV camera axes).
    """
    u, sign = up_axis(poses)
    a, b = (u + 1) % 3, (u + 2) % 3  # right-handed: (a, b, u) is a cyclic permutation of (x, y, z)
    return ((a, b) if sign > 0 else (b, a)), f"{'+' if sign > 0 else '-'}{AXES[u]}"


def _split_config(ranges: str | None, stride: int) -> SplitConfig:
    data = {"mode": "ranges", "ranges": parse_ranges(ranges)} if ranges else {}
    return parse_dataclass(SplitConfig, {**data, "stride": stride}, where="--ranges/--stride")


def _path_length(poses: np.ndarray) -> float:
    """Length in metres of the polyline through the camera centres of ``poses`` [n, 4, 4]."""
    return float(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum())


def _vec(v) -> str:
    return "[" + ", ".join(f"{x:.2f}" for x in v) + "]"


@contextlib.contextmanager
def _data_warnings():
    """Show :class:`DataWarning` as one "warning: ..." line on stderr (no source line)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", DataWarning)
        try:
            yield
        finally:
            for w in caught:
                if issubclass(w.category, DataWarning):
                    typer.secho(f"warning: {w.message}", fg=typer.colors.YELLOW, err=True)
                else:
                    warnings.showwarning(w.message, w.category, w.filename, w.lineno)
