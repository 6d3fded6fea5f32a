"""ROS bags as RGB-D datasets: ROS 1 ``.bag``, ROS 2 ``.db3`` / ``.mcap`` files or a ROS 2 bag folder, read with
``rosbags`` (pure Python, no ROS install).

What is read (names from :class:`RosbagConfig`, ``[datasets.NAME.bag]`` in agents.toml; the defaults are those of
the TUM RGB-D bags):

- colour: ``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, mono8) or ``CompressedImage`` (JPEG, PNG);
- depth: ``Image`` 16UC1 / mono16 (millimetres) or 32FC1 (metres), or ``CompressedImage`` (compressedDepth PNG);
- intrinsics: the first ``CameraInfo`` message (K), unless agents.toml gives ``intrinsics``;
- poses: the tf chain ``world_frame`` -> ``camera_frame`` from ``/tf`` and ``/tf_static`` (edges composed,
  :mod:`udon_mesh.data.tf_tree`), or a ``PoseStamped`` / ``PoseWithCovarianceStamped`` / ``Odometry`` topic that
  gives the camera's pose (OpenCV optical axes) directly.

Times are the messages' header stamps. Each colour image is paired with the nearest depth image and the pose at
its stamp; it is kept when both lie within ``time_tolerance`` (the TUM rule, 0.08 s), else skipped with a
warning. Opening reads the bag once for the stamps (images are decoded only when a frame is read); ``dataset[i]``
reads its two images back by their record times.
"""

from __future__ import annotations

import functools
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from udon_common.lazy import lazy
from udon_mesh.data import ros_messages as rm
from udon_mesh.data.frame import Intrinsics
from udon_mesh.data.images import DataWarning, FrameSource, ImageOptions, PosedImageDataset
from udon_mesh.data.tf_tree import TfTree, frame_name
from udon_mesh.data.tum import TUM_TIME_TOLERANCE, nearest_index
from udon_mesh.errors import DataError

highlevel = lazy("rosbags.highlevel")  # AnyReader, once a bag is opened
typesys = lazy("rosbags.typesys")

BAG_SUFFIXES = (".bag", ".db3", ".mcap")  # ROS 1 bag; ROS 2 sqlite3 and MCAP storage files
TF_TOPIC, TF_STATIC_TOPIC = "/tf", "/tf_static"
IMAGE_TYPES = (rm.IMAGE, rm.COMPRESSED)


@dataclass(frozen=True)
class RosbagConfig:
    """``[datasets.NAME.bag]``: which topics and tf frames of a bag hold the frames (defaults: TUM RGB-D bags)."""

    rgb: str = "/camera/rgb/image_color"  # colour topic: sensor_msgs/Image or CompressedImage
    depth: str = "/camera/depth/image"  # depth topic: Image 16UC1 (mm) / 32FC1 (m) or compressedDepth (TUM: 32FC1)
    camera_info: str = "/camera/rgb/camera_info"  # CameraInfo of the depth images (TUM: depth registered to rgb)
    poses: str = TF_TOPIC  # "/tf": the chain world_frame -> camera_frame; else a PoseStamped / Odometry topic
    world_frame: str = "/world"  # tf frame the poses are expressed in (TUM: /world, the motion-capture frame)
    camera_frame: str = "/openni_rgb_optical_frame"  # tf frame of the camera, optical axes (TUM bags)


@dataclass(frozen=True)
class BagImage:
    """Where one image message lives in a bag."""

    topic: str
    log_time: int  # the bag's record time of the message, nanoseconds (how it is found again)
    stamp: int  # its header stamp, nanoseconds

    def __str__(self) -> str:
        return f"{self.topic} message stamped {self.stamp / 1e9:.6f} s"


def is_bag(path: Path) -> bool:
    """Whether ``path`` is a bag file (.bag, .db3, .mcap) or a ROS 2 bag folder (with metadata.yaml)."""
    path = Path(path)
    return (path.is_file() and path.suffix in BAG_SUFFIXES) or (path.is_dir() and (path / "metadata.yaml").is_file())


