"""Evaluation protocols (udon_mesh.evaluation.protocols) and ``udon eval``.

The scene: a closed 2.5 x 2.5 x 2 m room with a full-height pillar, a small box in the pillar's shadow (no real
camera sees it) and eight cameras on the -y side looking at the +y wall; one virtual camera above the box.

``udon eval --protocol coslam`` is compared with an independent re-implementation of the reference written
below from the published description (neural_slam_eval ``cull_mesh.py`` with ``--remove_occlusion
--virtual_cameras`` and ``eval_recon.py``'s ``calc_3d_metric`` without alignment): a ray-cast depth of each mesh
at OpenGL pixel centres, vertices culled by frustum + own depth + 3 cm, faces kept when any vertex is in a real
frustum and any vertex is observed, 200000 ``trimesh.sample.sample_surface`` points per mesh, k-d tree distances.
Nothing of udon_mesh's scorer is called by the re-implementation.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import trimesh
from room_layouts import look_at
from scipy.spatial import cKDTree
from typer.testing import CliRunner

from udon_mesh.cli.main import app
from udon_mesh.data.frame import Frame, Intrinsics, RGBDDataset, SceneBounds
from udon_mesh.data.replica_writer import write_replica_layout
from udon_mesh.errors import ConfigError, DataError
from udon_mesh.evaluation.cleaning import SceneHull, large_components
from udon_mesh.evaluation.culling import coslam_cull, frustum_cull
from udon_mesh.evaluation.evaluate import EvalConfig, Scorer
from udon_mesh.evaluation.icp import icp
from udon_mesh.evaluation.virtual_cameras import CLEARANCE_M, load_virtual_cameras, place_virtual_cameras
from udon_mesh.sim.experiments import PROFILES, summarize

K = Intrinsics(fx=40.0, fy=40.0, cx=31.5, cy=23.5, width=64, height=48)
HALF, HEIGHT = 1.25, 2.0  # the room spans [-HALF, HALF]^2 x [0, HEIGHT] metres
EDGE = 0.049  # fine meshes: edges under EvalConfig.gt_max_edge (5 cm, also after PLY float32), so udon eval
# subdivides nothing: the reference culls meshes as they are
TOL_CM, TOL_POINTS = 0.05, 0.1  # the target: udon eval agrees with the reference to these


# -- the scene --------------------------------------------------------------------------------------------------
def quad(corners) -> trimesh.Trimesh:
    """Two triangles over four corners given in order around the quad."""
    return trimesh.Trimesh(np.asarray(corners, dtype=np.float64), np.array([[0, 1, 2], [0, 2, 3]]), process=False)


def open_box(lo, hi, bottom: bool = False) -> trimesh.Trimesh:
    """The four sides and the top (and the bottom) of an axis-aligned box."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    sides = [
        quad([(x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1)]),
        quad([(x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1)]),
        quad([(x1, y1, z0), (x0, y1, z0), (x0, y1, z1), (x1, y1, z1)]),
        quad([(x0, y1, z0), (x0, y0, z0), (x0, y0, z1), (x0, y1, z1)]),
        quad([(x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)]),
    ]
    if bottom:
        sides.append(quad([(x0, y0, z0), (x0, y1, z0), (x1, y1, z0), (x1, y0, z0)]))
    return trimesh.util.concatenate(sides)


