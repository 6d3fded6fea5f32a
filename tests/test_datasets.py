"""Dataset loaders, the registry and `udon data`: tiny fixtures written here in every layout, plus real 7-Scenes."""

from __future__ import annotations

import importlib.util
import json
import re
import tomllib
import warnings
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from udon_mesh.cli.data import app
from udon_mesh.data.bounds import backproject
from udon_mesh.data.frame import Intrinsics
from udon_mesh.data.images import DataWarning, ImageOptions, IntrinsicsConfig
from udon_mesh.data.registry import DatasetEntry, detect_kind, load_dataset_entries, open_dataset
from udon_mesh.data.replica import ReplicaDataset
from udon_mesh.data.scannet import ScanNetDataset
from udon_mesh.data.sevenscenes import SevenScenesDataset
from udon_mesh.data.tum import TUM_INTRINSICS, TUMDataset
from udon_mesh.errors import ConfigError, DataError

REPO = Path(__file__).resolve().parents[1]
REAL_7SCENES = REPO.parent / "shared" / "data" / "7scenes_redkitchen"
HAVE_SYNTHETIC = importlib.util.find_spec("udon_mesh.data.synthetic") is not None
HAVE_REPLICA_WRITER = importlib.util.find_spec("udon_mesh.data.replica_writer") is not None

# ---------------------------------------------------------------------------------------------------------------
# A tiny analytic scene: the inside of a box room (z up), seen by pinhole cameras with OpenCV axes.

ROOM_LO = np.array([-2.0, -1.5, 0.0])
ROOM_HI = np.array([2.0, 1.5, 2.5])
W, H = 40, 30
INTR = Intrinsics(fx=30.0, fy=30.0, cx=19.5, cy=14.5, width=W, height=H)
N_FRAMES = 6
WALL_COLOURS = np.array([[0.8, 0.2, 0.2], [0.2, 0.8, 0.2], [0.2, 0.2, 0.8], [0.8, 0.8, 0.2], [0.2, 0.8, 0.8],
                         [0.6, 0.6, 0.6]])


def look_at(eye, target) -> np.ndarray:
    """[4, 4] camera-to-world, OpenCV axes (x right, y down, z forward), world z up."""
    f = np.asarray(target, float) - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([r, np.cross(f, r), f], axis=1)
    c2w[:3, 3] = eye
    return c2w


def room_poses(n: int = N_FRAMES) -> np.ndarray:
    """[n, 4, 4] cameras on a circle in the room, looking outwards at the walls."""
    out = []
    for k in range(n):
        a = 2 * np.pi * k / n
        eye = np.array([0.5 * np.cos(a), 0.4 * np.sin(a), 1.2 + 0.1 * np.sin(3 * a)])
        out.append(look_at(eye, eye + [np.cos(a + 0.4), np.sin(a + 0.4), -0.25]))
    return np.stack(out)


