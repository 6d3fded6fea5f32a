"""Headless PNG pictures of meshes (matplotlib Agg): a top view and a perspective view, with trajectories.

Faces are drawn with their mean vertex colour (grey without colours), shaded by a fixed light so that shape
reads. Meshes with more than ``max_faces`` faces are simplified for drawing by vertex clustering (vertices
merged per cubic cell, cell size grown until the face count fits), which keeps surfaces closed, unlike dropping
faces at random. Indoor meshes have ceilings
that hide everything from above, so faces whose centre lies above ``ceiling_cut`` of the mesh's height span
are left out (``ceiling_cut=None`` draws all). ``up_axis`` names the world axis that points up (2 = z, as in
Replica and ScanNet meshes).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import trimesh
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PolyCollection
from matplotlib.figure import Figure
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

VIEWS = ("top", "perspective")
MAX_FACES = 30_000  # faces drawn per mesh; matplotlib slows down badly beyond this
LIGHT = np.array([0.3, 0.5, 1.0]) / np.linalg.norm([0.3, 0.5, 1.0])  # light direction, plot axes (z up)
TRAJECTORY_COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf")
DPI = 100


def _plot_axes(up_axis: int) -> list[int]:
    """World axes shown as plot x, y, z (z = up)."""
    if up_axis not in (0, 1, 2):
        raise ValueError(f"up_axis must be 0, 1 or 2, got {up_axis}")
    return [a for a in range(3) if a != up_axis] + [up_axis]


def _cluster(vertices: np.ndarray, faces: np.ndarray, rgb: np.ndarray, cell: float):
    """Vertex clustering: merge the vertices [V, 3] (colours [V, 3]) of each cubic ``cell``; faces [F, 3] that
    collapse or repeat are dropped. Returns (vertices, faces, rgb) of the simplified mesh."""
    key = np.floor((vertices - vertices.min(axis=0)) / cell).astype(np.int64)  # [V, 3]
    _, cluster, count = np.unique(key, axis=0, return_inverse=True, return_counts=True)  # [V], [C]
    cluster = cluster.reshape(-1)
    merged = np.zeros((len(count), 3))
    np.add.at(merged, cluster, vertices)
    merged_rgb = np.zeros((len(count), 3))
    np.add.at(merged_rgb, cluster, rgb)
    f = cluster[faces]  # [F, 3]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    f = np.unique(f, axis=0) if len(f) else f  # two faces on the same three clusters draw once
    return merged / count[:, None], f, merged_rgb / count[:, None]


def _prepare(
    mesh: trimesh.Trimesh, perm: list[int], ceiling_cut: float | None, max_faces: int
) -> tuple[np.ndarray, np.ndarray]:
    """Triangles [F, 3, 3] in plot axes and their shaded RGBA colours [F, 4], after cut and simplification."""
    if len(mesh.faces) == 0:
        return np.zeros((0, 3, 3)), np.zeros((0, 4))
    vertices = np.asarray(mesh.vertices, dtype=np.float64)[:, perm]  # [V, 3] plot axes
    faces = np.asarray(mesh.faces)  # [F, 3]
    if mesh.visual.kind == "vertex":
        rgb = np.asarray(mesh.visual.vertex_colors, dtype=np.float64)[:, :3] / 255.0  # [V, 3]
    else:
        rgb = np.full((len(vertices), 3), 0.75)
    if ceiling_cut is not None:
        height = vertices[faces, 2].mean(axis=1)  # [F]
        lo, hi = vertices[:, 2].min(), vertices[:, 2].max()
        faces = faces[height <= lo + ceiling_cut * (hi - lo)]
    if len(faces) > max_faces:
        area = 0.5 * np.linalg.norm(np.cross(*(vertices[faces[:, k]] - vertices[faces[:, 0]] for k in (1, 2))), axis=1)
        cell = np.sqrt(2.0 * area.sum() / max_faces)  # a triangulated surface of spacing s has ~2 A / s^2 faces
        while True:
            v2, f2, rgb2 = _cluster(vertices, faces, rgb, cell)
            if len(f2) <= max_faces:
                break
            cell *= 1.25
        vertices, faces, rgb = v2, f2, rgb2
    tri = vertices[faces]  # [F, 3, 3]
    rgb = rgb[faces].mean(axis=1)  # [F, 3]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # [F, 3]
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    shade = 0.35 + 0.65 * np.abs(normal @ LIGHT)  # [F] double-sided Lambert
    rgba = np.concatenate([rgb * shade[:, None], np.ones((len(tri), 1))], axis=1)  # [F, 4]
    return tri, np.clip(rgba, 0.0, 1.0)


def _limits(meshes: Sequence[trimesh.Trimesh], perm: list[int], trajectories: Sequence[np.ndarray]) -> np.ndarray:
    """[2, 3] plot-axis box that holds every mesh and trajectory (unit box when there is nothing)."""
    boxes = [np.asarray(m.bounds)[:, perm] for m in meshes if len(m.faces)]
    boxes += [np.stack([t.min(axis=0), t.max(axis=0)])[:, perm] for t in trajectories if len(t)]
    if not boxes:
        return np.array([[-0.5] * 3, [0.5] * 3])
    box = np.stack([np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0)])
    pad = 0.02 * max(float((box[1] - box[0]).max()), 1e-3)
    return box + np.array([[-pad], [pad]])


def _draw_top(ax, tri: np.ndarray, rgba: np.ndarray, box: np.ndarray, trajectories, perm: list[int]) -> None:
    """Orthographic view from above: faces painted from low to high, trajectories on top."""
    order = np.argsort(tri[:, :, 2].mean(axis=1))  # [F] painter's order, highest last
    # edges in the face colour close the anti-aliasing seams between neighbouring faces
    ax.add_collection(PolyCollection(tri[order, :, :2], facecolors=rgba[order], edgecolors=rgba[order], linewidths=0.3))
    for k, traj in enumerate(trajectories):
        xy = np.asarray(traj, dtype=np.float64)[:, perm[:2]]  # [n, 2]
        color = TRAJECTORY_COLORS[k % len(TRAJECTORY_COLORS)]
        ax.plot(xy[:, 0], xy[:, 1], color=color, linewidth=1.5, label=f"agent {k}")
        ax.plot(xy[:1, 0], xy[:1, 1], "o", color=color, markersize=4)
    if len(trajectories):
        ax.legend(loc="upper right", fontsize=7)
    ax.set_xlim(box[0, 0], box[1, 0])
    ax.set_ylim(box[0, 1], box[1, 1])
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def _draw_perspective(ax, tri: np.ndarray, rgba: np.ndarray, box: np.ndarray) -> None:
    """Perspective view from above a corner (matplotlib sorts faces by depth)."""
    ax.add_collection3d(Poly3DCollection(tri, facecolors=rgba, edgecolors=rgba, linewidths=0.3))
    ax.set_xlim(box[0, 0], box[1, 0])
    ax.set_ylim(box[0, 1], box[1, 1])
    ax.set_zlim(box[0, 2], box[1, 2])
    ax.set_box_aspect(tuple(np.maximum(box[1] - box[0], 1e-3)), zoom=1.2)
    ax.set_proj_type("persp", focal_length=0.6)
    ax.view_init(elev=45, azim=-60)
    ax.set_axis_off()


def _draw(fig: Figure, pos: tuple[int, int, int], mesh, view: str, box, trajectories, perm, cut, max_faces):
    """One panel at subplot position ``pos`` (rows, cols, index)."""
    if view not in VIEWS:
        raise ValueError(f"unknown view {view!r}; use one of {', '.join(VIEWS)}")
    tri, rgba = _prepare(mesh, perm, cut, max_faces)
    if view == "top":
        ax = fig.add_subplot(*pos)
        _draw_top(ax, tri, rgba, box, trajectories, perm)
        write = ax.text
    else:
        ax = fig.add_subplot(*pos, projection="3d")
        _draw_perspective(ax, tri, rgba, box)
        write = ax.text2D
    if len(tri) == 0:
        write(0.5, 0.5, "empty mesh", transform=ax.transAxes, ha="center", va="center")
    return ax


def _save(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=DPI)
    return path


def render_mesh_picture(
    mesh: trimesh.Trimesh,
    path: str | Path,
    views: Sequence[str] = VIEWS,
    title: str | None = None,
    size: tuple[int, int] = (1200, 600),
    trajectories: Sequence[np.ndarray] | None = None,
    up_axis: int = 2,
    ceiling_cut: float | None = 0.85,
    max_faces: int = MAX_FACES,
) -> Path:
    """Write a PNG of ``mesh`` with one panel per view ("top", "perspective"), ``size`` = (width, height) px.

    ``trajectories``: [n, 3] world positions per agent, drawn in distinct colours on the top view.
    """
    trajectories = list(trajectories or [])
    perm = _plot_axes(up_axis)
    box = _limits([mesh], perm, trajectories)
    fig = Figure(figsize=(size[0] / DPI, size[1] / DPI), dpi=DPI)
    for k, view in enumerate(views):
        _draw(fig, (1, len(views), k + 1), mesh, view, box, trajectories, perm, ceiling_cut, max_faces)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def render_mesh_grid(
    meshes: dict[str, trimesh.Trimesh],
    path: str | Path,
    views: Sequence[str] = ("top",),
    size: tuple[int, int] | None = None,
    trajectories: Sequence[np.ndarray] | None = None,
    up_axis: int = 2,
    ceiling_cut: float | None = 0.85,
    max_faces: int = MAX_FACES,
) -> Path:
    """Write a PNG with one column per named mesh and one row per view, all on the same axis limits.

    ``size`` defaults to 400 x 400 px per panel; ``trajectories`` are drawn on every top view.
    """
    if not meshes:
        raise ValueError("render_mesh_grid needs at least one mesh")
    trajectories = list(trajectories or [])
    perm = _plot_axes(up_axis)
    box = _limits(list(meshes.values()), perm, trajectories)
    rows, cols = len(views), len(meshes)
    size = size or (400 * cols, 400 * rows)
    fig = Figure(figsize=(size[0] / DPI, size[1] / DPI), dpi=DPI)
    for r, view in enumerate(views):
        for c, (name, mesh) in enumerate(meshes.items()):
            pos = (rows, cols, r * cols + c + 1)
            ax = _draw(fig, pos, mesh, view, box, trajectories, perm, ceiling_cut, max_faces)
            if r == 0:
                ax.set_title(name)
    fig.tight_layout()
    return _save(fig, path)
