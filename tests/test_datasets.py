"""Dataset loaders, the registry and `udon data`: tiny fixtures written here in every layout, plus real 7-Scenes."""

from __future__ import annotations

import re
import warnings

import numpy as np
import pytest
import trimesh
from PIL import Image
from room_layouts import (
    CLASSES,
    INTR,
    N_FRAMES,
    RGB_TOLERANCE,
    ROOM_HI,
    ROOM_LO,
    WRITERS,
    H,
    W,
    make,
    pose_text,
    render_room,
    room_frames,
    room_poses,
    save_rgb,
    wall_distance,
    write_config,
    write_scannet,
    write_tum,
)

from udon_mesh.data.bounds import backproject
from udon_mesh.data.frame import Intrinsics
from udon_mesh.data.images import DataWarning, ImageOptions, IntrinsicsConfig
from udon_mesh.data.registry import detect_kind, open_dataset
from udon_mesh.data.replica import ReplicaDataset
from udon_mesh.data.scannet import ScanNetDataset
from udon_mesh.data.sevenscenes import SevenScenesDataset
from udon_mesh.data.tum import TUM_INTRINSICS, TUMDataset
from udon_mesh.errors import DataError


@pytest.mark.parametrize("kind", sorted(WRITERS))
def test_every_layout_loads_the_room(tmp_path, kind):
    path = make(tmp_path, kind)
    assert detect_kind(path) == kind
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if kind == "tum":  # TUM has no intrinsics file: give them in agents.toml
            cfg = write_config(
                tmp_path,
                f'[datasets.desk]\nkind = "tum"\npath = "{path}"\n'
                "intrinsics = { fx = 30.0, fy = 30.0, cx = 19.5, cy = 14.5 }\n",
            )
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
    trimesh.creation.box(extents=ROOM_HI - ROOM_LO).export(
        tmp_path / "replica_mesh.ply"
    )  # NICE-SLAM: ../room0_mesh.ply
    mesh = ReplicaDataset(root).gt_mesh()
    np.testing.assert_allclose(mesh.bounds, [-(ROOM_HI - ROOM_LO) / 2, (ROOM_HI - ROOM_LO) / 2])


def test_undetectable_layout(tmp_path):
    (tmp_path / "x").mkdir()
    with pytest.raises(DataError, match="pass --kind"):
        detect_kind(tmp_path / "x")


# ---------------------------------------------------------------------------------------------------------------
# agents.toml entries and the registry.
