"""The built-in synthetic-room dataset: determinism, frame conventions, GT agreement, agent split, cache, Replica."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import trimesh
from PIL import Image
from scipy.spatial import cKDTree

from udon_mesh.data.frame import Frame, Intrinsics, RGBDDataset, SceneBounds
from udon_mesh.data.replica_writer import DEPTH_SCALE, write_replica_layout
from udon_mesh.data.synthetic import MAX_DEPTH, SyntheticRoom
from udon_mesh.data.synthetic_scene import Material, Scene
from udon_mesh.data.synthetic_trajectory import room_path
from udon_mesh.errors import ConfigError

SMALL = dict(n_frames=40, width=64, height=48)


def back_project(frame: Frame) -> np.ndarray:
    """[M, 3] world points of the pixels with depth (pixel centre (u, v) -> ray ((u - cx) / fx, (v - cy) / fy, 1))."""
    k = frame.intrinsics
    v, u = np.nonzero(frame.depth > 0)
    z = frame.depth[v, u].astype(np.float64)
    cam = np.stack([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z], 1)
    return cam @ frame.c2w[:3, :3].T + frame.c2w[:3, 3]


def distance_to_mesh_upper_bound(points: np.ndarray, mesh: trimesh.Trimesh) -> np.ndarray:
    """[M] upper bound of each point's distance to the mesh: the distance to the nearest triangle plane whose
    triangle contains the point's projection (barycentric slack 1e-6), inf when there is none."""
    tri = mesh.triangles  # [T, 3, 3]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    n = np.cross(e1, e2)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    g11, g12, g22 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
    det = g11 * g22 - g12**2
    out = np.full(len(points), np.inf)
    for start in range(0, len(points), 256):
        p = points[start : start + 256, None] - tri[None, :, 0]  # [m, T, 3]
        dist = np.abs((p * n).sum(-1))
        d1, d2 = (p * e1).sum(-1), (p * e2).sum(-1)
        b1, b2 = (g22 * d1 - g12 * d2) / det, (g11 * d2 - g12 * d1) / det
        inside = (b1 >= -1e-6) & (b2 >= -1e-6) & (b1 + b2 <= 1 + 1e-6)
        out[start : start + 256] = np.where(inside, dist, np.inf).min(1)
    return out


def test_same_seed_is_bit_identical_and_another_seed_differs(tmp_path):
    a = SyntheticRoom(seed=0, cache_dir=tmp_path / "a", **SMALL)
    b = SyntheticRoom(seed=0, cache_dir=tmp_path / "b", **SMALL)
    c = SyntheticRoom(seed=1, cache_dir=tmp_path / "c", **SMALL)
    for i in (0, 17, 39):
        fa, fb, fc = a[i], b[i], c[i]
        assert np.array_equal(fa.rgb, fb.rgb) and np.array_equal(fa.depth, fb.depth)
        assert np.array_equal(fa.c2w, fb.c2w)
        assert np.array_equal(fa.c2w, fc.c2w)  # the camera path does not depend on the seed ...
        assert np.abs(fa.rgb - fc.rgb).max() > 0.2  # ... the furniture and its textures do
    assert b.n_rendered == 3  # b rendered its frames itself (separate cache), it did not read a's
    ma, mb, mc = a.gt_mesh(), b.gt_mesh(), c.gt_mesh()
    assert np.array_equal(ma.vertices, mb.vertices) and np.array_equal(ma.faces, mb.faces)
    assert not np.isclose(ma.area, mc.area)