ROOM = open_box((-HALF, -HALF, 0.0), (HALF, HALF, HEIGHT), bottom=True)
PILLAR = trimesh.util.concatenate(
    [  # the four sides of a full-height pillar
        quad([(-0.15, 0.05, 0), (0.15, 0.05, 0), (0.15, 0.05, HEIGHT), (-0.15, 0.05, HEIGHT)]),
        quad([(0.15, 0.05, 0), (0.15, 0.35, 0), (0.15, 0.35, HEIGHT), (0.15, 0.05, HEIGHT)]),
        quad([(0.15, 0.35, 0), (-0.15, 0.35, 0), (-0.15, 0.35, HEIGHT), (0.15, 0.35, HEIGHT)]),
        quad([(-0.15, 0.35, 0), (-0.15, 0.05, 0), (-0.15, 0.05, HEIGHT), (-0.15, 0.35, HEIGHT)]),
    ]
)
HIDDEN = open_box((-0.1, 0.4, 0.0), (0.1, 0.6, 0.3))  # in the pillar's shadow for every real camera
BEHIND = quad(
    [(HALF + 0.1, -HALF, 0.0), (HALF + 0.1, HALF, 0.0), (HALF + 0.1, HALF, HEIGHT), (HALF + 0.1, -HALF, HEIGHT)]
)
FLOATER = quad([(-0.1, 0.4, 0.45), (0.1, 0.4, 0.45), (0.1, 0.6, 0.45), (-0.1, 0.6, 0.45)])  # in the shadow too
SHIFT = np.array([0.03, -0.02, 0.01])


POSES = np.stack(
    [
        look_at(np.array([x, -0.9, z]), (0.6 * (-1) ** i, HALF, 0.8))
        for i, (x, z) in enumerate((x, z) for x in np.linspace(-0.3, 0.3, 4) for z in (0.9, 1.5))
    ]
)
VIRTUAL = look_at(np.array([0.9, 0.9, 1.7]), (0.0, 0.5, 0.15))[None]  # sees the shadowed box from above


def fine(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    v, f = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=EDGE)
    return trimesh.Trimesh(v, f, process=False)


# -- the reference, re-implemented from its description ------------------------------------------------------
def ref_depth(tris: np.ndarray, c2w: np.ndarray, offset: float, near: float = 0.01, far: float = 10.0) -> np.ndarray:
    """[H, W] camera z of the nearest of the world triangles ``tris`` [T, 3, 3] on the ray through each pixel at
    (i + offset, j + offset), 0 where none (pyrender's background); both sides count (Moeller-Trumbore)."""
    w2c = np.linalg.inv(c2w)
    cam = tris @ w2c[:3, :3].T + w2c[:3, 3]  # [T, 3, 3]
    us, vs = np.meshgrid(np.arange(K.width) + offset, np.arange(K.height) + offset)
    d = np.stack([(us - K.cx) / K.fx, (vs - K.cy) / K.fy, np.ones_like(us)], -1).reshape(-1, 1, 3)  # [P, 1, 3]
    a, e1, e2 = cam[None, :, 0], cam[None, :, 1] - cam[None, :, 0], cam[None, :, 2] - cam[None, :, 0]  # [1, T, 3]
    p = np.cross(d, e2)  # [P, T, 3]
    det = (e1 * p).sum(-1)  # [P, T]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        s = -a  # ray origin (camera centre) minus the first corner
        b1 = (s * p).sum(-1) * inv
        q = np.cross(s, e1)
        b2 = (d * q).sum(-1) * inv
        t = (e2 * q).sum(-1) * inv  # the ray's z component is 1, so t is the camera z
    hit = (np.abs(det) > 1e-12) & (b1 >= 0) & (b2 >= 0) & (b1 + b2 <= 1) & (t >= near) & (t <= far)
    z = np.where(hit, t, np.inf).min(axis=1)
    return np.where(np.isfinite(z), z, 0.0).reshape(K.height, K.width)


