"""Marching cubes of a signed distance field into a coloured triangle mesh, and PLY export.

The paper meshes every map with marching cubes before it is scored (Sec. "Experimental Results"). The field
is sampled on the regular grid ``lo + voxel_size * (i, j, k)`` that covers the scene bounds; the zero level
set (positive SDF = free space) becomes the surface, with faces oriented so that normals point into free space.

A caller limits the mesh to observed space with ``mask_fn``: a marching-cubes vertex lies on a grid edge, and
it is valid only when both grid points of that edge are valid; a face is kept only when its three vertices are.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
import trimesh
from skimage import measure

from udon_mesh.data.frame import SceneBounds

SdfFn = Callable[[torch.Tensor], torch.Tensor]  # [N, 3] float32 world metres -> [N] metres
ColorFn = Callable[[torch.Tensor], torch.Tensor]  # [N, 3] float32 world metres -> [N, 3] rgb in [0, 1]
MaskFn = Callable[[torch.Tensor], torch.Tensor]  # [N, 3] float32 world metres -> [N] bool (True = valid)
ProgressFn = Callable[[int, int], None]  # (grid points done, grid points total)


def grid_shape(bounds: SceneBounds, voxel_size: float) -> tuple[int, int, int]:
    """Number of grid points per axis: enough voxels of ``voxel_size`` to cover ``bounds``."""
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be > 0 metres, got {voxel_size}")
    cells = np.ceil(bounds.extent / voxel_size - 1e-9).astype(np.int64)  # [3]
    nx, ny, nz = (int(c) + 1 for c in np.maximum(cells, 1))
    return nx, ny, nz


def _eval_on_grid(
    fn: Callable[[torch.Tensor], torch.Tensor],
    lo: np.ndarray,
    voxel_size: float,
    shape: tuple[int, int, int],
    chunk: int,
    device: torch.device,
    dtype: np.dtype,
    progress: ProgressFn | None,
) -> np.ndarray:
    """``fn`` at every grid point, as a [nx, ny, nz] array (points generated chunk by chunk)."""
    total = shape[0] * shape[1] * shape[2]
    out = np.empty(total, dtype=dtype)  # [nx * ny * nz], C order (x slowest)
    lo_t = torch.as_tensor(lo, dtype=torch.float32, device=device)  # [3]
    with torch.no_grad():
        for start in range(0, total, chunk):
            idx = np.arange(start, min(start + chunk, total))  # [C]
            ijk = np.stack(np.unravel_index(idx, shape), axis=1)  # [C, 3]
            pts = lo_t + torch.as_tensor(ijk, dtype=torch.float32, device=device) * voxel_size  # [C, 3]
            val = fn(pts)  # [C]
            out[start : start + len(idx)] = val.detach().reshape(-1).to("cpu").numpy().astype(dtype)
            if progress is not None:
                progress(start + len(idx), total)
    return out.reshape(shape)


def _vertex_colors(color_fn: ColorFn, vertices: np.ndarray, chunk: int, device: torch.device) -> np.ndarray:
    """[V, 4] uint8 RGBA from ``color_fn`` at ``vertices`` [V, 3]."""
    rgb = np.empty((len(vertices), 3), dtype=np.float32)  # [V, 3]
    with torch.no_grad():
        for start in range(0, len(vertices), chunk):
            pts = torch.as_tensor(vertices[start : start + chunk], dtype=torch.float32, device=device)  # [C, 3]
            rgb[start : start + len(pts)] = color_fn(pts).detach().reshape(-1, 3).to("cpu").float().numpy()
    rgba = np.full((len(vertices), 4), 255, dtype=np.uint8)  # [V, 4]
    rgba[:, :3] = np.round(np.clip(np.nan_to_num(rgb), 0.0, 1.0) * 255.0).astype(np.uint8)
    return rgba


def _valid_vertices(verts_idx: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """[V] bool: both grid points of the edge each marching-cubes vertex lies on are valid.

    ``verts_idx`` [V, 3] are vertex positions in grid units; ``valid`` [nx, ny, nz] bool.
    """
    tol = 1e-4  # grid units; coordinates of the two axes a vertex does not move along are integers
    shape = np.asarray(valid.shape) - 1  # [3]
    a = np.clip(np.floor(verts_idx + tol).astype(np.int64), 0, shape)  # [V, 3] first edge end
    b = np.clip(np.ceil(verts_idx - tol).astype(np.int64), 0, shape)  # [V, 3] second edge end
    return valid[a[:, 0], a[:, 1], a[:, 2]] & valid[b[:, 0], b[:, 1], b[:, 2]]


def extract_mesh(
    sdf_fn: SdfFn,
    bounds: SceneBounds,
    voxel_size: float,
    color_fn: ColorFn | None = None,
    chunk: int = 65536,
    level: float = 0.0,
    mask_fn: MaskFn | None = None,
    device: str | torch.device = "cpu",
    progress: ProgressFn | None = None,
) -> trimesh.Trimesh:
    """Mesh the ``level`` set of ``sdf_fn`` over ``bounds`` by marching cubes.

    Args:
        sdf_fn: [N, 3] float32 world points (on ``device``) -> [N] signed distance in metres, > 0 in free space.
        bounds: world box to mesh; the grid starts at ``bounds.lo`` and covers ``bounds.hi``.
        voxel_size: grid spacing in metres.
        color_fn: [N, 3] world points -> [N, 3] rgb in [0, 1], evaluated at the vertices (uint8 RGBA colours).
        chunk: points per call of ``sdf_fn`` / ``color_fn`` / ``mask_fn``.
        level: iso-level in metres.
        mask_fn: [N, 3] world points -> [N] bool, True where the field is valid (e.g. observed); faces that touch
            an invalid grid point are dropped.
        device: where the query points are created.
        progress: called with (grid points done, total) after each chunk of the SDF.

    Returns:
        World-space mesh, normals pointing into free space. An empty ``trimesh.Trimesh`` (with a
        ``UserWarning``) when the level set does not cross the volume or every face is masked out.
    """
    shape = grid_shape(bounds, voxel_size)
    lo = np.asarray(bounds.lo, dtype=np.float64)  # [3]
    device = torch.device(device)
    sdf = _eval_on_grid(sdf_fn, lo, voxel_size, shape, chunk, device, np.float32, progress)  # [nx, ny, nz]
    if not np.isfinite(sdf).all():
        raise ValueError(f"sdf_fn returned {int((~np.isfinite(sdf)).sum())} non-finite values on the grid")
    if min(shape) < 2 or not (sdf.min() < level < sdf.max()):
        warnings.warn(
            f"no surface at level {level} m in the volume (SDF range [{sdf.min():.3f}, {sdf.max():.3f}] m over "
            f"grid {shape}); returning an empty mesh",
            stacklevel=2,
        )
        return trimesh.Trimesh()
    # skimage's default winding ('descent') makes normals point towards increasing SDF, i.e. into free space.
    verts_idx, faces, _, _ = measure.marching_cubes(sdf, level=level)  # [V, 3] grid units, [F, 3]
    verts_idx = verts_idx.astype(np.float64)  # [V, 3]
    if mask_fn is not None:
        valid = _eval_on_grid(mask_fn, lo, voxel_size, shape, chunk, device, np.bool_, None)  # [nx, ny, nz]
        keep_vertex = _valid_vertices(verts_idx, valid)  # [V]
        faces = faces[keep_vertex[faces].all(axis=1)]  # [F', 3]
        if len(faces) == 0:
            warnings.warn("mask_fn removed every face of the mesh; returning an empty mesh", stacklevel=2)
            return trimesh.Trimesh()
    vertices = lo + verts_idx * voxel_size  # [V, 3] world metres
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    mesh.remove_unreferenced_vertices()
    if color_fn is not None:
        mesh.visual.vertex_colors = _vertex_colors(color_fn, mesh.vertices, chunk, device)
    return mesh


def save_ply(mesh: trimesh.Trimesh, path: str | Path) -> Path:
    """Write ``mesh`` as binary PLY (with its vertex colours, if any); parent folders are created."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = trimesh.exchange.ply.export_ply(mesh, encoding="binary", vertex_normal=False)
    path.write_bytes(data)
    return path
