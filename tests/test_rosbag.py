"""ROS bags as datasets: ROS 1 and ROS 2 bags written here with rosbags' writers (from the real 7-Scenes frames in
../shared and from a tiny synthetic room), tf chains, timestamp pairing, encodings, and bad input."""

from __future__ import annotations

import io
import os
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from udon_mesh.cli.data import app as data_app
from udon_mesh.cli.map import MapRunConfig
from udon_mesh.cli.map import run as map_run
from udon_mesh.config import GridConfig, MapConfig, MapperConfig
from udon_mesh.data import ros_messages as rm
from udon_mesh.data.images import DataWarning
from udon_mesh.data.registry import detect_kind, open_dataset
from udon_mesh.data.ros_cdr import cdr_types, decode, encode
from udon_mesh.data.rosbag import RosbagConfig, RosbagDataset
from udon_mesh.data.rosbag_writer import BagSink, BagWriteConfig, write_bag
from udon_mesh.data.synthetic import SyntheticRoom
from udon_mesh.data.tf_tree import TfTree
from udon_mesh.errors import DataError
from udon_mesh.evaluation.evaluate import EvalConfig

REPO = Path(__file__).resolve().parents[1]
REAL_7SCENES = REPO.parent / "shared" / "data" / "7scenes_redkitchen"
N_KITCHEN = 6  # frames of the real sequence made into bags (each bag ~13 MB in tmp)
ROS2 = get_typestore(Stores.ROS2_HUMBLE)
need_7scenes = pytest.mark.skipif(not REAL_7SCENES.is_dir(), reason=f"real 7-Scenes frames not found at {REAL_7SCENES}")


@pytest.fixture(scope="module")
def kitchen(tmp_path_factory) -> Path:
    """A 7-Scenes folder of the first frames of ../shared's redkitchen: symbolic links, the data is not copied."""
    folder = tmp_path_factory.mktemp("kitchen")
    names = ["camera-intrinsics.txt"] + [
        f"frame-{i:06d}.{e}" for i in range(N_KITCHEN) for e in ("color.jpg", "depth.png", "pose.txt")
    ]
    for name in names:
        os.symlink(REAL_7SCENES / name, folder / name)
    return folder


@pytest.fixture(scope="module")
def room(tmp_path_factory) -> SyntheticRoom:
    """A tiny synthetic room (6 frames of 32 x 24) for the pairing and bad-input bags."""
    return SyntheticRoom(n_frames=6, width=32, height=24, cache_dir=tmp_path_factory.mktemp("cache"))


def data(*args: str):
    return CliRunner().invoke(data_app, list(args), env={"COLUMNS": "200"})


# -- bags made from the real 7-Scenes frames ---------------------------------------------------------------------
@need_7scenes
@pytest.mark.parametrize(
    "cfg, name",
    [
        (BagWriteConfig(ros=1, colour="rgb8", depth="32FC1"), "kitchen.bag"),
        (BagWriteConfig(ros=2, storage="sqlite3", colour="png", depth="16UC1"), "kitchen_db3"),
        (BagWriteConfig(ros=2, storage="mcap", colour="bgr8", depth="32FC1"), "kitchen_mcap"),
    ],
)
def test_bag_of_7scenes_frames_reads_back_bit_identical(kitchen, tmp_path, cfg, name):
    folder = open_dataset(str(kitchen))
    bag = write_bag(folder, tmp_path / name, cfg=cfg)
    assert detect_kind(bag) == "rosbag"
    ds = open_dataset(str(bag))
    assert isinstance(ds, RosbagDataset) and len(ds) == len(folder) == N_KITCHEN
    assert ds.intrinsics == folder.intrinsics
    np.testing.assert_allclose(ds.poses(), folder.poses(), rtol=0, atol=1e-12)  # tf chain of 4 edges composed
    for i in range(N_KITCHEN):
        a, b = folder[i], ds[i]
        assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth, b.depth), f"frame {i} differs"
        assert b.depth.dtype == np.float32 and b.rgb.dtype == np.float32