def render_room(c2w: np.ndarray, intr: Intrinsics = INTR) -> tuple[np.ndarray, np.ndarray]:
    """(rgb [H, W, 3] in [0, 1], depth [H, W] metres) of the box room."""
    v, u = np.mgrid[0 : intr.height, 0 : intr.width].astype(float)
    d_cam = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], -1)  # [H, W, 3]
    d = d_cam @ c2w[:3, :3].T  # [H, W, 3] world directions, z-depth 1
    o = c2w[:3, 3]
    with np.errstate(divide="ignore"):
        t = np.where(d > 0, (ROOM_HI - o) / d, (ROOM_LO - o) / d)  # [H, W, 3] hit distance per axis
    t[~np.isfinite(t)] = np.inf
    axis = t.argmin(-1)  # [H, W]
    depth = t.min(-1)
    side = np.take_along_axis(d, axis[..., None], -1)[..., 0] > 0
    rgb = WALL_COLOURS[2 * axis + side]  # [H, W, 3]
    rgb = rgb * (0.8 + 0.2 * ((u // 4 + v // 4) % 2))[..., None]  # checker texture
    return rgb.astype(np.float32), depth.astype(np.float32)


def wall_distance(points: np.ndarray) -> np.ndarray:
    """[N, 3] -> [N] distance to the nearest wall plane of the room (0 on the walls)."""
    return np.minimum(np.abs(points - ROOM_LO), np.abs(points - ROOM_HI)).min(axis=1)


def save_rgb(path: Path, rgb: np.ndarray, size: tuple[int, int] | None = None) -> None:
    im = Image.fromarray((np.clip(rgb, 0, 1) * 255).round().astype(np.uint8))
    (im.resize(size, Image.Resampling.BILINEAR) if size else im).save(path, quality=95)


def save_depth(path: Path, depth: np.ndarray, scale: float) -> None:
    Image.fromarray(np.round(depth * scale).astype(np.uint16)).save(path)


def pose_text(c2w: np.ndarray) -> str:
    return "\n".join(" ".join(f"{x:.9f}" for x in row) for row in c2w) + "\n"


# --- writers of each layout: frames are (rgb [H, W, 3], depth [H, W] metres, c2w [4, 4]) ------------------------


def room_frames(n: int = N_FRAMES) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    return [(*render_room(c2w), c2w) for c2w in room_poses(n)]


def write_replica(root: Path, frames, intr: Intrinsics = INTR) -> Path:
    (root / "results").mkdir(parents=True)
    lines = []
    for k, (rgb, depth, c2w) in enumerate(frames):
        save_rgb(root / "results" / f"frame{k:06d}.jpg", rgb)
        save_depth(root / "results" / f"depth{k:06d}.png", depth, 6553.5)
        lines.append(" ".join(f"{x:.9f}" for x in c2w.ravel()))
    (root / "traj.txt").write_text("\n".join(lines) + "\n")
    cam = {"w": intr.width, "h": intr.height, "fx": intr.fx, "fy": intr.fy, "cx": intr.cx, "cy": intr.cy,
           "scale": 6553.5}
    (root / "cam_params.json").write_text(json.dumps({"camera": cam}))
    return root


def write_scannet(root: Path, frames, intr: Intrinsics = INTR, depth_ext: str = "png") -> Path:
    for sub in ("color", "depth", "pose", "intrinsic"):
        (root / sub).mkdir(parents=True)
    for k, (rgb, depth, c2w) in enumerate(frames):
        size = (2 * intr.width, 2 * intr.height)  # SensReader colour is larger than depth
        save_rgb(root / "color" / f"{k}.jpg", rgb, size=size)
        save_depth(root / "depth" / f"{k}.{depth_ext}", depth, 1000.0)
        (root / "pose" / f"{k}.txt").write_text(pose_text(c2w))
    k4 = np.eye(4)
    k4[:3, :3] = intr.matrix()
    (root / "intrinsic" / "intrinsic_depth.txt").write_text(pose_text(k4))
    return root


def write_tum(root: Path, frames, intr: Intrinsics = INTR) -> Path:
    """TUM layout (intrinsics are not stored: TUM has no intrinsics file)."""
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb_lines, depth_lines, gt_lines = ["# color images"], ["# depth maps"], ["# timestamp tx ty tz qx qy qz qw"]
    for k, (rgb, depth, c2w) in enumerate(frames):
        t = 1305031100.0 + k / 30.0
        save_rgb(root / "rgb" / f"{t:.6f}.png", rgb)
        save_depth(root / "depth" / f"{t + 0.012:.6f}.png", depth, 5000.0)
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + 0.012:.6f} depth/{t + 0.012:.6f}.png")
        q = Rotation.from_matrix(c2w[:3, :3]).as_quat()  # x y z w
        gt_lines.append(f"{t - 0.004:.4f} " + " ".join(f"{x:.9f}" for x in (*c2w[:3, 3], *q)))
    t_late = 1305031100.0 + len(frames) / 30.0 + 1.0  # a colour frame without depth or pose nearby
    save_rgb(root / "rgb" / f"{t_late:.6f}.png", frames[0][0])
    rgb_lines.append(f"{t_late:.6f} rgb/{t_late:.6f}.png")
    for name, lines in (("rgb.txt", rgb_lines), ("depth.txt", depth_lines), ("groundtruth.txt", gt_lines)):
        (root / name).write_text("\n".join(lines) + "\n")
    return root


def write_7scenes(root: Path, frames, intr: Intrinsics = INTR) -> Path:
    root.mkdir(parents=True)
    for k, (rgb, depth, c2w) in enumerate(frames):
        save_rgb(root / f"frame-{k:06d}.color.png", rgb)
        raw = np.round(depth * 1000.0).astype(np.uint16)
        raw[0, :5] = 65535  # Kinect "no depth"
        Image.fromarray(raw).save(root / f"frame-{k:06d}.depth.png")
        (root / f"frame-{k:06d}.pose.txt").write_text(pose_text(c2w))
    (root / "camera-intrinsics.txt").write_text(pose_text(intr.matrix()))
    return root


WRITERS = {"replica": write_replica, "scannet": write_scannet, "tum": write_tum, "7scenes": write_7scenes}
CLASSES = {"replica": ReplicaDataset, "scannet": ScanNetDataset, "tum": TUMDataset, "7scenes": SevenScenesDataset}
RGB_TOLERANCE = {"replica": 0.06, "scannet": 0.08, "tum": 0.01, "7scenes": 0.01}  # mean abs error (jpg, resize)


def make(tmp_path: Path, kind: str) -> Path:
    return WRITERS[kind](tmp_path / kind, room_frames())


# ---------------------------------------------------------------------------------------------------------------
# Every layout loads to the same frames.


@pytest.mark.parametrize("kind", sorted(WRITERS))
def test_every_layout_loads_the_room(tmp_path, kind):
    path = make(tmp_path, kind)
    assert detect_kind(path) == kind
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if kind == "tum":  # TUM has no intrinsics file: give them in agents.toml
            cfg = write_config(tmp_path, f'[datasets.desk]\nkind = "tum"\npath = "{path}"\n'
                                         "intrinsics = { fx = 30.0, fy = 30.0, cx = 19.5, cy = 14.5 }\n")
            ds = open_dataset("desk", config_path=cfg)
        else:
            ds = open_dataset(str(path))
    assert [w.category for w in caught] == ([DataWarning] if kind == "tum" else [])  # TUM: the unmatched frame
    assert isinstance(ds, CLASSES[kind])
    assert len(ds) == N_FRAMES
    assert ds.intrinsics == INTR
    poses = room_poses()
    np.testing.assert_allclose(ds.poses(), poses, atol=1e-6)
    for i in (0, 3, N_FRAMES - 1):
        f = ds[i]
        assert f.index == i
        assert f.rgb.shape == (H, W, 3) and f.rgb.dtype == np.float32
        assert f.depth.shape == (H, W) and f.depth.dtype == np.float32
        assert f.c2w.shape == (4, 4) and f.c2w.dtype == np.float64
        rgb, depth = render_room(poses[i])
        assert np.abs(f.rgb - rgb).mean() < RGB_TOLERANCE[kind]
        valid = f.depth > 0
        assert valid.mean() > 0.98
        np.testing.assert_allclose(f.depth[valid], depth[valid], atol=1e-3)
        assert wall_distance(backproject(f.depth, f.intrinsics, f.c2w)).max() < 5e-3


def test_7scenes_invalid_depth_value_is_missing(tmp_path):
    ds = SevenScenesDataset(make(tmp_path, "7scenes"))
    assert (ds[0].depth[0, :5] == 0).all() and (ds[0].depth[0, 5:] > 0).all()


def test_scannet_resizes_colour_and_accepts_pgm(tmp_path):
    ds = ScanNetDataset(write_scannet(tmp_path / "s", room_frames(), depth_ext="pgm"))
    f = ds[2]
    assert f.rgb.shape == (H, W, 3)
    assert wall_distance(backproject(f.depth, f.intrinsics, f.c2w)).max() < 5e-3


def test_scannet_skips_inf_poses_with_a_warning(tmp_path):
    root = make(tmp_path, "scannet")
    (root / "pose" / "2.txt").write_text(pose_text(np.full((4, 4), -np.inf)))
    (root / "pose" / "4.txt").write_text(pose_text(np.full((4, 4), -np.inf)))
    with pytest.warns(DataWarning, match=r"skipped 2 of 6 frames .*2\.txt.*non-finite"):
        ds = ScanNetDataset(root)
    assert len(ds) == 4
    np.testing.assert_allclose(ds.poses(), room_poses()[[0, 1, 3, 5]], atol=1e-6)
    assert ds[2].index == 2  # positions after skipping
    np.testing.assert_allclose(ds[2].c2w, room_poses()[3], atol=1e-6)


def test_downscale_resizes_images_and_intrinsics_together(tmp_path):
    ds = open_dataset(str(make(tmp_path, "7scenes")), downscale=2)
    assert ds.intrinsics == INTR.scaled(2)
    f = ds[1]
    assert f.rgb.shape == (H // 2, W // 2, 3) and f.depth.shape == (H // 2, W // 2)
    err = wall_distance(backproject(f.depth, f.intrinsics, f.c2w))
    assert (f.depth > 0).mean() > 0.98
    assert np.median(err) < 1e-3  # plain nearest-neighbour depth would sit half an old pixel off: ~8 mm here
    assert err.max() < 0.03  # edges keep the nearest old pixel: within half an old pixel (1/60 rad at 1.5 m)


def test_crop_edge_crops_images_and_shifts_principal_point(tmp_path):
    ds = SevenScenesDataset(make(tmp_path, "7scenes"), options=ImageOptions(crop_edge=3, downscale=2))
    cropped = Intrinsics(INTR.fx, INTR.fy, INTR.cx - 3, INTR.cy - 3, W - 6, H - 6)
    assert ds.intrinsics == cropped.scaled(2)
    f = ds[4]
    assert f.depth.shape == (ds.intrinsics.height, ds.intrinsics.width)
    assert np.median(wall_distance(backproject(f.depth, f.intrinsics, f.c2w))) < 1e-3


def test_bounds_from_depth_cover_the_room(tmp_path):
    ds = SevenScenesDataset(make(tmp_path, "7scenes"), options=ImageOptions(bounds_margin=0.1))
    b = ds.bounds.as_array()
    assert (b[0] >= ROOM_LO - 0.1 - 1e-3).all() and (b[1] <= ROOM_HI + 0.1 + 1e-3).all()
    # the cameras look at all four walls and the floor, so the box reaches them
    np.testing.assert_allclose(b[0, :2], ROOM_LO[:2] - 0.1, atol=0.05)
    np.testing.assert_allclose(b[1, :2], ROOM_HI[:2] - [0.0, 0.0] + 0.1, atol=0.05)
    centres = ds.poses()[:, :3, 3]
    assert (centres > b[0]).all() and (centres < b[1]).all()


# ---------------------------------------------------------------------------------------------------------------
# Bad input: a DataError naming the file (or a warning where a frame can be skipped).


def test_missing_folder(tmp_path):
    with pytest.raises(DataError, match="does not exist"):
        ReplicaDataset(tmp_path / "nope")


def test_mismatched_counts_name_the_missing_frame(tmp_path):
    root = make(tmp_path, "7scenes")
    (root / "frame-000003.depth.png").unlink()
    with pytest.raises(DataError, match=r"mismatched counts \(6 colour, 5 depth, 6 pose\); frame 3 has no depth"):
        SevenScenesDataset(root)


def test_replica_traj_length_must_match(tmp_path):
    root = make(tmp_path, "replica")
    lines = (root / "traj.txt").read_text().splitlines()
    (root / "traj.txt").write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(DataError, match="traj.txt has 5 poses but results/ has 6 frames"):
        ReplicaDataset(root)


def test_truncated_image_names_the_file(tmp_path):
    root = make(tmp_path, "replica")
    jpg = root / "results" / "frame000001.jpg"
    jpg.write_bytes(jpg.read_bytes()[:200])
    ds = ReplicaDataset(root)  # frame 1 is not read when opening
    with pytest.raises(DataError, match=re.escape(str(jpg))):
        ds[1]


def test_garbage_depth_file_fails_when_opening(tmp_path):
    root = make(tmp_path, "7scenes")
    (root / "frame-000000.depth.png").write_bytes(b"not a png")
    with pytest.raises(DataError, match=r"frame-000000\.depth\.png"):
        SevenScenesDataset(root)


def test_wrong_depth_size_says_what_to_set(tmp_path):
    root = make(tmp_path, "7scenes")
    Image.fromarray(np.full((15, 20), 1500, np.uint16)).save(root / "frame-000001.depth.png")
    ds = SevenScenesDataset(root)
    with pytest.raises(DataError, match=r"000001\.depth\.png is 20x15 but the intrinsics are for 40x30.*intrinsics"):
        ds[1]


def test_colour_of_another_size_is_an_error_for_replica(tmp_path):
    root = make(tmp_path, "replica")
    save_rgb(root / "results" / "frame000004.jpg", np.zeros((H, W, 3)), size=(2 * W, 2 * H))
    with pytest.raises(DataError, match=r"frame000004\.jpg is 80x60 but depth image .* is 40x30"):
        ReplicaDataset(root)[4]


def test_nan_and_singular_poses_are_skipped_with_a_warning(tmp_path):
    root = make(tmp_path, "replica")
    lines = (root / "traj.txt").read_text().splitlines()
    lines[1] = " ".join(["nan"] * 16)
    lines[3] = " ".join(["0"] * 15 + ["1"])
    (root / "traj.txt").write_text("\n".join(lines) + "\n")
    with pytest.warns(DataWarning, match=r"skipped 2 of 6 frames .*traj\.txt line 2: .*NaN"):
        ds = ReplicaDataset(root)
    np.testing.assert_allclose(ds.poses(), room_poses()[[0, 2, 4, 5]], atol=1e-6)


def test_implausible_depth_scale_says_what_to_change(tmp_path):
    root = make(tmp_path, "7scenes")
    with pytest.raises(DataError, match=r"median depth is .* km with depth_scale 1 .*set `depth_scale`"):
        SevenScenesDataset(root, name="kitchen", options=ImageOptions(depth_scale=1.0))
    with pytest.raises(DataError, match=r"median depth is .* cm"):
        SevenScenesDataset(root, options=ImageOptions(depth_scale=1e5))


def test_tum_malformed_groundtruth_names_the_line(tmp_path):
    root = make(tmp_path, "tum")
    gt = root / "groundtruth.txt"
    gt.write_text(gt.read_text() + "1305031109.0 1 2 3\n")
    with pytest.raises(DataError, match=r"groundtruth\.txt line 8 has 4 fields"):
        TUMDataset(root)


def test_tum_skips_unmatched_colour_frames(tmp_path):
    with pytest.warns(DataWarning, match="1 of 7 colour frames have no depth image or ground-truth pose"):
        ds = TUMDataset(make(tmp_path, "tum"), options=ImageOptions(IntrinsicsConfig(30.0, 30.0, 19.5, 14.5)))
    assert len(ds) == N_FRAMES and ds.intrinsics == INTR
    with pytest.raises(DataError, match="within 0.001 s"):
        TUMDataset(tmp_path / "tum", time_tolerance=0.001)


def test_tum_intrinsics_default_by_sensor_in_folder_name(tmp_path):
    root = write_tum(tmp_path / "rgbd_dataset_freiburg2_xyz", room_frames())
    with pytest.warns(DataWarning), pytest.raises(DataError, match=r"is 40x30 but the intrinsics are for 640x480"):
        TUMDataset(root)  # freiburg2 intrinsics are for 640x480 images
    assert TUM_INTRINSICS["freiburg2"].fx == 520.9


def test_scannet_without_intrinsics_says_where_to_give_them(tmp_path):
    root = make(tmp_path, "scannet")
    (root / "intrinsic" / "intrinsic_depth.txt").unlink()
    with pytest.raises(DataError, match=r"no intrinsic/intrinsic_depth\.txt.*set `intrinsics` in \[datasets\.sc\]"):
        ScanNetDataset(root, name="sc")
    ds = ScanNetDataset(root, options=ImageOptions(IntrinsicsConfig(30.0, 30.0, 19.5, 14.5)))
    assert ds.intrinsics == INTR


def test_replica_ground_truth_mesh_next_to_the_scene(tmp_path):
    root = make(tmp_path, "replica")
    assert ReplicaDataset(root).gt_mesh() is None
    trimesh.creation.box(extents=ROOM_HI - ROOM_LO).export(tmp_path / "replica_mesh.ply")  # NICE-SLAM: ../room0_mesh.ply
    mesh = ReplicaDataset(root).gt_mesh()
    np.testing.assert_allclose(mesh.bounds, [-(ROOM_HI - ROOM_LO) / 2, (ROOM_HI - ROOM_LO) / 2])


def test_undetectable_layout(tmp_path):
    (tmp_path / "x").mkdir()
    with pytest.raises(DataError, match="pass --kind"):
        detect_kind(tmp_path / "x")


# ---------------------------------------------------------------------------------------------------------------
# agents.toml entries and the registry.


def write_config(tmp_path: Path, text: str) -> Path:
    cfg = tmp_path / "conf" / "agents.toml"
    cfg.parent.mkdir(parents=True, exist_ok=True)
    cfg.write_text(text)
    return cfg


def test_named_dataset_with_relative_path(tmp_path, monkeypatch):
    make(tmp_path / "conf" / "data", "replica")
    cfg = write_config(tmp_path, """
[datasets.room]
kind = "replica"
path = "data/replica"
downscale = 2
bounds = [[-3, -2, -0.5], [3, 2, 3]]
""")
    monkeypatch.chdir(tmp_path)  # relative to agents.toml, not to the working directory
    ds = open_dataset("room", config_path=cfg)
    assert isinstance(ds, ReplicaDataset) and ds.name == "room" and len(ds) == N_FRAMES
    assert ds.intrinsics == INTR.scaled(2)
    assert ds.bounds.lo == (-3.0, -2.0, -0.5) and ds.bounds.hi == (3.0, 2.0, 3.0)
    assert open_dataset("room", config_path=cfg, downscale=1).intrinsics == INTR


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ('kind = "replica"\npath = "x"\ndepth_scal = 1000', r"unknown key 'datasets\.d\.depth_scal'"),
        ('kind = "replica"\npath = "x"\ncrop_edge = "10"', r"'datasets\.d\.crop_edge' must be an integer"),
        ('kind = "scannet"', r"'datasets\.d'.*needs `path`"),
        ('kind = "scanet"\npath = "x"', r"unknown kind 'scanet'"),
        ('kind = "replica"\npath = "x"\nbounds = [[0, 1], [0, 1], [0, 1]]', r"transpose"),
        ('kind = "synthetic-room"\npath = "x"', r"`path` does not apply to kind = 'synthetic-room'"),
        ('kind = "replica"\npath = "x"\nseed = 3', r"`seed` applies only to kind = 'synthetic-room'"),
        ('kind = "replica"\npath = "x"\nintrinsics = { fx = 600.0, fy = 600.0 }', r"datasets\.d\.intrinsics"),
        ('kind = "tum"\npath = "x"\nmesh = "m.ply"', r"`mesh` applies only to kinds replica, scannet"),
    ],
)
def test_bad_entries_name_key_and_file(tmp_path, body, message):
    cfg = write_config(tmp_path, f"[datasets.d]\n{body}\n")
    with pytest.raises(ConfigError, match=message) as err:
        open_dataset("d", config_path=cfg)
    assert str(cfg) in str(err.value)


def test_missing_path_names_key_file_and_resolved_folder(tmp_path):
    cfg = write_config(tmp_path, '[datasets.scene0000]\nkind = "scannet"\npath = "data/scannet/scene0000_00"\n')
    with pytest.raises(DataError, match=r"agents\.toml: 'datasets\.scene0000\.path' = 'data/scannet/scene0000_00' "
                                        r"does not exist \(resolved to .*conf/data/scannet/scene0000_00\)"):
        open_dataset("scene0000", config_path=cfg)


def test_unknown_name_lists_the_known_ones(tmp_path):
    cfg = write_config(tmp_path, '[datasets.fr1_desk]\nkind = "tum"\npath = "x"\n')
    with pytest.raises(DataError, match=r"neither a dataset name .* known names: fr1_desk, synthetic-room"):
        open_dataset("scene0000", config_path=cfg)


def test_kind_option_must_agree_with_the_entry(tmp_path):
    make(tmp_path / "conf", "tum")
    cfg = write_config(tmp_path, '[datasets.desk]\nkind = "tum"\npath = "tum"\n')
    with pytest.raises(ConfigError, match="has kind = 'tum', but --kind replica"):
        open_dataset("desk", config_path=cfg, kind="replica")


def test_path_with_explicit_kind(tmp_path):
    root = make(tmp_path, "7scenes")
    assert isinstance(open_dataset(str(root), kind="7scenes"), SevenScenesDataset)
    with pytest.raises(DataError, match="has no results/ folder"):
        open_dataset(str(root), kind="replica")


def _uncommented_examples(text: str) -> str:
    """The commented [datasets.*] examples of agents.toml, uncommented."""
    keep = [line[2:] for line in text.splitlines() if re.match(r"^# (\[datasets\.[\w-]+\]|[a-z_]+ = .+)$", line)]
    return "\n".join(keep) + "\n"


def test_shipped_agents_toml_and_its_examples_parse():
    text = (REPO / "agents.toml").read_text()
    entries = load_dataset_entries(tomllib.loads(text), REPO / "agents.toml")
    assert entries["synthetic-room"] == DatasetEntry(kind="synthetic-room")
    examples = load_dataset_entries(tomllib.loads(_uncommented_examples(text)), REPO / "agents.toml")
    assert {n: e.kind for n, e in examples.items()} == {"scene0000": "scannet", "room1": "replica", "fr1_desk": "tum"}
    assert examples["scene0000"].scene_bounds().hi == (8.6, 8.9, 3.3)


# ---------------------------------------------------------------------------------------------------------------
# The synthetic room through the same interface (skipped until udon_mesh.data.synthetic lands).


@pytest.mark.skipif(not HAVE_SYNTHETIC, reason="udon_mesh.data.synthetic (SyntheticRoom) is not in the tree yet")
def test_synthetic_room_opens_without_config(tmp_path):
    opts = {"n_frames": 6, "width": 40, "height": 30, "cache_dir": tmp_path}
    ds = open_dataset("synthetic-room", synthetic_kwargs=opts)
    assert ds.name == "synthetic-room" and len(ds) == 6 and ds.intrinsics.width == 40
    f = ds[3]
    assert f.rgb.shape == (30, 40, 3) and f.depth.shape == (30, 40)
    small = open_dataset("synthetic-room", downscale=2, synthetic_kwargs=opts)
    assert (small.intrinsics.width, small.intrinsics.height) == (20, 15)


@pytest.mark.skipif(not HAVE_SYNTHETIC, reason="udon_mesh.data.synthetic (SyntheticRoom) is not in the tree yet")
def test_named_synthetic_variant(tmp_path):
    cfg = write_config(tmp_path, '[datasets.small-room]\nkind = "synthetic-room"\nseed = 3\nsize = [4.0, 3.5, 2.5]\n'
                                 "n_frames = 5\nwidth = 32\nheight = 24\n")
    ds = open_dataset("small-room", config_path=cfg, synthetic_kwargs={"cache_dir": tmp_path})
    assert ds.name == "small-room" and len(ds) == 5 and ds.intrinsics.width == 32
    assert ds.seed == 3 and ds.size == (4.0, 3.5, 2.5)


@pytest.mark.skipif(not HAVE_SYNTHETIC, reason="udon_mesh.data.synthetic (SyntheticRoom) is not in the tree yet")
@pytest.mark.parametrize("kind", sorted(WRITERS))
def test_synthetic_room_saved_in_every_layout(tmp_path, kind):
    from udon_mesh.data.synthetic import SyntheticRoom

    room = SyntheticRoom(n_frames=4, width=40, height=30, cache_dir=tmp_path / "cache")
    k = room.intrinsics
    root = WRITERS[kind](tmp_path / kind, [(f.rgb, f.depth, f.c2w) for f in room], k)
    options = ImageOptions(IntrinsicsConfig(k.fx, k.fy, k.cx, k.cy)) if kind == "tum" else ImageOptions()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWarning)  # TUM: the fixture's unmatched colour frame
        ds = CLASSES[kind](root, options=options)
    assert len(ds) == 4 and ds.intrinsics == k
    np.testing.assert_allclose(ds.poses(), room.poses(), atol=1e-6)
    for i in (0, 3):
        a, b = ds[i], room[i]
        both = (a.depth > 0) & (b.depth > 0)
        assert both.mean() > 0.95
        np.testing.assert_allclose(a.depth[both], b.depth[both], atol=1e-3)  # mm quantisation
        assert np.abs(a.rgb - b.rgb).mean() < RGB_TOLERANCE[kind]