def ref_cull(
    mesh: trimesh.Trimesh, surface: trimesh.Trimesh, poses: np.ndarray, virtual: np.ndarray, eps: float = 0.03
) -> trimesh.Trimesh:
    """neural_slam_eval's cull_one_mesh of ``mesh`` (``surface``: the same surface, fewer faces, to render)."""
    kmat = np.array([[K.fx, 0, K.cx], [0, K.fy, K.cy], [0, 0, 1.0]])
    pts = np.asarray(mesh.vertices)
    in_frustum, observed = np.zeros(len(pts)), np.zeros(len(pts))
    for i, c2w in enumerate(np.concatenate([poses, virtual])):
        depth = ref_depth(surface.triangles, c2w, offset=0.5)  # OpenGL samples at pixel centres
        w2c = np.linalg.inv(c2w)
        uvz = (kmat @ (w2c[:3, :3] @ pts.T + w2c[:3, 3:])).T  # [V, 3]
        pz = uvz[:, 2] + 1e-8
        px, py = uvz[:, 0] / pz, uvz[:, 1] / pz
        frustum = (0 <= px) & (px <= K.width - 1) & (0 <= py) & (py <= K.height - 1) & (pz > 0)
        u = np.clip(px, 0, K.width - 1).astype(np.int32)
        v = np.clip(py, 0, K.height - 1).astype(np.int32)
        observed += frustum & (pz < depth[v, u] + eps)
        if i < len(poses):  # virtual cameras add observations, not frusta
            in_frustum += frustum
    f = mesh.faces
    keep = (in_frustum[f] > 0).any(axis=1) & (observed[f] > 0).any(axis=1)
    out = trimesh.Trimesh(mesh.vertices, f[keep], process=False)
    out.remove_unreferenced_vertices()
    return out


def ref_metrics(rec: trimesh.Trimesh, gt: trimesh.Trimesh, seed: int, n: int = 200_000) -> dict:
    """eval_recon.py's calc_3d_metric (accuracy, completion, completion ratio at 5 cm), without alignment."""
    rec_pts = trimesh.sample.sample_surface(rec, n, seed=seed)[0]
    gt_pts = trimesh.sample.sample_surface(gt, n, seed=seed + 1)[0]
    tree = lambda pts: cKDTree(pts, balanced_tree=False, compact_nodes=False)  # noqa: E731  (same answers, faster)
    acc = tree(gt_pts).query(rec_pts, workers=-1)[0]
    comp = tree(rec_pts).query(gt_pts, workers=-1)[0]
    return {
        "artifacts_cm": acc.mean() * 100,
        "holes_cm": comp.mean() * 100,
        "completion_ratio": (comp < 0.05).mean() * 100,
    }


# -- fixtures -------------------------------------------------------------------------------------------------
class TinyRoom(RGBDDataset):
    """The scene as a dataset: the eight cameras with depth ray-cast at pixel centres (the data convention)."""

    name = "tiny-room"

    def __init__(self) -> None:
        self.gt = trimesh.util.concatenate([ROOM, PILLAR, HIDDEN])
        self.depths = [ref_depth(self.gt.triangles, p, offset=0.0).astype(np.float32) for p in POSES]

    def __len__(self) -> int:
        return len(POSES)

    def __getitem__(self, i: int) -> Frame:
        return Frame(i, np.zeros((K.height, K.width, 3), np.float32), self.depths[i], POSES[i].copy(), K)

    @property
    def intrinsics(self) -> Intrinsics:
        return K

    def poses(self) -> np.ndarray:
        return POSES.copy()

    @property
    def bounds(self) -> SceneBounds:
        return SceneBounds((-HALF - 0.2, -HALF - 0.2, -0.1), (HALF + 0.2, HALF + 0.2, HEIGHT + 0.1))

    def gt_mesh(self) -> trimesh.Trimesh:
        return self.gt.copy()


@pytest.fixture(scope="module")
def room() -> TinyRoom:
    return TinyRoom()


@pytest.fixture(scope="module")
def files(tmp_path_factory, room: TinyRoom) -> dict:
    """The dataset in Replica layout, the virtual camera folder, and the GT and reconstruction meshes as PLY
    (fine, as given to udon eval) with their coarse surfaces (for the reference's ray casting)."""
    root = tmp_path_factory.mktemp("eval")
    write_replica_layout(room, root / "scene")
    (root / "virtual").mkdir()
    for k, pose in enumerate(VIRTUAL):
        np.savetxt(root / "virtual" / f"{k}.txt", pose)
    gt = room.gt
    coarse = {
        "gt": gt,
        "behind_wall": trimesh.util.concatenate([gt, BEHIND]),
        "occluded": trimesh.util.concatenate([ROOM, PILLAR, FLOATER]),
        "shifted": gt.copy().apply_translation(SHIFT),
    }
    out = {"root": root, "coarse": coarse}
    for name, mesh in coarse.items():
        fine(mesh).export(root / f"{name}.ply")
        out[name] = root / f"{name}.ply"
    return out