@dataclass
class _Stamps:
    """What one pass over the bag found: image references, encodings, camera info, poses."""

    rgb: list[BagImage]
    depth: list[BagImage]
    depth_encodings: set[str]  # Image encoding or CompressedImage format of every depth message
    camera: tuple[float, float, float, float, int, int] | None  # first CameraInfo: fx, fy, cx, cy, width, height
    pose_times: list[float]  # seconds (pose topic only)
    pose_matrices: list[np.ndarray]  # [4, 4] each (pose topic only)
    tf: TfTree


class RosbagDataset(PosedImageDataset):
    """A ROS 1 or ROS 2 bag of colour, depth, camera info and poses (see the module docstring)."""

    def __init__(
        self,
        path: Path,
        *,
        name: str | None = None,
        options: ImageOptions = ImageOptions(),
        topics: RosbagConfig = RosbagConfig(),
        time_tolerance: float | None = None,
    ) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise DataError(f"bag {self.path} does not exist")
        name = name or (self.path.stem if self.path.is_file() else self.path.name)
        tol = TUM_TIME_TOLERANCE if time_tolerance is None else time_tolerance
        self.topics = topics
        found = _scan(self.path, topics, need_camera_info=options.intrinsics is None)
        sources = self._pair(found, tol, name)
        camera = found.camera
        super().__init__(
            name,
            sources,
            options,
            default_intrinsics=lambda: Intrinsics(*camera),
            default_depth_scale=_depth_scale(found.depth_encodings, topics.depth, self.path),
        )

    def _pair(self, found: _Stamps, tol: float, name: str) -> list[FrameSource]:
        """Colour frames with a depth image and a pose within ``tol`` seconds (the TUM rule)."""
        t_rgb = np.array([m.stamp for m in found.rgb], dtype=np.float64) / 1e9  # [n]
        t_depth = np.array([m.stamp for m in found.depth], dtype=np.float64) / 1e9  # [m]
        j = nearest_index(t_depth, t_rgb)  # [n] nearest depth image
        depth_ok = np.abs(t_depth[j] - t_rgb) <= tol
        poses, pose_ok, pose_span, what = self._poses(found, t_rgb, tol)
        ok = depth_ok & pose_ok
        if not depth_ok.any():
            raise DataError(
                f"bag {self.path}: no colour image on {self.topics.rgb} ({_span(t_rgb)}) has a depth image "
                f"on {self.topics.depth} ({_span(t_depth)}) within {tol} s; check the topics or raise "
                f"`time_tolerance` in [datasets.{name}] of agents.toml"
            )
        if not ok.any():
            raise DataError(
                f"bag {self.path}: the poses ({what}, {pose_span}) never overlap the colour images on "
                f"{self.topics.rgb} ({_span(t_rgb)}) within {tol} s; record the poses with the images, "
                f"or raise `time_tolerance` in [datasets.{name}] of agents.toml"
            )
        if not ok.all():
            warnings.warn(
                f"dataset '{name}': {int((~ok).sum())} of {len(t_rgb)} colour images have no depth image or "
                f"pose within {tol} s and are skipped",
                DataWarning,
                stacklevel=3,
            )
        return [
            FrameSource(found.rgb[i], found.depth[j[i]], poses[i], f"{self.path}: {what} at {t_rgb[i]:.6f} s")
            for i in np.flatnonzero(ok)
        ]

    def _poses(self, found: _Stamps, t_rgb: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray, str, str]:
        """(poses [n, 4, 4], ok [n], time span of the poses, what they are) at the colour stamps ``t_rgb``."""
        cfg = self.topics
        if cfg.poses != TF_TOPIC:
            t_pose = np.array(found.pose_times)  # [m] sorted
            k = nearest_index(t_pose, t_rgb)
            return (
                np.stack(found.pose_matrices)[k],
                np.abs(t_pose[k] - t_rgb) <= tol,
                _span(t_pose),
                f"topic {cfg.poses}",
            )
        what = f"tf {frame_name(cfg.world_frame)} -> {frame_name(cfg.camera_frame)}"
        try:
            poses, ok = found.tf.lookup(cfg.world_frame, cfg.camera_frame, t_rgb, tol)
            span = found.tf.span(cfg.world_frame, cfg.camera_frame)
        except ValueError as err:
            raise DataError(
                f"bag {self.path}: {err}; set `world_frame` and `camera_frame` in [datasets.NAME.bag] of agents.toml"
            ) from None
        return poses, ok, "static" if span is None else _span(np.array(span)), what

    # --- PosedImageDataset: images are messages, not files ---------------------------------------------------
    def _message(self, ref: BagImage) -> Any:
        try:
            with highlevel.AnyReader([self.path], default_typestore=_ros2_types()) as reader:
                conns = [c for c in reader.connections if c.topic == ref.topic]
                for conn, _t, raw in reader.messages(connections=conns, start=ref.log_time, stop=ref.log_time + 1):
                    msg = reader.deserialize(raw, conn.msgtype)
                    if rm.stamp_ns(msg.header) == ref.stamp:
                        return msg
        except (highlevel.AnyReaderError, OSError, ValueError, KeyError) as err:
            raise DataError(f"cannot read {ref} from bag {self.path} ({err})") from None
        raise DataError(f"bag {self.path} no longer holds the {ref}; was the bag rewritten after it was opened?")

    def _read_rgb(self, ref: BagImage) -> np.ndarray:
        try:
            return rm.colour_array(self._message(ref)).astype(np.float32) / 255.0  # [H, W, 3]
        except ValueError as err:
            raise DataError(f"bag {self.path}, {ref}: {err}") from None

    def _read_depth_raw(self, ref: BagImage) -> np.ndarray:
        try:
            return rm.depth_array(self._message(ref))[0]  # [H, W]
        except ValueError as err:
            raise DataError(f"bag {self.path}, {ref}: {err}") from None

    def _image_size(self, ref: BagImage) -> tuple[int, int]:
        depth = self._read_depth_raw(ref)
        return depth.shape[1], depth.shape[0]