def test_frames_follow_the_frame_conventions(tmp_path):
    ds = SyntheticRoom(seed=2, cache_dir=tmp_path, **SMALL)
    assert ds.name == "synthetic-room" and len(ds) == 40 and isinstance(ds, RGBDDataset)
    k = ds.intrinsics
    assert (k.width, k.height) == (64, 48) and k.fx == k.fy and (k.cx, k.cy) == (31.5, 23.5)
    assert 70 < np.degrees(2 * np.arctan(k.width / 2 / k.fx)) < 80  # horizontal field of view
    poses = ds.poses()
    assert poses.shape == (40, 4, 4) and poses.dtype == np.float64
    for i in (0, 20, 39, -1):
        f = ds[i]
        assert f.index == i % 40 and f.intrinsics == k
        assert f.rgb.shape == (48, 64, 3) and f.rgb.dtype == np.float32
        assert f.depth.shape == (48, 64) and f.depth.dtype == np.float32
        assert f.c2w.shape == (4, 4) and f.c2w.dtype == np.float64 and np.array_equal(f.c2w, poses[i])
        assert 0.0 <= f.rgb.min() and f.rgb.max() <= 1.0 and f.rgb.std() > 0.05  # textured, not flat
        assert f.depth.min() >= 0 and f.depth.max() <= MAX_DEPTH and (f.depth > 0).mean() > 0.9
    rot = poses[:, :3, :3]
    assert np.allclose(rot @ rot.transpose(0, 2, 1), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(rot), 1.0) and np.array_equal(poses[:, 3], np.tile([0, 0, 0, 1.0], (40, 1)))
    assert (rot[:, 2, 1] < -0.5).all()  # camera y (down) points down in the z-up world: OpenCV axes
    b = ds.bounds
    assert isinstance(b, SceneBounds) and np.allclose(b.extent, np.array([6.0, 5.0, 2.7]) + 0.2)
    assert ((poses[:, :3, 3] > b.lo) & (poses[:, :3, 3] < b.hi)).all()
    with pytest.raises(IndexError):
        ds[40]


def test_depth_back_projects_onto_the_gt_mesh(tmp_path):
    ds = SyntheticRoom(seed=0, cache_dir=tmp_path, **SMALL)
    mesh = ds.gt_mesh()
    rng = np.random.default_rng(0)
    for i in (0, 13, 26, 39):  # ground robot, handheld zone B, handheld zone C, ground zone C
        pts = back_project(ds[i])
        pts = pts[rng.choice(len(pts), 250, replace=False)]
        assert distance_to_mesh_upper_bound(pts, mesh).max() < 2e-3
    # ray length instead of z-distance would put off-centre points far from the surface
    f = ds[13]
    k = f.intrinsics
    ray = np.hypot(np.hypot((np.arange(k.width) - k.cx) / k.fx, ((np.arange(k.height) - k.cy) / k.fy)[:, None]), 1)
    wrong = back_project(Frame(f.index, f.rgb, (f.depth * ray).astype(np.float32), f.c2w, k))
    assert np.median(distance_to_mesh_upper_bound(wrong[::25], mesh)) > 1e-2


def test_gt_mesh_is_the_visible_boundary(tmp_path):
    ds = SyntheticRoom(seed=3, cache_dir=tmp_path, **SMALL)
    mesh, scene = ds.gt_mesh(), ds.scene
    assert len(scene.solids) > 30
    points, faces = trimesh.sample.sample_surface(mesh, 20000, seed=0)
    front = points + 1e-3 * mesh.face_normals[faces]  # just in front of the surface: free space
    assert ((front > scene.lo) & (front < scene.hi)).all()  # room faces point inwards
    hidden = np.zeros(len(front), dtype=bool)
    for s in scene.solids:
        into = (front @ s.normals.T < s.offsets).all(axis=1)
        assert s.kind == "cylinder" or not into.any(), f"a face points into {s.name}"
        hidden |= into
    # only the discs where cylinders stand on a surface (bins on the floor, vases on cabinets) or touch the ceiling
    # (columns) stay in: horizontal, small
    assert (np.abs(mesh.face_normals[faces[hidden], 2]) > 0.999).all() and hidden.mean() * mesh.area < 0.5
    room_area = 2 * (6 * 5 + 6 * 2.7 + 5 * 2.7)
    assert room_area < mesh.area < room_area + sum(trimesh.Trimesh(*_mesh_of(s)).area for s in scene.solids)


def _mesh_of(solid):
    tri = solid.triangles()
    return tri.reshape(-1, 3), np.arange(len(tri) * 3).reshape(-1, 3)