def udon_eval(files: dict, name: str, *args: str) -> dict:
    """``udon eval`` of mesh ``name`` against the fine GT file (unless ``args`` give another --gt)."""
    out = files["root"] / f"{name}_{abs(hash(args))}.json"
    gt = () if "--gt" in args else ("--gt", str(files["gt"]))
    res = CliRunner().invoke(
        app, ["eval", str(files[name]), *gt, "--dataset", str(files["root"] / "scene"), "--out", str(out), *args]
    )
    assert res.exit_code == 0, res.output
    return json.loads(out.read_text())


# -- the target: udon eval under coslam == the reference --------------------------------------------------------
@pytest.mark.parametrize("name", ["behind_wall", "occluded", "shifted"])
def test_udon_eval_coslam_agrees_with_the_reference(files: dict, name: str) -> None:
    got = udon_eval(
        files, name, "--protocol", "coslam", "--virtual-cameras", str(files["root"] / "virtual"), "--cull-stride", "1"
    )
    load = lambda n: trimesh.load(files[n], process=False)  # noqa: E731  (the same files udon eval read)
    gt = ref_cull(load("gt"), files["coarse"]["gt"], POSES, VIRTUAL)
    rec = ref_cull(load(name), files["coarse"][name], POSES, VIRTUAL)
    want = ref_metrics(rec, gt, seed=7)
    assert got["protocol"] == "coslam" and got["n_samples"] == 200_000 and got["virtual_cameras"] == 1
    assert got["mesh_faces_scored"] == len(rec.faces) and got["gt_faces_scored"] == len(gt.faces)
    for key, tol in (("artifacts_cm", TOL_CM), ("holes_cm", TOL_CM), ("completion_ratio", TOL_POINTS)):
        assert got[key] == pytest.approx(want[key], abs=tol), (key, got[key], want[key])


def test_coslam_culls_behind_walls_and_shadows_unless_a_virtual_camera_looks(room: TinyRoom) -> None:
    rec = fine(trimesh.util.concatenate([ROOM, PILLAR, HIDDEN, BEHIND, FLOATER]))
    area = lambda m, part: kept_area(m, part)  # noqa: E731
    with_virtual = coslam_cull(rec, POSES, K, VIRTUAL)
    without = coslam_cull(rec, POSES, K)
    assert area(with_virtual, BEHIND) == 0.0 and area(without, BEHIND) == 0.0  # hidden behind the wall
    assert area(without, HIDDEN) == 0.0 and area(without, FLOATER) == 0.0  # the pillar's shadow
    assert area(with_virtual, HIDDEN) > 0.5 * HIDDEN.area and area(with_virtual, FLOATER) > 0.5 * FLOATER.area
    far_wall = quad([(-HALF, HALF, 0), (HALF, HALF, 0), (HALF, HALF, HEIGHT), (-HALF, HALF, HEIGHT)])
    assert area(without, far_wall) > 0.8 * far_wall.area  # what the cameras face stays
    near_wall = quad([(-HALF, -HALF, 0), (HALF, -HALF, 0), (HALF, -HALF, HEIGHT), (-HALF, -HALF, HEIGHT)])
    assert area(without, near_wall) == 0.0  # behind every camera
    # a virtual camera adds observations only: a surface outside every real frustum stays culled
    behind_cameras = look_at(np.array([0.0, 0.0, 1.0]), (0.0, -HALF, 1.0))[None]
    assert area(coslam_cull(rec, POSES, K, behind_cameras), near_wall) == 0.0