@need_7scenes
def test_bag_of_7scenes_frames_maps_to_the_same_map(kitchen, tmp_path):
    """Same frames, same seed: `udon map` trains the same hash grid from the folder and from its bag."""
    bag = write_bag(open_dataset(str(kitchen)), tmp_path / "kitchen.bag")
    mc = MapConfig(grid=GridConfig(log2_table_size=12), mapper=MapperConfig(rays_per_step=256))
    maps = {}
    for name, path in (("folder", kitchen), ("bag", bag)):
        cfg = MapRunConfig(
            out=str(tmp_path / name), steps_per_frame=2, threads=1, map=mc, eval=EvalConfig(mesh_voxel=0.15)
        )
        map_run(cfg, open_dataset(str(path), downscale=8), progress=False)
        maps[name] = torch.load(tmp_path / name / "map.pt", weights_only=True)
    assert torch.equal(maps["folder"]["counters"], maps["bag"]["counters"])
    assert torch.equal(maps["folder"]["theta"], maps["bag"]["theta"])
    assert maps["bag"]["counters"].sum() > 0


def test_folder_poses_are_made_rigid():
    """A pose file's rotation is orthonormal only to ~1e-4: the dataset keeps its nearest rotation."""
    if not REAL_7SCENES.is_dir():
        pytest.skip(f"real 7-Scenes frames not found at {REAL_7SCENES}")
    ds = open_dataset(str(REAL_7SCENES))
    r = ds.poses()[:, :3, :3]
    raw = ds.source(0).c2w[:3, :3]
    assert np.abs(raw.T @ raw - np.eye(3)).max() > 1e-6  # the file's rotation is not quite one
    assert np.abs(np.einsum("nji,njk->nik", r, r) - np.eye(3)).max() < 1e-12
    assert np.abs(r[0] - raw).max() < 1e-3


# -- tf chains ----------------------------------------------------------------------------------------------------
def _pose(rotvec, t) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    m[:3, 3] = t
    return m


def test_tf_chain_composes_edges_and_inverts_those_walked_backwards():
    tree = TfTree()
    a, b, c = _pose([0.1, 0.2, 0.3], [1, 2, 3]), _pose([0, 0, 1.0], [0.5, 0, 0]), _pose([0.3, 0, 0], [0, 0, 0.2])
    for t in (0.0, 0.1, 0.2):
        tree.add("/world", "/base", t, a @ _pose([0, 0, t], [t, 0, 0]))  # moving
        tree.add("base", "arm", t, b)  # the same every time: static; "/base" and "base" are one frame
    tree.add("/cam", "/arm", 5.0, c, static=True)  # a child -> parent edge: walked backwards, inverted
    assert tree.path("world", "cam") == [("world", "base", True), ("base", "arm", True), ("cam", "arm", False)]
    poses, ok = tree.lookup("/world", "/cam", np.array([0.1, 0.13, 0.5]), tolerance=0.04)
    want = a @ _pose([0, 0, 0.1], [0.1, 0, 0]) @ b @ np.linalg.inv(c)
    np.testing.assert_allclose(poses[0], want, atol=1e-12)
    np.testing.assert_allclose(poses[1], want, atol=1e-12)  # nearest sample (0.1) within 0.04 s
    assert ok.tolist() == [True, True, False]  # 0.5 s is 0.3 s from the last moving sample
    assert tree.span("world", "cam") == (0.0, 0.2)
    assert tree.span("base", "cam") is None  # only static edges


def test_tf_errors_name_the_frames():
    tree = TfTree()
    tree.add("world", "kinect", 0.0, np.eye(4))
    tree.add("rig", "camera", 0.0, np.eye(4))
    with pytest.raises(ValueError, match="frame 'nowhere' is not in the tf tree .*camera, kinect, rig, world"):
        tree.path("world", "nowhere")
    with pytest.raises(ValueError, match="no chain of transforms links 'world' to 'camera'.*rig -> camera"):
        tree.path("world", "camera")