@pytest.mark.skipif(not (HAVE_SYNTHETIC and HAVE_REPLICA_WRITER),
                    reason="udon_mesh.data.synthetic / replica_writer are not in the tree yet")
def test_synthetic_room_saved_as_replica_round_trips(tmp_path):
    from udon_mesh.data.replica_writer import write_replica_layout
    from udon_mesh.data.synthetic import SyntheticRoom

    room = SyntheticRoom(n_frames=5, width=40, height=30, cache_dir=tmp_path / "cache")
    write_replica_layout(room, tmp_path / "room")
    ds = open_dataset(str(tmp_path / "room"))
    assert isinstance(ds, ReplicaDataset) and len(ds) == 5
    assert ds.intrinsics == room.intrinsics
    np.testing.assert_allclose(ds.poses(), room.poses(), atol=1e-6)
    for i in (0, 4):
        a, b = ds[i], room[i]
        np.testing.assert_allclose(a.depth, b.depth, atol=2.0 / 6553.5)
        assert np.abs(a.rgb - b.rgb).mean() < 0.05
    assert len(ds.gt_mesh().faces) == len(room.gt_mesh().faces)  # the writer's mesh.ply is found


# ---------------------------------------------------------------------------------------------------------------
# Real data: 150 Kinect frames of 7-Scenes redkitchen.


