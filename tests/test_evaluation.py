"""Marching cubes, the paper's metrics, ground-truth culling and mesh pictures (udon_mesh.evaluation)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

from udon_mesh.data.frame import Intrinsics, SceneBounds
from udon_mesh.errors import ConfigError, DataError
from udon_mesh.evaluation.culling import cull_mesh
from udon_mesh.evaluation.meshing import extract_mesh, grid_shape, save_ply
from udon_mesh.evaluation.metrics import point_metrics, reconstruction_metrics, sample_surface
from udon_mesh.evaluation.pictures import render_mesh_grid, render_mesh_picture
from udon_mesh.evaluation.zbuffer import render_depth

RADIUS = 0.5
VOXEL = 0.02
CUBE = SceneBounds((-0.6, -0.6, -0.6), (0.6, 0.6, 0.6))
K = Intrinsics(fx=100.0, fy=100.0, cx=79.5, cy=59.5, width=160, height=120)  # half-width 0.8 at z = 1


def sphere_sdf(p: torch.Tensor) -> torch.Tensor:
    return p.norm(dim=1) - RADIUS


def position_color(p: torch.Tensor) -> torch.Tensor:
    return (p - CUBE.lo[0]) / (CUBE.hi[0] - CUBE.lo[0])  # [N, 3] in [0, 1]


@pytest.fixture(scope="module")
def sphere() -> trimesh.Trimesh:
    return extract_mesh(sphere_sdf, CUBE, VOXEL, color_fn=position_color)


def quad(x: tuple[float, float], y: tuple[float, float], z: float) -> trimesh.Trimesh:
    """Two triangles spanning [x0, x1] x [y0, y1] at depth z."""
    v = [[x[0], y[0], z], [x[1], y[0], z], [x[1], y[1], z], [x[0], y[1], z]]
    return trimesh.Trimesh(np.array(v, dtype=np.float64), np.array([[0, 1, 2], [0, 2, 3]]), process=False)


# --- meshing -------------------------------------------------------------------------------------------------


def test_grid_covers_bounds() -> None:
    shape = grid_shape(SceneBounds((0.0, 0.0, 0.0), (1.0, 0.5, 0.3)), 0.3)
    assert shape == (5, 3, 2)  # 4, 2, 1 voxels of 0.3 m cover 1.0, 0.5, 0.3 m


def test_sphere_mesh_is_on_the_sphere_and_outward(sphere: trimesh.Trimesh) -> None:
    r = np.linalg.norm(sphere.vertices, axis=1)
    assert np.abs(r - RADIUS).max() < 0.1 * VOXEL
    assert sphere.volume == pytest.approx(4.0 / 3.0 * np.pi * RADIUS**3, rel=0.01)  # > 0: normals into free space


def test_sphere_scores_near_zero(sphere: trimesh.Trimesh) -> None:
    gt = trimesh.creation.icosphere(subdivisions=5, radius=RADIUS)
    m = reconstruction_metrics(sphere, gt)
    assert m["artifacts_cm"] < 0.5 and m["holes_cm"] < 0.5
    assert m["completion_ratio"] == 100.0
    assert reconstruction_metrics(sphere, gt) == m  # seeded: the same numbers again
    bigger = trimesh.creation.icosphere(subdivisions=5, radius=RADIUS + 0.1)  # every point 10 cm off
    far = reconstruction_metrics(bigger, gt, n_samples=20_000)
    assert far["artifacts_cm"] == pytest.approx(10.0, abs=0.5) and far["completion_ratio"] == 0.0


def test_colour_function_gives_vertex_colours(sphere: trimesh.Trimesh, tmp_path) -> None:
    rgba = np.asarray(sphere.visual.vertex_colors)
    assert rgba.dtype == np.uint8 and rgba.shape == (len(sphere.vertices), 4)
    expected = np.round((sphere.vertices + 0.6) / 1.2 * 255.0)
    assert np.abs(rgba[:, :3] - expected).max() <= 1.0
    assert (rgba[:, 3] == 255).all()
    path = save_ply(sphere, tmp_path / "out" / "sphere.ply")
    assert path.read_bytes().startswith(b"ply\nformat binary_little_endian")
    back = trimesh.load(path, process=False)
    assert np.array_equal(np.asarray(back.visual.vertex_colors), rgba)
    assert len(back.faces) == len(sphere.faces)


def test_mask_drops_faces_touching_invalid_points(sphere: trimesh.Trimesh) -> None:
    half = extract_mesh(sphere_sdf, CUBE, VOXEL, mask_fn=lambda p: p[:, 0] < 0.01)  # valid grid x <= 0
    assert len(half.faces) > 0
    assert half.vertices[:, 0].max() <= 1e-6  # no face reaches the edges towards the invalid x = 0.02 points
    assert half.area == pytest.approx(sphere.area / 2.0, rel=0.05)


def test_no_surface_gives_empty_mesh_with_warning() -> None:
    with pytest.warns(UserWarning, match="no surface"):
        empty = extract_mesh(lambda p: p.norm(dim=1) + 1.0, CUBE, 0.1)
    assert len(empty.faces) == 0
    with pytest.warns(UserWarning, match="mask_fn removed every face"):
        masked = extract_mesh(sphere_sdf, CUBE, 0.1, mask_fn=lambda p: torch.zeros(len(p), dtype=torch.bool))
    assert len(masked.faces) == 0


# --- metrics -------------------------------------------------------------------------------------------------


def brute_force(rec: np.ndarray, gt: np.ndarray, threshold: float) -> dict:
    d = np.linalg.norm(rec[:, None, :] - gt[None, :, :], axis=2)  # [M, K] all pairs
    return {
        "artifacts_cm": d.min(axis=1).mean() * 100.0,
        "holes_cm": d.min(axis=0).mean() * 100.0,
        "completion_ratio": (d.min(axis=0) < threshold).mean() * 100.0,
    }


def test_point_metrics_by_hand() -> None:
    gt = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    rec = np.array([[0.0, 0, 0.01], [1, 0.03, 0], [0.5, 0.5, 0.5]])  # the last one is a floater
    far = np.sqrt(0.75)  # (0.5, 0.5, 0.5) to any corner
    m = point_metrics(rec, gt, threshold=0.05)
    assert m["artifacts_cm"] == pytest.approx((0.01 + 0.03 + far) / 3 * 100)
    assert m["holes_cm"] == pytest.approx((0.01 + 0.03 + far + far) / 4 * 100)
    assert m["completion_ratio"] == pytest.approx(50.0)  # two GT points within 5 cm
    assert point_metrics(rec, gt, threshold=0.02)["completion_ratio"] == pytest.approx(25.0)
    for key, value in brute_force(rec, gt, 0.05).items():
        assert m[key] == pytest.approx(value)


def test_point_metrics_match_brute_force() -> None:
    rng = np.random.default_rng(3)
    gt = rng.random((300, 3))
    rec = np.concatenate([gt[:200] + rng.normal(0, 0.02, (200, 3)), rng.random((40, 3)) + 2.0])  # 40 far away
    m = point_metrics(rec, gt, threshold=0.05)
    ref = brute_force(rec, gt, 0.05)
    for key in ref:
        assert m[key] == pytest.approx(ref[key], rel=1e-12)
    assert 0.0 < m["completion_ratio"] < 100.0


def test_empty_reconstruction_is_defined_and_json_safe() -> None:
    gt = trimesh.creation.icosphere(subdivisions=2, radius=RADIUS)
    m = reconstruction_metrics(trimesh.Trimesh(), gt, n_samples=1000)
    assert m == {"artifacts_cm": None, "holes_cm": None, "completion_ratio": 0.0}
    assert json.loads(json.dumps(m)) == m
    with pytest.raises(DataError):
        reconstruction_metrics(gt, trimesh.Trimesh(), n_samples=1000)


def test_surface_samples_are_area_weighted() -> None:
    mesh = trimesh.Trimesh(
        np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [3, 0, 0], [3, 3, 0]]),  # areas 0.5 and 3
        np.array([[0, 1, 2], [1, 3, 4]]),
        process=False,
    )
    pts = sample_surface(mesh, 20_000, np.random.default_rng(0))
    assert np.abs(pts[:, 2]).max() == 0.0
    in_small = (pts[:, 0] + pts[:, 1] <= 1.0 + 1e-12) & (pts[:, 0] <= 1.0)
    assert in_small.mean() == pytest.approx(0.5 / 3.5, abs=0.01)


# --- culling -------------------------------------------------------------------------------------------------


def scene() -> tuple[trimesh.Trimesh, dict[str, trimesh.Trimesh]]:
    """Seen from the origin looking down +z: a wall at 2 m, a patch in front, one hidden behind, one aside."""
    parts = {
        "wall": quad((-3, 3), (-3, 3), 2.0),
        "front": quad((-0.2, 0.2), (-0.2, 0.2), 1.0),
        "hidden": quad((-0.3, 0.3), (-0.3, 0.3), 3.0),
        "aside": quad((8, 9), (-0.3, 0.3), 2.0),
    }
    return trimesh.util.concatenate(list(parts.values())), parts


def kept(culled: trimesh.Trimesh, part: trimesh.Trimesh) -> float:
    """Area of ``culled`` lying on ``part``'s rectangle."""
    lo, hi = part.bounds
    c = culled.triangles_center
    on = np.all((c >= lo - 1e-9) & (c <= hi + 1e-9), axis=1)
    return float(culled.area_faces[on].sum())