def distance_to(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """[N] distance from ``points`` [N, 3] to the nearest triangle of (a small) ``mesh``."""
    tris = np.repeat(mesh.triangles[None], len(points), axis=0).reshape(-1, 3, 3)  # [N T, 3, 3]
    near = trimesh.triangles.closest_point(tris, np.repeat(points, len(mesh.faces), axis=0))  # [N T, 3]
    return np.linalg.norm(near - np.repeat(points, len(mesh.faces), axis=0), axis=1).reshape(len(points), -1).min(1)


def kept_area(culled: trimesh.Trimesh, part: trimesh.Trimesh) -> float:
    """Area of ``culled``'s faces whose centres lie on ``part`` (within 1 mm)."""
    if len(culled.faces) == 0:
        return 0.0
    c = culled.triangles_center
    lo, hi = part.bounds
    idx = np.flatnonzero(np.all((c >= lo - 1e-3) & (c <= hi + 1e-3), axis=1))
    on = idx[distance_to(part, c[idx]) < 1e-3] if len(idx) else idx
    return float(culled.area_faces[on].sum())


def test_fast_keeps_a_surface_within_its_margin_behind_the_wall(room: TinyRoom) -> None:
    rec = fine(trimesh.util.concatenate([room.gt, BEHIND]))
    fast = Scorer(room, range(len(room)), EvalConfig(protocol="fast", cull_stride=1, n_samples=20_000))
    coslam = Scorer(
        room, range(len(room)), EvalConfig(protocol="coslam", cull_stride=1, virtual_cameras=0, n_samples=20_000)
    )
    assert kept_area(fast.cull(rec), BEHIND) > 0.3 * BEHIND.area  # 10 cm < 15 cm margin: observed for fast
    assert kept_area(coslam.cull(rec), BEHIND) == 0.0
    assert fast.metrics(fast.cull(rec))["artifacts_cm"] > coslam.metrics(coslam.cull(rec))["artifacts_cm"] + 0.5


def test_nice_slam_culls_by_frustum_hull_and_small_pieces(room: TinyRoom) -> None:
    scorer = Scorer(room, range(len(room)), EvalConfig(protocol="nice-slam", n_samples=20_000))
    gt = scorer.gt
    assert kept_area(gt, HIDDEN) == pytest.approx(HIDDEN.area, rel=1e-6)  # no occlusion test: the shadow stays
    blob = trimesh.creation.icosphere(subdivisions=2, radius=0.1).apply_translation((0.5, 0.5, 1.0))  # 0.13 m^2
    rec = trimesh.util.concatenate([fine(room.gt), fine(BEHIND), blob])
    culled = scorer.cull(rec)
    assert kept_area(culled, BEHIND) == 0.0  # 10 cm outside the room: outside the scene hull scaled by 1.02
    assert kept_area(culled, blob) == 0.0  # a free-floating piece under 0.2 m^2
    assert kept_area(culled, HIDDEN) == pytest.approx(HIDDEN.area, rel=1e-6)
    # strict image bounds, z in front: a vertex exactly on the image border is outside
    border = np.eye(4)
    tri = trimesh.Trimesh([[0.0, 0.0, 1.0], [-K.cx / K.fx, 0.0, 1.0], [0.0, -K.cy / K.fy, 1.0]], [[0, 1, 2]])
    assert len(frustum_cull(tri, border[None], K).faces) == 1  # the first corner is inside
    edge = trimesh.Trimesh([[-K.cx / K.fx, 0.0, 1.0], [-K.cx / K.fx, 0.1, 1.0], [-2.0, 0.0, 1.0]], [[0, 1, 2]])
    assert len(frustum_cull(edge, border[None], K).faces) == 0  # u = 0 or less at every corner


def test_scene_hull_and_components() -> None:
    hull = SceneHull(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], float), scale=1.02)
    assert hull.contains(np.array([[0.2, 0.2, 0.2], [1.005, 1.005, 1.005], [1.05, 1.05, 1.05]])).tolist() == [
        True,
        True,
        False,
    ]
    pieces = trimesh.util.concatenate(
        [
            fine(quad([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)])),
            quad([(3, 0, 0), (3.3, 0, 0), (3.3, 0.3, 0), (3, 0.3, 0)]),
        ]
    )
    pieces = trimesh.Trimesh(pieces.vertices, pieces.faces, process=False)  # vertices repeated per face
    keep = large_components(
        trimesh.Trimesh(
            pieces.vertices[pieces.faces.reshape(-1)], np.arange(3 * len(pieces.faces)).reshape(-1, 3), process=False
        )
    )
    assert keep[:-2].all() and not keep[-2:].any()  # merged by position, the 1 m^2 piece stays, 0.09 m^2 goes