def test_depth_is_zero_beyond_max_range():
    plain = Material((0.5, 0.5, 0.5), (0.2, 0.2, 0.2), "checker", 0.5)
    scene = Scene(np.array([-10.0, -2.0, 0.0]), np.array([10.0, 2.0, 3.0]), (plain,) * 6)
    c2w = np.eye(4)
    c2w[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # looking along +x (OpenCV: x right = -y, y down = -z)
    c2w[:3, 3] = [-9.0, 0.0, 1.5]
    k = Intrinsics(20.0, 20.0, 15.5, 11.5, 32, 24)
    rgb, depth = scene.render(c2w, k, MAX_DEPTH)
    assert depth[10:14, 14:18].max() == 0.0  # the far wall is 19 m away
    assert np.isclose(depth[0, 0], 2.0 / (15.5 / 20.0))  # a near pixel hits the side wall at z = 2 / tan
    assert rgb[10:14, 14:18].min() > 0  # colour is still rendered where depth is missing


@pytest.fixture(scope="module")
def coverage(tmp_path_factory):
    """Per-agent seen masks over GT surface samples for the default trajectory split 3 ways (and 6 ways)."""
    ds = SyntheticRoom(seed=0, width=80, height=60, cache_dir=tmp_path_factory.mktemp("cov"))
    samples, _ = trimesh.sample.sample_surface(ds.gt_mesh(), 8000, seed=0)
    idx = np.arange(0, len(ds), 2)
    pts = {i: back_project(ds[i]) for i in idx}

    def seen(lo: int, hi: int) -> np.ndarray:
        d, _ = cKDTree(np.concatenate([pts[i] for i in idx if lo <= i < hi])).query(samples)
        return d < 0.05

    n = len(ds)
    return {
        agents: np.array([seen(a * n // agents, (a + 1) * n // agents) for a in range(agents)]) for agents in (3, 6)
    }


def test_three_way_split_sees_different_parts_of_the_room(coverage):
    seen = coverage[3]  # [3, S]
    frac = seen.mean(1)
    union = seen.any(0).mean()
    assert union > 0.85
    assert (frac < 0.75).all() and frac.max() - frac.min() > 0.05  # nobody sees everything; they differ
    for a in range(3):
        only = seen[a] & ~np.delete(seen, a, 0).any(0)
        assert only.mean() > 0.03, f"agent {a} sees nothing the others miss"
    for a in range(2):
        assert (seen[a] & seen[a + 1]).mean() > 0.1, f"agents {a} and {a + 1} do not overlap"
    assert np.isclose(coverage[6].any(0).mean(), union)
    assert (coverage[6].mean(1) < 0.6).all()


def test_trajectory_mixes_ground_and_handheld_heights_and_moves_smoothly(tmp_path):
    ds = SyntheticRoom(seed=0, cache_dir=tmp_path)
    poses = ds.poses()
    z = poses[:, 2, 3]
    assert ((z > 0.3) & (z < 0.5)).mean() > 0.25 and ((z > 1.2) & (z < 1.6)).mean() > 0.4
    step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    rel = np.einsum("nji,njk->nik", poses[:-1, :3, :3], poses[1:, :3, :3])
    angle = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert step.max() < 0.1 and angle.max() < 10
    centres = poses[:, :3, 3]
    for s in ds.scene.solids:  # no camera inside or grazing furniture
        gap = np.linalg.norm(np.maximum(np.maximum(s.lo - centres, centres - s.hi), 0), axis=1)
        assert gap.min() > 0.3, s.name


def test_second_instance_reads_the_cache(tmp_path):
    a = SyntheticRoom(seed=4, cache_dir=tmp_path, **SMALL)
    frames_a = [a[i] for i in range(0, 40, 5)]
    assert a.n_rendered == 8
    files = sorted(a.cache_path.glob("frame_*.npz"))
    assert len(files) == 8 and not list(a.cache_path.glob("*.tmp"))
    mtimes = [f.stat().st_mtime_ns for f in files]
    b = SyntheticRoom(seed=4, cache_dir=tmp_path, **SMALL)
    assert b.cache_path == a.cache_path
    for fa, i in zip(frames_a, range(0, 40, 5)):
        fb = b[i]
        assert np.array_equal(fa.rgb, fb.rgb) and np.array_equal(fa.depth, fb.depth)
    assert b.n_rendered == 0 and [f.stat().st_mtime_ns for f in files] == mtimes
    files[0].write_bytes(b"not an npz")  # a damaged file is rendered again
    c = SyntheticRoom(seed=4, cache_dir=tmp_path, **SMALL)
    assert np.array_equal(c[0].rgb, frames_a[0].rgb) and c.n_rendered == 1
    other = SyntheticRoom(seed=4, cache_dir=tmp_path, n_frames=41, width=64, height=48)
    assert other.cache_path != a.cache_path and other.cache_path.parent == a.cache_path.parent


def test_the_camera_path_is_cached_exactly_and_read_without_scipy(tmp_path):
    a = SyntheticRoom(seed=4, cache_dir=tmp_path, **SMALL)
    assert (a.cache_path / "path.npz").is_file()
    assert np.array_equal(a.poses(), room_path(a.size).poses(SMALL["n_frames"]))  # as computed, float64
    b = SyntheticRoom(seed=4, cache_dir=tmp_path, **SMALL)  # from the cache: the same poses, scene and bounds
    assert np.array_equal(b.poses(), a.poses()) and b.bounds == a.bounds and np.array_equal(b[3].rgb, a[3].rgb)
    (a.cache_path / "path.npz").write_bytes(b"not an npz")  # a damaged file is computed again
    assert np.array_equal(SyntheticRoom(seed=4, cache_dir=tmp_path, **SMALL).poses(), a.poses())
    code = (
        "import sys\n"
        "from udon_mesh.data.synthetic import SyntheticRoom\n"
        f"room = SyntheticRoom(seed=4, cache_dir={str(tmp_path)!r}, n_frames=40, width=64, height=48)\n"
        "room[0]\n"
        "print(sorted(m for m in sys.modules if m.startswith('scipy.interpolate')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def test_depth_noise_is_seeded_and_off_by_default(tmp_path):
    exact = SyntheticRoom(seed=0, cache_dir=tmp_path, **SMALL)[5].depth
    noisy = [SyntheticRoom(seed=0, cache_dir=tmp_path / str(k), depth_noise=0.01, **SMALL)[5].depth for k in (1, 2)]
    assert np.array_equal(noisy[0], noisy[1])
    assert np.array_equal(noisy[0] == 0, exact == 0)
    err = (noisy[0] - exact)[exact > 0]
    assert 0.002 < np.abs(err).mean() < 0.1


def test_too_small_room_is_a_config_error():
    with pytest.raises(ConfigError, match="too small"):
        SyntheticRoom(size=(2.0, 5.0, 2.7))


def test_replica_layout_round_trip(tmp_path):
    ds = SyntheticRoom(seed=0, cache_dir=tmp_path / "cache", n_frames=6, width=64, height=48)
    out = write_replica_layout(ds, tmp_path / "replica")
    assert out == tmp_path / "replica"
    for i in range(6):
        frame = ds[i]
        with Image.open(out / "results" / f"frame{i:06d}.jpg") as im:
            assert im.format == "JPEG" and im.mode == "RGB" and im.size == (64, 48)
            rgb = np.asarray(im, dtype=np.float32) / 255
        assert np.abs(rgb - frame.rgb).mean() < 0.03
        with Image.open(out / "results" / f"depth{i:06d}.png") as im:
            assert im.format == "PNG" and im.size == (64, 48)
            units = np.asarray(im)
        assert units.dtype == np.uint16
        assert np.abs(units / DEPTH_SCALE - frame.depth).max() <= 1 / DEPTH_SCALE
    traj = np.loadtxt(out / "traj.txt")
    assert traj.shape == (6, 16) and np.array_equal(traj.reshape(6, 4, 4), ds.poses())
    cam = json.loads((out / "cam_params.json").read_text())
    k = ds.intrinsics
    assert (cam["fx"], cam["fy"], cam["cx"], cam["cy"], cam["width"], cam["height"]) == (
        k.fx,
        k.fy,
        k.cx,
        k.cy,
        k.width,
        k.height,
    )
    assert cam["depth_scale"] == 6553.5 and cam["camera"]["scale"] == 6553.5
    mesh = trimesh.load(out / "mesh.ply", force="mesh")
    assert np.isclose(mesh.area, ds.gt_mesh().area)


class _TwoFrames(RGBDDataset):
    """A minimal dataset without a GT mesh, with one depth beyond what uint16 holds at 6553.5 units per metre."""

    name = "two-frames"
    _k = Intrinsics(10.0, 10.0, 3.5, 2.5, 8, 6)

    def __len__(self) -> int:
        return 2

    def __getitem__(self, i: int) -> Frame:
        depth = np.full((6, 8), 1.25 * (i + 1), dtype=np.float32)
        depth[0, 0] = 12.0
        return Frame(i, np.full((6, 8, 3), 0.5, dtype=np.float32), depth, np.eye(4), self._k)

    @property
    def intrinsics(self) -> Intrinsics:
        return self._k

    def poses(self) -> np.ndarray:
        return np.tile(np.eye(4), (2, 1, 1))

    @property
    def bounds(self) -> SceneBounds:
        return SceneBounds((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))


def test_replica_layout_of_any_dataset(tmp_path):
    out = write_replica_layout(_TwoFrames(), tmp_path)
    assert not (out / "mesh.ply").exists()
    with Image.open(out / "results" / "depth000001.png") as im:
        units = np.asarray(im)
    assert units[0, 0] == 0 and units[3, 3] == round(2.5 * DEPTH_SCALE)
    assert np.loadtxt(out / "traj.txt").shape == (2, 16)