def test_culling_removes_occluded_and_outside_faces() -> None:
    mesh, parts = scene()
    poses = np.eye(4)[None].repeat(3, axis=0)
    culled = cull_mesh(mesh, poses, K)
    assert kept(culled, parts["front"]) == pytest.approx(parts["front"].area)
    assert kept(culled, parts["hidden"]) == 0.0
    assert kept(culled, parts["aside"]) == 0.0
    # the wall is kept where the frustum meets it (|x| <= 1.6, |y| <= 1.2 at 2 m), up to one subdivided edge
    wall = culled.triangles_center[np.isclose(culled.triangles_center[:, 2], 2.0)]
    assert np.abs(wall[:, 0]).max() < 1.6 + 0.05 and np.abs(wall[:, 1]).max() < 1.2 + 0.05
    assert kept(culled, parts["wall"]) == pytest.approx(3.2 * 2.4, rel=0.1)

    frustum_only = cull_mesh(mesh, poses, K, mode="frustum")
    assert kept(frustum_only, parts["hidden"]) == pytest.approx(parts["hidden"].area)
    assert kept(frustum_only, parts["aside"]) == 0.0


def test_culling_with_depth_maps() -> None:
    mesh, parts = scene()
    measured = render_depth(parts["wall"].vertices, parts["wall"].faces, np.eye(4), K)  # the wall only
    assert np.allclose(measured, 2.0)
    holed = measured.copy()
    holed[:, :80] = 0.0  # no depth on the left half of the image (x < 0)
    culled = cull_mesh(mesh, np.eye(4)[None], K, depth_fn=lambda i: holed)
    assert kept(culled, parts["hidden"]) == 0.0
    assert kept(culled, parts["front"]) > 0.0  # in front of the measured surface
    wall = culled.triangles_center[np.isclose(culled.triangles_center[:, 2], 2.0)]
    assert wall[:, 0].min() > -0.05 and wall[:, 0].max() > 1.5  # missing depth observes nothing
    with pytest.raises(DataError, match="depth map"):
        cull_mesh(mesh, np.eye(4)[None], K, depth_fn=lambda i: np.ones((10, 10)))