def test_icp_recovers_a_rigid_motion_and_align_undoes_a_shift(files: dict) -> None:
    rng = np.random.default_rng(0)
    target = rng.random((3000, 3)) * [2.0, 1.0, 0.5]
    angle = math.radians(2.0)
    motion = np.eye(4)
    motion[:3, :3] = [[math.cos(angle), -math.sin(angle), 0], [math.sin(angle), math.cos(angle), 0], [0, 0, 1]]
    motion[:3, 3] = [0.02, -0.01, 0.015]
    source = target @ motion[:3, :3].T + motion[:3, 3]
    found = icp(source, target)
    assert np.allclose(found.transform, np.linalg.inv(motion), atol=1e-6) and found.fitness == 1.0
    common = ("--virtual-cameras", str(files["root"] / "virtual"), "--cull-stride", "1", "--samples", "20000")
    plain = udon_eval(files, "gt", *common)
    aligned = udon_eval(files, "shifted", "--align", *common)
    assert np.allclose(np.asarray(aligned["icp"]["transform"])[:3, 3], -SHIFT, atol=3e-3)
    assert aligned["artifacts_cm"] == pytest.approx(plain["artifacts_cm"], abs=0.1)


def test_virtual_cameras_are_placed_in_observed_free_space(room: TinyRoom, tmp_path) -> None:
    views = place_virtual_cameras(POSES, K, room.depths, room.bounds, n_positions=3)
    again = place_virtual_cameras(POSES, K, room.depths, room.bounds, n_positions=3)
    assert views.shape == (15, 4, 4) and np.array_equal(views, again)  # five views per position, deterministic
    rot = views[:, :3, :3]
    assert np.allclose(rot.transpose(0, 2, 1) @ rot, np.eye(3), atol=1e-9) and np.allclose(np.linalg.det(rot), 1)
    centres = views[::5, :3, 3]
    gap = distance_to(room.gt, centres)
    assert (gap >= CLEARANCE_M - 0.05).all()  # away from every surface (measured points are a sample of it)
    assert (np.abs(centres[:, :2]) < HALF).all() and (centres[:, 2] > 0).all() and (centres[:, 2] < HEIGHT).all()
    assert np.allclose(views[4::5, :3, 2], [0, 0, -1])  # the last view of each position looks straight down
    for k, pose in enumerate(views[:2]):
        np.savetxt(tmp_path / f"{k}.txt", pose)
    (tmp_path / "0.png").write_bytes(b"preview")  # neural_slam_eval's previews are ignored
    assert np.allclose(load_virtual_cameras(tmp_path), views[:2])
    with pytest.raises(DataError, match="does not exist"):
        load_virtual_cameras(tmp_path / "nope")
    (tmp_path / "2.txt").write_text("1 2 3")
    with pytest.raises(DataError, match="4 x 4"):
        load_virtual_cameras(tmp_path)


def test_eval_config_names_the_protocols() -> None:
    with pytest.raises(ConfigError, match="unknown evaluation protocol 'icp'; use one of: coslam, nice-slam, fast"):
        EvalConfig(protocol="icp")
    with pytest.raises(ConfigError, match="cull_stride"):
        EvalConfig(cull_stride=0)


