"""NICE-SLAM's mesh cleaning (``src/utils/Mesher.py``, ``get_mesh(clean_mesh=True)``), applied to a finished mesh.

NICE-SLAM's evaluation mesh (``final_mesh_eval_rec.ply``) is cleaned in three steps:

1. *Scene hull*: the convex hull of the keyframes' camera centres and of their TSDF-fused surface, scaled by
   1.02 about the mean of its vertices; the field is ignored outside it. Here: the hull of the frames' camera
   centres and of their back-projected depth points (``observed.depth_points``, the surface a TSDF would fuse),
   and a face is dropped when all three of its vertices lie outside it (NICE-SLAM applies the hull to the
   marching-cubes grid, which a finished mesh file no longer has; it uses this vertex rule for its coarse
   meshes).
2. *Frustum*: faces whose three vertices no camera sees are dropped (``culling.frustum_cull``; NICE-SLAM's
   evaluation mesh uses every frame for this, ``get_mask_use_all_frames=True``).
3. *Small pieces*: connected components (faces sharing an edge; vertices at the same position are merged first)
   of area below 0.2 m^2 are dropped (``remove_small_geometry_threshold``).
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import ConvexHull, Delaunay, QhullError

from udon_mesh.errors import DataError

HULL_SCALE = 1.02  # NICE-SLAM meshing.clean_mesh_bound_scale
MIN_COMPONENT_M2 = 0.2  # NICE-SLAM meshing.remove_small_geometry_threshold (square metres)


class SceneHull:
    """The convex hull of ``points`` [N, 3], scaled by ``scale`` about the mean of its vertices."""

    def __init__(self, points: np.ndarray, scale: float = HULL_SCALE) -> None:
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        try:
            hull = ConvexHull(points)
        except (QhullError, ValueError) as err:
            raise DataError(
                f"cannot build the scene hull from {len(points)} camera and depth points ({err}); "
                "the frames need valid depth"
            ) from None
        corners = points[hull.vertices]  # [K, 3]
        center = corners.mean(axis=0)  # [3] (Open3D's get_center of the hull mesh: the mean of its vertices)
        self.corners = center + (corners - center) * float(scale)  # [K, 3] vertices of the scaled hull
        self._cells = Delaunay(self.corners)  # tetrahedra filling the scaled hull: point location in O(log K)

    def contains(self, pts: np.ndarray) -> np.ndarray:
        """[N] bool: ``pts`` [N, 3] inside the scaled hull (or on it, to rounding)."""
        return self._cells.find_simplex(np.asarray(pts, dtype=np.float64).reshape(-1, 3)) >= 0


def faces_in_hull(mesh: trimesh.Trimesh, hull: SceneHull) -> np.ndarray:
    """[F] bool: the faces of ``mesh`` with at least one vertex inside ``hull`` (step 1)."""
    inside = hull.contains(mesh.vertices)  # [V]
    return inside[mesh.faces].any(axis=1)


def large_components(mesh: trimesh.Trimesh, min_area: float = MIN_COMPONENT_M2) -> np.ndarray:
    """[F] bool: the faces of ``mesh`` in a connected component of at least ``min_area`` square metres (step 3)."""
    if len(mesh.faces) == 0:
        return np.zeros(0, dtype=bool)
    _, same = np.unique(np.asarray(mesh.vertices), axis=0, return_inverse=True)  # [V] merged vertex ids
    faces = same.reshape(-1)[mesh.faces]  # [F, 3]
    adjacency = trimesh.graph.face_adjacency(faces=faces)  # [A, 2] faces sharing an edge
    labels = trimesh.graph.connected_component_labels(adjacency, node_count=len(faces))  # [F]
    area = np.bincount(labels, weights=mesh.area_faces)  # [components]
    return area[labels] >= min_area