@functools.cache
def _ros2_types() -> Any:
    """Message definitions for ROS 2 bags that do not store their own (rosbags' newest distribution)."""
    return typesys.get_typestore(typesys.Stores.LATEST)


def _span(t: np.ndarray) -> str:
    return "no messages" if len(t) == 0 else f"{t.min():.3f} .. {t.max():.3f} s"


def _depth_scale(encodings: set[str], topic: str, path: Path) -> float:
    """Raw depth units per metre from the depth messages' encoding (16UC1: mm, 32FC1: m; compressed 16-bit: mm)."""
    if len(encodings) > 1:
        raise DataError(f"bag {path}: depth topic {topic} mixes encodings {sorted(encodings)}; use one")
    enc = next(iter(encodings)).split(";")[0].strip()
    if enc not in (*rm.DEPTH_ENCODINGS, "png"):
        raise DataError(
            f"bag {path}: depth topic {topic} has encoding {enc!r}; supported: "
            f"{', '.join(rm.DEPTH_ENCODINGS)} (Image) or compressedDepth / 16-bit PNG (CompressedImage)"
        )
    return rm.DEPTH_ENCODINGS.get(enc, 1000.0)


def _scan(path: Path, cfg: RosbagConfig, need_camera_info: bool) -> _Stamps:
    """One pass over the bag: check the topics and their types, gather stamps, camera info and poses."""
    try:
        with highlevel.AnyReader([path], default_typestore=_ros2_types()) as reader:
            types = {c.topic: c.msgtype for c in reader.connections}
            wanted = _check_topics(path, types, cfg, need_camera_info)
            found = _Stamps([], [], set(), None, [], [], TfTree())
            conns = [c for c in reader.connections if c.topic in wanted]
            for conn, log_time, raw in reader.messages(connections=conns):
                try:
                    _take(found, cfg, conn.topic, log_time, reader.deserialize(raw, conn.msgtype))
                except DataError as err:
                    raise DataError(f"bag {path}: {err}") from None
    except highlevel.AnyReaderError as err:
        raise DataError(
            f"cannot read bag {path} ({err}); is it a ROS 1 .bag, a ROS 2 .db3 / .mcap or a ROS 2 bag folder?"
        ) from None
    if need_camera_info and found.camera is None:
        raise DataError(
            f"bag {path}: camera info topic {cfg.camera_info} has no message; give `intrinsics` in "
            "[datasets.NAME] of agents.toml"
        )
    for kind, refs in (("colour", found.rgb), ("depth", found.depth)):
        if not refs:
            raise DataError(
                f"bag {path}: {kind} topic {getattr(cfg, 'rgb' if kind == 'colour' else 'depth')} has no message"
            )
    if cfg.poses != TF_TOPIC and not found.pose_times:
        raise DataError(f"bag {path}: pose topic {cfg.poses} has no message")
    found.rgb.sort(key=lambda m: m.stamp)
    found.depth.sort(key=lambda m: m.stamp)
    order = np.argsort(found.pose_times, kind="stable")
    found.pose_times = [found.pose_times[i] for i in order]
    found.pose_matrices = [found.pose_matrices[i] for i in order]
    return found