def test_culling_switches_and_errors() -> None:
    mesh, _ = scene()
    assert cull_mesh(mesh, np.eye(4)[None], K, mode="none") is mesh
    with pytest.raises(ConfigError, match="culling mode"):
        cull_mesh(mesh, np.eye(4)[None], K, mode="sideways")  # type: ignore[arg-type]
    with pytest.raises(DataError):
        cull_mesh(mesh, np.eye(4), K)


def test_culling_interpolates_vertex_colours() -> None:
    wall = quad((-1, 1), (-1, 1), 2.0)
    wall.visual.vertex_colors = np.array([[0, 0, 0, 255], [255, 0, 0, 255], [255, 0, 0, 255], [0, 0, 0, 255]])
    culled = cull_mesh(wall, np.eye(4)[None], K, mode="frustum", max_edge=0.1)
    assert len(culled.faces) > 100
    red = np.asarray(culled.visual.vertex_colors)[:, 0].astype(float)
    assert np.abs(red - (culled.vertices[:, 0] + 1.0) / 2.0 * 255.0).max() <= 1.0  # linear in x, as given


def test_zbuffer_clips_faces_crossing_the_camera_plane() -> None:
    floor = trimesh.Trimesh(  # 0.5 m below the camera (OpenCV y down), from 5 m behind to 5 m ahead
        np.array([[-5.0, 0.5, -5.0], [5, 0.5, -5], [5, 0.5, 5], [-5, 0.5, 5]]), np.array([[0, 1, 2], [0, 2, 3]])
    )
    depth = render_depth(floor.vertices, floor.faces, np.eye(4), K, far=100.0)
    rows = np.arange(K.height)
    below = rows - K.cy > 0
    expected = K.fy * 0.5 / (rows[below] - K.cy)  # ray through row v meets y = 0.5 at z = fy 0.5 / (v - cy)
    ahead = expected < 5.0 * 0.99  # and stays within 5 m ahead
    u = np.arange(K.width)
    x_at = (u[None, :] - K.cx) / K.fx * expected[ahead][:, None]  # x of the hit point
    inside = np.abs(x_at) < 5.0 * 0.99
    got = depth[below][ahead]
    assert np.allclose(got[inside], np.broadcast_to(expected[ahead][:, None], got.shape)[inside], rtol=1e-9)
    assert np.isinf(depth[~below]).all()