# -- message encodings --------------------------------------------------------------------------------------------
def _image(pixels, encoding, bigendian=False, pad=0):
    px = pixels.astype(pixels.dtype.newbyteorder(">" if bigendian else "<"))
    rows = px.reshape(px.shape[0], -1).view(np.uint8)
    rows = np.concatenate([rows, np.full((rows.shape[0], pad), 7, np.uint8)], axis=1)  # row padding
    return ROS2.types[rm.IMAGE](
        header=rm.header(ROS2, 0, "cam"),
        height=px.shape[0],
        width=px.shape[1],
        encoding=encoding,
        is_bigendian=int(bigendian),
        step=rows.shape[1],
        data=rows.reshape(-1),
    )


def test_colour_encodings_decode_to_rgb():
    rgb = np.random.default_rng(0).integers(0, 256, (3, 5, 3), dtype=np.uint8)
    assert np.array_equal(rm.colour_array(_image(rgb, "rgb8", pad=3)), rgb)
    assert np.array_equal(rm.colour_array(_image(rgb[..., ::-1].copy(), "bgr8")), rgb)
    rgba = np.concatenate([rgb, np.full((3, 5, 1), 9, np.uint8)], axis=2)
    assert np.array_equal(rm.colour_array(_image(rgba, "rgba8")), rgb)
    assert np.array_equal(rm.colour_array(_image(rgb[..., :1].copy(), "mono8")), np.repeat(rgb[..., :1], 3, axis=2))
    png = rm.compressed_message(ROS2, rgb, "png", 0, "cam")
    assert np.array_equal(rm.colour_array(png), rgb)
    with pytest.raises(ValueError, match="colour encoding 'yuv422' is not supported; use one of rgb8"):
        rm.colour_array(_image(rgb[..., :2].copy(), "yuv422"))


def test_depth_encodings_give_raw_values_and_units():
    mm = np.array([[0, 1000, 65535], [1234, 2, 3]], dtype=np.uint16)
    raw, scale = rm.depth_array(_image(mm, "16UC1", bigendian=True, pad=2))
    assert scale == 1000.0 and np.array_equal(raw, mm.astype(np.float32))
    metres = np.array([[np.nan, 1.5, 2.25]], dtype=np.float32)
    raw, scale = rm.depth_array(_image(metres, "32FC1"))
    assert scale == 1.0 and np.array_equal(raw, metres, equal_nan=True)
    buf = io.BytesIO()
    Image.fromarray(mm).save(buf, format="PNG")  # image_transport compressedDepth: 12-byte header, then PNG
    msg = ROS2.types[rm.COMPRESSED](
        header=rm.header(ROS2, 0, "cam"),
        format="16UC1; compressedDepth png",
        data=np.frombuffer(bytes(12) + buf.getvalue(), np.uint8),
    )
    raw, scale = rm.depth_array(msg)
    assert scale == 1000.0 and np.array_equal(raw, mm.astype(np.float32))
    with pytest.raises(ValueError, match="depth encoding '8UC1' is not supported"):
        rm.depth_array(_image(mm.astype(np.uint8), "8UC1"))


# -- timestamp pairing, pose topics, configuration ------------------------------------------------------------------
def test_pairing_follows_the_tum_tolerance(room, tmp_path):
    bag = write_bag(room, tmp_path / "late.bag", cfg=BagWriteConfig(fps=5.0, depth_offset_s=0.09))
    with pytest.raises(
        DataError,
        match=r"no colour image on /camera/rgb/image_color .* has a depth image on "
        r"/camera/depth/image .* within 0.08 s",
    ):
        RosbagDataset(bag)
    assert len(RosbagDataset(bag, time_tolerance=0.1)) == len(room)


def test_colour_frames_without_depth_are_skipped_with_a_warning(room, tmp_path):
    bag = tmp_path / "gap.bag"
    sink = BagSink(bag, BagWriteConfig())
    frame, intr = room[0], room.intrinsics
    with sink.writer:  # frame 0 at 1 s; a second colour image at 1.5 s has no depth image near it
        sink.write("/tf", rm.tf_message(sink.types, [("/world", "/openni_rgb_optical_frame", frame.c2w)], 10**9), 10**9)
        for stamp in (10**9, 15 * 10**8):
            sink.write(
                "/camera/rgb/camera_info",
                rm.camera_info_message(
                    sink.types, intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height, stamp, "c"
                ),
                stamp,
            )
            rgb = (frame.rgb * 255).astype(np.uint8)
            sink.write("/camera/rgb/image_color", rm.image_message(sink.types, rgb, "rgb8", stamp, "c"), stamp)
            if stamp == 10**9:
                sink.write("/camera/depth/image", rm.image_message(sink.types, frame.depth, "32FC1", stamp, "c"), stamp)
    with pytest.warns(DataWarning, match="1 of 2 colour images have no depth image or pose within 0.08 s"):
        ds = RosbagDataset(bag)
    assert len(ds) == 1 and np.array_equal(ds[0].depth, frame.depth)


