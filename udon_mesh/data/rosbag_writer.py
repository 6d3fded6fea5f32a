"""Write an RGB-D dataset as a TUM-style ROS bag (ROS 1 ``.bag``, or a ROS 2 sqlite3 / MCAP bag folder).

The bag holds what :class:`udon_mesh.data.rosbag.RosbagDataset` reads by default (the TUM RGB-D bags' topics):
colour, depth and camera info, and the poses as the tf chain ``/world -> /kinect`` (moving, the camera's pose
composed with the inverse of the fixed mounting) ``-> /openni_camera -> /openni_rgb_frame -> camera_frame``
(fixed: a small offset and the REP 103 body-to-optical rotation). ROS 1 bags republish the fixed transforms on
``/tf`` with every frame, as TUM's bags do; ROS 2 bags publish them once on ``/tf_static``. With ``poses`` set to
another topic the pose goes there as a PoseStamped instead.

Frame i is stamped ``start_s + i / fps``; depth and pose stamps are offset by a few milliseconds (TUM's sensors
are not synchronised either), well inside the 0.08 s pairing tolerance. Colour is written as uint8
(``round(255 * rgb)``, exact for 8-bit sources), depth as 32FC1 metres (missing = NaN, as in TUM's bags) or 16UC1
millimetres (``round(1000 * depth)``, exact for millimetre sources).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from udon_mesh.data import ros_messages as rm
from udon_mesh.data.frame import RGBDDataset
from udon_mesh.data.rosbag import TF_STATIC_TOPIC, TF_TOPIC, RosbagConfig
from udon_mesh.errors import ConfigError

STORAGES = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}
COLOURS = ("rgb8", "bgr8", "jpeg", "png")  # Image encodings, then CompressedImage formats
DEPTHS = ("32FC1", "16UC1")
_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # REP 103: optical axes in body axes


def _mount(rotation: np.ndarray | None = None, translation=(0.0, 0.0, 0.0)) -> np.ndarray:
    m = np.eye(4)
    if rotation is not None:
        m[:3, :3] = rotation
    m[:3, 3] = translation
    return m


# The fixed part of the TUM chain: (parent, child, pose of child in parent); the last child is the camera frame.
TUM_MOUNT = (
    ("/kinect", "/openni_camera", _mount(translation=(0.0, 0.0, 0.03))),
    ("/openni_camera", "/openni_rgb_frame", _mount(translation=(0.0, -0.0125, 0.0))),
    ("/openni_rgb_frame", None, _mount(_OPTICAL)),
)


@dataclass(frozen=True)
class BagWriteConfig:
    """How :func:`write_bag` encodes a dataset."""

    ros: int = 1  # 1: a ROS 1 .bag file; 2: a ROS 2 bag folder
    storage: str = "sqlite3"  # ROS 2 only: "sqlite3" (.db3) or "mcap"
    colour: str = "rgb8"  # "rgb8" | "bgr8" (sensor_msgs/Image) | "jpeg" | "png" (CompressedImage)
    depth: str = "32FC1"  # "32FC1" metres (TUM's bags) | "16UC1" millimetres
    fps: float = 30.0  # frame rate of the stamps (TUM: 30 Hz)
    start_s: float = 1305031102.0  # stamp of frame 0, seconds (a TUM freiburg1 time)
    depth_offset_s: float = 0.005  # depth stamped this much after its colour image
    pose_offset_s: float = -0.003  # pose stamped this much before its colour image

    def __post_init__(self) -> None:
        if self.ros not in (1, 2):
            raise ConfigError(f"ros must be 1 or 2, got {self.ros}")
        if self.storage not in STORAGES:
            raise ConfigError(f"storage must be one of {', '.join(STORAGES)}, got {self.storage!r}")
        if self.colour not in COLOURS:
            raise ConfigError(f"colour must be one of {', '.join(COLOURS)}, got {self.colour!r}")
        if self.depth not in DEPTHS:
            raise ConfigError(f"depth must be one of {', '.join(DEPTHS)}, got {self.depth!r}")
        if not self.fps > 0 or max(abs(self.depth_offset_s), abs(self.pose_offset_s)) * self.fps >= 0.5:
            raise ConfigError("fps must be > 0 and the stamp offsets less than half a frame apart")


class BagSink:
    """A bag being written (``with sink.writer:``): one connection per topic, messages serialised for its ROS
    version (``ros`` 1 or 2 of ``cfg``)."""

    def __init__(self, out: Path, cfg: BagWriteConfig):
        self.ros1 = cfg.ros == 1
        self.types = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        if self.ros1:  # ROS 1 tf's message, as in TUM's bags (the noetic store lacks tf messages)
            self.types.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", rm.TF_TYPES[1]))
        self.writer = Ros1Writer(out) if self.ros1 else Ros2Writer(out, version=9, storage_plugin=STORAGES[cfg.storage])
        self.conns: dict[str, object] = {}

    def write(self, topic: str, msg, stamp: int) -> None:
        kind = msg.__msgtype__
        if topic not in self.conns:
            self.conns[topic] = self.writer.add_connection(topic, kind, typestore=self.types)
        data = self.types.serialize_ros1(msg, kind) if self.ros1 else self.types.serialize_cdr(msg, kind)
        self.writer.write(self.conns[topic], stamp, data)


def write_bag(
    dataset: RGBDDataset,
    out: str | Path,
    frames: Sequence[int] | None = None,
    cfg: BagWriteConfig = BagWriteConfig(),
    topics: RosbagConfig = RosbagConfig(),
) -> Path:
    """Write ``frames`` of ``dataset`` (default: all) to the bag ``out`` (see the module docstring); returns it."""
    out = Path(out)
    if out.exists():
        raise ConfigError(f"{out} already exists; remove it or pick another name")
    frames = range(len(dataset)) if frames is None else frames
    mount = [(p, c or topics.camera_frame, m) for p, c, m in TUM_MOUNT]
    kinect_to_camera = np.linalg.multi_dot([m for _, _, m in mount])  # [4, 4] camera in /kinect
    intr = dataset.intrinsics
    sink = BagSink(out, cfg)
    with sink.writer:
        if topics.poses == TF_TOPIC and not sink.ros1:
            sink.write(TF_STATIC_TOPIC, rm.tf_message(sink.types, mount, _ns(cfg.start_s)), _ns(cfg.start_s))
        for n, i in enumerate(frames):
            frame = dataset[i]
            t = cfg.start_s + n / cfg.fps
            t_pose, t_depth = _ns(t + cfg.pose_offset_s), _ns(t + cfg.depth_offset_s)
            if topics.poses == TF_TOPIC:
                moving = [(topics.world_frame, "/kinect", frame.c2w @ np.linalg.inv(kinect_to_camera))]
                tf = rm.tf_message(sink.types, moving + (mount if sink.ros1 else []), t_pose)
                sink.write(TF_TOPIC, tf, t_pose)
            else:
                sink.write(
                    topics.poses, rm.pose_stamped_message(sink.types, frame.c2w, t_pose, topics.world_frame), t_pose
                )
            rgb = np.round(frame.rgb * 255.0).astype(np.uint8)  # [H, W, 3]
            sink.write(
                topics.camera_info,
                rm.camera_info_message(
                    sink.types, intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height, _ns(t), topics.camera_frame
                ),
                _ns(t),
            )
            sink.write(topics.rgb, _colour(sink, rgb, cfg.colour, _ns(t), topics.camera_frame), _ns(t))
            sink.write(topics.depth, _depth(sink, frame.depth, cfg.depth, t_depth, topics.camera_frame), t_depth)
    return out


def _ns(t: float) -> int:
    return int(round(t * 1e9))


def _colour(sink: BagSink, rgb: np.ndarray, how: str, stamp: int, frame_id: str):
    if how in ("jpeg", "png"):
        return rm.compressed_message(sink.types, rgb, how, stamp, frame_id)
    return rm.image_message(sink.types, rgb[..., ::-1] if how == "bgr8" else rgb, how, stamp, frame_id)


def _depth(sink: BagSink, depth: np.ndarray, how: str, stamp: int, frame_id: str):
    if how == "16UC1":
        mm = np.round(np.clip(depth, 0.0, 65.535) * 1000.0).astype(np.uint16)  # [H, W]
        return rm.image_message(sink.types, mm, how, stamp, frame_id)
    metres = np.where(depth > 0, depth, np.nan).astype(np.float32)  # [H, W]; TUM marks no depth with NaN
    return rm.image_message(sink.types, metres, how, stamp, frame_id)