@pytest.mark.skipif(not REAL_7SCENES.is_dir(), reason=f"real 7-Scenes frames not found at {REAL_7SCENES}")
def test_real_7scenes_redkitchen():
    ds = open_dataset(str(REAL_7SCENES))
    assert isinstance(ds, SevenScenesDataset)
    assert len(ds) == 150 and ds.poses().shape == (150, 4, 4)
    assert ds.intrinsics == Intrinsics(585.0, 585.0, 320.0, 240.0, 640, 480)
    f0, f10 = ds[0], ds[10]
    assert 0.5 < np.median(f0.depth[f0.depth > 0]) < 4.0
    a = backproject(f0.depth, f0.intrinsics, f0.c2w, pixel_stride=2)
    b = backproject(f10.depth, f10.intrinsics, f10.c2w, pixel_stride=2)
    dist, _ = cKDTree(a).query(b)
    assert np.median(dist) < 0.05


# ---------------------------------------------------------------------------------------------------------------
# `udon data` CLI.

runner = CliRunner()


def test_cli_info_prints_counts_bounds_and_split(tmp_path):
    root = make(tmp_path, "7scenes")
    res = runner.invoke(app, ["info", str(root), "--agents", "2", "--stride", "2"])
    assert res.exit_code == 0, res.output
    assert re.search(r"frames\s+│ 6\b", res.output)
    assert "40 x 30 px" in res.output and "bounds" in res.output and "depth" in res.output
    assert re.search(r"│\s+0 │\s+2 │\s+0 │\s+2 │", res.output)  # agent 0: frames 0, 2
    assert re.search(r"│\s+1 │\s+2 │\s+3 │\s+5 │", res.output)  # agent 1: frames 3, 5


def test_cli_preview_writes_a_png(tmp_path):
    root = make(tmp_path, "7scenes")
    out = tmp_path / "preview.png"
    res = runner.invoke(app, ["preview", str(root), "--out", str(out), "--ranges", "0:3,2:6", "--agents", "2"])
    assert res.exit_code == 0, res.output
    with Image.open(out) as im:
        assert im.size[0] > 400 and im.size[1] > 200


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["info", "no/such/folder"], "neither a dataset name"),
        (["info", "{root}", "--agents", "7"], "too few to give each of 7 agents"),
        (["info", "{root}", "--ranges", "0:3,x"], "START:END"),
        (["info", "{root}", "--ranges", "0:3,3:9", "--agents", "2"], "ends after the last frame"),
        (["info", "{root}", "--kind", "scannet"], "has no color/ folder"),
        (["preview", "{root}", "--out", "{root}/missing/p.png"], "does not exist"),
    ],
)
def test_cli_bad_input_is_one_error_line(tmp_path, args, message):
    root = make(tmp_path, "7scenes")
    res = runner.invoke(app, [a.format(root=root) for a in args])
    assert res.exit_code == 2, res.output
    assert "error:" in res.output and message in res.output
    assert "Traceback" not in res.output