def test_udon_eval_user_errors(files: dict, tmp_path) -> None:
    trimesh.PointCloud(np.eye(3)).export(tmp_path / "points.ply")
    cases = {
        "unknown evaluation protocol 'icp'": (str(files["gt"]), "--protocol", "icp"),
        "does not exist": (str(tmp_path / "missing.ply"),),
        "has no faces": (str(tmp_path / "points.ply"),),
        "GT mesh file": (str(files["gt"]), "--gt", str(tmp_path / "points.ply")),
    }
    for message, args in cases.items():
        res = CliRunner().invoke(app, ["eval", *args, "--dataset", str(files["root"] / "scene")])
        assert res.exit_code == 2, (message, res.output)
        lines = [line for line in res.output.splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith("error:") and message in lines[0], res.output


def test_udon_eval_smoke_with_the_dataset_gt_and_every_protocol(files: dict) -> None:
    """The dataset's own GT mesh (the Replica folder's mesh.ply), a table on stdout, the JSON fields."""
    culled = files["root"] / "culled"
    for protocol in ("coslam", "nice-slam", "fast"):
        out = files["root"] / f"smoke_{protocol}.json"
        res = CliRunner().invoke(
            app,
            [
                "eval",
                str(files["shifted"]),
                "--dataset",
                str(files["root"] / "scene"),
                "--protocol",
                protocol,
                "--samples",
                "5000",
                "--out",
                str(out),
                "--save-culled",
                str(culled / protocol),
            ],
        )
        assert res.exit_code == 0, res.output
        words = " ".join(res.output.split())
        assert f"Scored under the `{protocol}` protocol" in words and "shifted.ply" in words
        got = json.loads(out.read_text())
        assert got["protocol"] == protocol and got["n_samples"] == 5000 and got["gt"].endswith("(built in)")
        assert 1.0 < got["artifacts_cm"] < 6.0 and got["completion_ratio"] > 60.0  # 5000 samples: ~8 cm apart
    # a GT culled already (here: the one coslam just wrote) is scored as it is with --gt-culled
    first = json.loads((files["root"] / "smoke_coslam.json").read_text())
    again = udon_eval(
        files, "shifted", "--samples", "5000", "--gt", str(culled / "coslam" / "gt_culled.ply"), "--gt-culled"
    )
    assert (
        again["gt_faces_scored"]
        == first["gt_faces_scored"]
        == len(trimesh.load(culled / "coslam" / "gt_culled.ply").faces)
    )
    for key in ("artifacts_cm", "holes_cm", "completion_ratio"):
        assert again[key] == pytest.approx(first[key], abs=1e-6)


def test_bench_pools_the_std_over_agents_and_trials() -> None:
    """Two trials of three agents: mean and std over the six values, not over the two trial means."""
    trials = [[1.0, 2.0, 3.0], [5.0, 5.0, 5.0]]
    results = [
        {
            "group": "1%",
            "method": "udon",
            "metrics": {
                "per_agent": [{"artifacts_cm": a, "holes_cm": None, "completion_ratio": 90.0} for a in agents],
                "mean": {"artifacts_cm": sum(agents) / 3},
                "fused": {"completion_ratio": 90.0},
                "bytes_sent": 0,
                "messages_delivered": 0,
                "bytes_per_delivered_message": None,
            },
        }
        for agents in trials
    ]
    cell = summarize("table1", PROFILES["quick"], results)["1%|udon"]
    values = [a for agents in trials for a in agents]
    assert cell["trials"] == 2 and cell["maps"] == 6
    assert cell["artifacts_cm"]["mean"] == pytest.approx(np.mean(values))
    assert cell["artifacts_cm"]["std"] == pytest.approx(np.std(values))  # 1.61; the trial means' std: 1.50
    assert cell["holes_cm"] == {"mean": None, "std": None} and cell["completion_ratio"]["std"] == 0.0
    assert PROFILES["quick"].protocol == "fast" and PROFILES["cpu"].protocol == PROFILES["paper"].protocol == "coslam"