def _check_topics(path: Path, types: dict[str, str], cfg: RosbagConfig, need_camera_info: bool) -> set[str]:
    """The topics to read; a DataError naming the missing topic (or wrong type) and listing the bag's topics."""
    listing = ", ".join(f"{t} ({m.replace('/msg/', '/')})" for t, m in sorted(types.items())) or "none"
    pose_types = rm.TF_TYPES if cfg.poses == TF_TOPIC else rm.POSE_TYPES
    checks = [("rgb", cfg.rgb, IMAGE_TYPES), ("depth", cfg.depth, IMAGE_TYPES), ("poses", cfg.poses, pose_types)]
    if need_camera_info:
        checks.append(("camera_info", cfg.camera_info, (rm.CAMERA_INFO,)))
    for key, topic, allowed in checks:
        if topic not in types:
            fix = " or give `intrinsics`" if key == "camera_info" else ""
            raise DataError(
                f"bag {path} has no topic {topic} (the `{key}` topic); its topics are: {listing}. Set "
                f"`{key}` in [datasets.NAME.bag] of agents.toml{fix}"
            )
        if types[topic] not in allowed:
            raise DataError(
                f"bag {path}: topic {topic} (the `{key}` topic) carries {types[topic]}, not "
                f"{' or '.join(allowed)}; its topics are: {listing}"
            )
    wanted = {cfg.rgb, cfg.depth, cfg.poses} | ({cfg.camera_info} if need_camera_info else set())
    if cfg.poses == TF_TOPIC and types.get(TF_STATIC_TOPIC) in rm.TF_TYPES:
        wanted.add(TF_STATIC_TOPIC)
    return wanted


def _take(found: _Stamps, cfg: RosbagConfig, topic: str, log_time: int, msg: Any) -> None:
    """Record one message of the scan (a topic may serve several roles, e.g. colour and depth on one topic)."""
    if topic == cfg.rgb:
        if msg.__msgtype__ == rm.IMAGE and msg.encoding not in rm.COLOUR_ENCODINGS:
            raise DataError(
                f"colour topic {topic} has encoding {msg.encoding!r}; supported: "
                f"{', '.join(rm.COLOUR_ENCODINGS)} (Image) or JPEG / PNG (CompressedImage)"
            )
        found.rgb.append(BagImage(topic, log_time, rm.stamp_ns(msg.header)))
    if topic == cfg.depth:
        found.depth.append(BagImage(topic, log_time, rm.stamp_ns(msg.header)))
        found.depth_encodings.add(msg.encoding if msg.__msgtype__ == rm.IMAGE else msg.format)
    if topic == cfg.camera_info and found.camera is None:
        try:
            found.camera = rm.camera_matrix(msg)
        except ValueError as err:
            raise DataError(f"camera info on {topic}: {err}") from None
    if topic in (TF_TOPIC, TF_STATIC_TOPIC) and cfg.poses == TF_TOPIC:
        for tr in msg.transforms:
            found.tf.add(
                tr.header.frame_id,
                tr.child_frame_id,
                rm.stamp_ns(tr.header) / 1e9,
                rm.transform_of(tr.transform),
                static=topic == TF_STATIC_TOPIC,
            )
    elif topic == cfg.poses:
        found.pose_times.append(rm.stamp_ns(msg.header) / 1e9)
        found.pose_matrices.append(rm.pose_of(msg))