@pytest.mark.parametrize("ros", [1, 2])
def test_poses_from_a_pose_topic_and_configured_topics(room, tmp_path, ros):
    topics = RosbagConfig(rgb="/cam/colour", depth="/cam/depth", camera_info="/cam/info", poses="/cam/pose")
    bag = write_bag(room, tmp_path / ("posed.bag" if ros == 1 else "posed"), cfg=BagWriteConfig(ros=ros), topics=topics)
    toml = tmp_path / "agents.toml"
    toml.write_text(
        f'[datasets.posed]\nkind = "rosbag"\npath = "{bag.name}"\n\n[datasets.posed.bag]\n'
        'rgb = "/cam/colour"\ndepth = "/cam/depth"\ncamera_info = "/cam/info"\nposes = "/cam/pose"\n'
    )
    ds = open_dataset("posed", config_path=toml)
    assert len(ds) == len(room) and ds.name == "posed"
    np.testing.assert_allclose(ds.poses(), room.poses(), atol=1e-12)
    assert np.array_equal(ds[3].depth, room[3].depth)


# -- bad input: one error line naming what is missing and what is there --------------------------------------------
@pytest.fixture(scope="module")
def plain_bag(room, tmp_path_factory) -> Path:
    return write_bag(room, tmp_path_factory.mktemp("bags") / "room.bag")


def _bag_without(
    room, path: Path, *, colour_encoding: str = "rgb8", camera_info: bool = True, pose_shift_s: float = 0.0
) -> Path:
    """A hand-written bag of the room's first 3 frames: another colour encoding, no camera info, or poses
    stamped ``pose_shift_s`` away from the images."""
    sink = BagSink(path, BagWriteConfig())
    with sink.writer:
        for i in range(3):
            frame, t = room[i], (100 + i) * 10**8
            t_pose = t + int(pose_shift_s * 1e9)
            sink.write(
                "/tf",
                rm.tf_message(sink.types, [("/world", "/openni_rgb_optical_frame", frame.c2w)], t_pose),
                min(t, t_pose),
            )
            rgb = (frame.rgb * 255).astype(np.uint8)
            rgb = rgb if colour_encoding == "rgb8" else rgb[..., :2].copy()
            sink.write("/camera/rgb/image_color", rm.image_message(sink.types, rgb, colour_encoding, t, "c"), t)
            sink.write("/camera/depth/image", rm.image_message(sink.types, frame.depth, "32FC1", t, "c"), t)
            if camera_info:
                intr = room.intrinsics
                sink.write(
                    "/camera/rgb/camera_info",
                    rm.camera_info_message(
                        sink.types, intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height, t, "c"
                    ),
                    t,
                )
    return path


def test_cli_info_and_preview_work_on_a_bag(plain_bag, tmp_path):
    res = data("info", str(plain_bag), "--agents", "2")
    assert res.exit_code == 0, res.output
    assert "RosbagDataset" in res.output and "32 x 24 px" in res.output
    res = data("preview", str(plain_bag), "--out", str(tmp_path / "p.png"), "--agents", "2")
    assert res.exit_code == 0, res.output
    assert (tmp_path / "p.png").stat().st_size > 0


def _one_error(res) -> str:
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), res.output
    return lines[0]


def test_unknown_topic_lists_the_bags_topics(plain_bag, tmp_path):
    toml = tmp_path / "agents.toml"
    toml.write_text(f'[datasets.b]\nkind = "rosbag"\npath = "{plain_bag}"\nbag = {{ depth = "/depth" }}\n')
    line = _one_error(data("info", "b", "--config", str(toml)))
    assert "has no topic /depth (the `depth` topic)" in line
    assert "/camera/depth/image (sensor_msgs/Image), /camera/rgb/camera_info (sensor_msgs/CameraInfo)" in line
    assert "/tf (tf/tfMessage)" in line