# --- pictures ------------------------------------------------------------------------------------------------


def test_picture_is_a_non_empty_png(sphere: trimesh.Trimesh, tmp_path) -> None:
    red = sphere.copy()
    red.visual.vertex_colors = np.tile([230, 20, 20, 255], (len(red.vertices), 1))
    track = np.stack([np.linspace(-0.5, 0.5, 20), np.zeros(20), np.zeros(20)], axis=1)
    path = render_mesh_picture(
        red, tmp_path / "pics" / "sphere.png", title="sphere", trajectories=[track], max_faces=4000
    )
    img = np.asarray(Image.open(path).convert("RGB")).astype(int)
    assert img.shape == (600, 1200, 3)
    reddish = (img[:, :, 0] > 2 * img[:, :, 1] + 40) & (img[:, :, 0] > 2 * img[:, :, 2] + 40)
    assert reddish[:, :600].mean() > 0.05 and reddish[:, 600:].mean() > 0.05  # the mesh in both views
    blue = np.abs(img - np.array([31, 119, 180])).sum(axis=2) < 40  # first trajectory colour
    assert blue[:, :600].sum() > 50


def test_grid_picture(sphere: trimesh.Trimesh, tmp_path) -> None:
    meshes = {"a": sphere, "b": trimesh.creation.box(extents=(0.5, 0.5, 0.5)), "empty": trimesh.Trimesh()}
    path = render_mesh_grid(meshes, tmp_path / "grid.png", views=("top", "perspective"), max_faces=3000)
    img = np.asarray(Image.open(path).convert("L"))
    assert img.shape == (800, 1200)
    assert img.std() > 10