def test_bad_bags_are_one_error_line(room, tmp_path):
    line = _one_error(data("info", str(_bag_without(room, tmp_path / "yuv.bag", colour_encoding="yuv422"))))
    assert "colour topic /camera/rgb/image_color has encoding 'yuv422'; supported: rgb8, bgr8" in line
    line = _one_error(data("info", str(_bag_without(room, tmp_path / "noinfo.bag", camera_info=False))))
    assert "has no topic /camera/rgb/camera_info (the `camera_info` topic)" in line and "give `intrinsics`" in line
    line = _one_error(data("info", str(_bag_without(room, tmp_path / "late.bag", pose_shift_s=30.0))))
    assert "the poses (tf world -> openni_rgb_optical_frame, 40.000 .. 40.200 s) never overlap" in line
    assert "(10.000 .. 10.200 s) within 0.08 s" in line
    garbage = tmp_path / "garbage.bag"
    garbage.write_bytes(b"not a bag")
    assert "cannot read bag" in _one_error(data("info", str(garbage)))


def test_camera_info_can_be_replaced_by_intrinsics(room, tmp_path):
    bag = _bag_without(room, tmp_path / "noinfo.bag", camera_info=False)
    toml = tmp_path / "agents.toml"
    i = room.intrinsics
    toml.write_text(
        f'[datasets.b]\nkind = "rosbag"\npath = "{bag.name}"\n'
        f"intrinsics = {{ fx = {i.fx}, fy = {i.fy}, cx = {i.cx}, cy = {i.cy} }}\n"
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ds = open_dataset("b", config_path=toml)
    assert len(ds) == 3 and ds.intrinsics == i


def test_bag_keys_belong_to_rosbag_entries(tmp_path):
    toml = tmp_path / "agents.toml"
    toml.write_text('[datasets.x]\nkind = "tum"\npath = "."\nbag = { rgb = "/c" }\n')
    line = _one_error(data("info", "x", "--config", str(toml)))
    assert "`bag` (topics and frames) applies only to kind = 'rosbag'" in line


# -- CDR, the live stream's encoding -------------------------------------------------------------------------------
def test_cdr_round_trips_the_live_messages():
    rgb = np.random.default_rng(1).integers(0, 256, (4, 6, 3), dtype=np.uint8)
    pose = _pose([0.2, -0.1, 0.4], [1.0, 2.0, 3.0])
    T = cdr_types()
    image = rm.image_message(T, rgb, "rgb8", 5 * 10**9 + 7, "cam")
    back = decode(encode(image), rm.IMAGE)
    assert rm.stamp_ns(back.header) == 5 * 10**9 + 7 and np.array_equal(rm.colour_array(back), rgb)
    depth = rm.image_message(T, np.array([[1.5, np.nan]], np.float32), "32FC1", 0, "cam")
    assert np.array_equal(rm.depth_array(decode(encode(depth), rm.IMAGE))[0], [[1.5, np.nan]], equal_nan=True)
    info = rm.camera_info_message(T, 500.0, 501.0, 319.5, 239.5, 640, 480, 0, "cam")
    assert rm.camera_matrix(decode(encode(info), rm.CAMERA_INFO)) == (500.0, 501.0, 319.5, 239.5, 640, 480)
    posed = decode(encode(rm.pose_stamped_message(T, pose, 0, "world")), rm.POSE_TYPES[0])
    np.testing.assert_allclose(rm.pose_of(posed), pose, atol=1e-12)
    tf = decode(encode(rm.tf_message(T, [("world", "cam", pose)], 0)), rm.TF_TYPES[0])
    np.testing.assert_allclose(rm.transform_of(tf.transforms[0].transform), pose, atol=1e-12)
    with pytest.raises(ValueError, match="are not a CDR sensor_msgs/msg/Image"):
        decode(encode(image)[:20], rm.IMAGE)
    with pytest.raises(ValueError, match="not one of the live stream's"):
        decode(b"", "std_msgs/msg/String")
