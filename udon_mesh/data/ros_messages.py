"""ROS messages <-> arrays: images, camera info, poses and transforms (no I/O; rosbags' message classes).

Decoding takes the message objects that ``rosbags`` deserialises (ROS 1 and ROS 2 alike: ROS 1 names the
CameraInfo matrix ``K``, ROS 2 ``k``); building takes a ``rosbags`` typestore, so the same code makes ROS 1 and
ROS 2 messages. Unsupported content raises ``ValueError`` with what is supported; the dataset adds the topic.

Conventions: colour -> [H, W, 3] uint8 RGB; depth -> ([H, W] float32 raw, raw units per metre) with 16UC1 in
millimetres (1000 per metre, REP 118) and 32FC1 in metres; poses -> [4, 4] float64 (a tf transform
parent -> child is the pose of the child in the parent: p_parent = T @ p_child).
"""

from __future__ import annotations

import io
from typing import Any

import numpy as np
from PIL import Image

from udon_common.lazy import lazy

transform = lazy("scipy.spatial.transform")  # Rotation, for a pose or transform message

COLOUR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8")
DEPTH_ENCODINGS = {"16UC1": 1000.0, "mono16": 1000.0, "32FC1": 1.0}  # encoding -> raw units per metre (REP 118)
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseWithCovarianceStamped")
TF_TYPES = ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")  # ROS 2 and ROS 1 tf2; the old ROS 1 tf (TUM)
_PNG = b"\x89PNG\r\n\x1a\n"
_COMPRESSED_DEPTH_HEADER = 12  # image_transport compressedDepth: int32 format, float32 depthQuantA, depthQuantB


def stamp_ns(header: Any) -> int:
    """A std_msgs/Header's stamp in integer nanoseconds."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


# -- images ----------------------------------------------------------------------------------------------------
def _pixels(msg: Any, dtype: str, channels: int) -> np.ndarray:
    """The [H, W, channels] array of a sensor_msgs/Image (row padding ``step`` and byte order honoured)."""
    dt = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    row = msg.width * channels * dt.itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if msg.step < row or data.size < msg.step * msg.height:
        raise ValueError(
            f"image of {msg.width}x{msg.height} {msg.encoding} has step {msg.step} and {data.size} "
            f"bytes; it needs a step >= {row} and {row * msg.height} bytes"
        )
    rows = data[: msg.step * msg.height].reshape(msg.height, msg.step)[:, :row]  # [H, row bytes]
    return np.ascontiguousarray(rows).view(dt).reshape(msg.height, msg.width, channels).astype(dt.newbyteorder("="))


def colour_array(msg: Any) -> np.ndarray:
    """sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8) or CompressedImage (JPEG, PNG) -> [H, W, 3] uint8."""
    if msg.__msgtype__ == COMPRESSED:
        try:
            with Image.open(io.BytesIO(bytes(msg.data))) as im:
                return np.asarray(im.convert("RGB"))
        except (OSError, ValueError) as err:
            raise ValueError(f"compressed image (format {msg.format!r}) does not decode ({err})") from None
    enc = msg.encoding
    if enc not in COLOUR_ENCODINGS:
        raise ValueError(
            f"colour encoding {enc!r} is not supported; use one of {', '.join(COLOUR_ENCODINGS)} "
            "or a JPEG/PNG CompressedImage"
        )
    if enc == "mono8":
        return np.repeat(_pixels(msg, "u1", 1), 3, axis=2)
    px = _pixels(msg, "u1", 4 if enc.endswith("a8") else 3)[..., :3]
    return np.ascontiguousarray(px[..., ::-1] if enc.startswith("bgr") else px)


def depth_array(msg: Any) -> tuple[np.ndarray, float]:
    """Depth Image (16UC1 / mono16 mm, 32FC1 m) or CompressedImage (compressedDepth or 16-bit PNG)
    -> ([H, W] float32 raw, raw units per metre)."""
    if msg.__msgtype__ == COMPRESSED:
        return _compressed_depth(msg)
    enc = msg.encoding
    if enc not in DEPTH_ENCODINGS:
        raise ValueError(f"depth encoding {enc!r} is not supported; use one of {', '.join(DEPTH_ENCODINGS)}")
    dtype = "f4" if enc == "32FC1" else "u2"
    return _pixels(msg, dtype, 1)[..., 0].astype(np.float32), DEPTH_ENCODINGS[enc]


def _compressed_depth(msg: Any) -> tuple[np.ndarray, float]:
    """image_transport compressedDepth ("16UC1; compressedDepth png", 12-byte header + PNG; 32FC1 is stored as
    quantised inverse depth: d = A / (v - B)), or a plain 16-bit PNG in millimetres."""
    data = bytes(msg.data)
    fmt = msg.format.split(";")[0].strip()
    header = data[:_COMPRESSED_DEPTH_HEADER] if data[_COMPRESSED_DEPTH_HEADER:][:8] == _PNG else b""
    if not data[len(header) :].startswith(_PNG):
        raise ValueError(
            f"compressed depth (format {msg.format!r}) is not PNG; only PNG compressedDepth and "
            "16-bit PNG depth are supported"
        )
    with Image.open(io.BytesIO(data[len(header) :])) as im:
        raw = np.asarray(im).astype(np.float32)  # [H, W]
    if raw.ndim != 2:
        raise ValueError(f"compressed depth (format {msg.format!r}) decodes to {raw.shape}, not one channel")
    if fmt == "32FC1":
        if not header:
            raise ValueError("32FC1 compressedDepth without its quantisation header")
        a, b = np.frombuffer(header[4:], dtype="<f4")
        with np.errstate(divide="ignore"):
            metres = np.where(raw > 0, a / (raw - b), 0.0).astype(np.float32)
        return metres, 1.0
    if fmt not in ("16UC1", "mono16", "png", ""):
        raise ValueError(f"compressed depth format {msg.format!r} is not supported; use 16UC1 or 32FC1 compressedDepth")
    return raw, 1000.0


# -- camera info and poses -------------------------------------------------------------------------------------
def camera_matrix(msg: Any) -> tuple[float, float, float, float, int, int]:
    """sensor_msgs/CameraInfo -> (fx, fy, cx, cy, width, height) from K (ROS 1 ``K``, ROS 2 ``k``)."""
    k = np.asarray(msg.k if hasattr(msg, "k") else msg.K, dtype=np.float64).reshape(-1)
    if k.size != 9 or k[0] <= 0 or k[4] <= 0:
        raise ValueError(f"camera info has K = {k.tolist()}; it needs 9 values with positive fx (K[0]) and fy (K[4])")
    return float(k[0]), float(k[4]), float(k[2]), float(k[5]), int(msg.width), int(msg.height)


def pose_matrix(position: Any, orientation: Any) -> np.ndarray:
    """geometry_msgs Point/Vector3 + Quaternion -> [4, 4]; a zero or non-finite quaternion gives NaNs."""
    q = np.array([orientation.x, orientation.y, orientation.z, orientation.w], dtype=np.float64)  # scipy order
    t = np.array([position.x, position.y, position.z], dtype=np.float64)
    out = np.full((4, 4), np.nan)
    norm = float(np.linalg.norm(q))
    if np.isfinite(q).all() and np.isfinite(t).all() and norm > 1e-9:
        out = np.eye(4)
        out[:3, :3] = transform.Rotation.from_quat(q / norm).as_matrix()
        out[:3, 3] = t
    return out


def pose_of(msg: Any) -> np.ndarray:
    """The [4, 4] pose of a PoseStamped, PoseWithCovarianceStamped or Odometry message."""
    pose = msg.pose if msg.__msgtype__ == POSE_TYPES[0] else msg.pose.pose
    return pose_matrix(pose.position, pose.orientation)


def transform_of(transform: Any) -> np.ndarray:
    """geometry_msgs/Transform -> [4, 4]."""
    return pose_matrix(transform.translation, transform.rotation)


# -- building messages (bag writers, live feeds) ---------------------------------------------------------------
def header(types: Any, stamp: int, frame_id: str) -> Any:
    """std_msgs/Header stamped ``stamp`` nanoseconds (ROS 1 headers also get ``seq`` = 0)."""
    t = types.types
    time = t["builtin_interfaces/msg/Time"](sec=stamp // 1_000_000_000, nanosec=stamp % 1_000_000_000)
    fields = t["std_msgs/msg/Header"].__dataclass_fields__
    return t["std_msgs/msg/Header"](**({"seq": 0} if "seq" in fields else {}), stamp=time, frame_id=frame_id)


def image_message(types: Any, pixels: np.ndarray, encoding: str, stamp: int, frame_id: str) -> Any:
    """sensor_msgs/Image of ``pixels`` [H, W] or [H, W, C] (uint8 / uint16 / float32) in ``encoding``."""
    px = np.ascontiguousarray(pixels.astype(pixels.dtype.newbyteorder("<")))
    h, w = px.shape[:2]
    return types.types[IMAGE](
        header=header(types, stamp, frame_id),
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=0,
        step=px.nbytes // h,
        data=px.reshape(-1).view(np.uint8),
    )


def compressed_message(types: Any, pixels: np.ndarray, fmt: str, stamp: int, frame_id: str) -> Any:
    """sensor_msgs/CompressedImage: ``pixels`` (uint8 RGB or uint16 depth) as "jpeg" or "png"."""
    buf = io.BytesIO()
    Image.fromarray(pixels).save(buf, format=fmt.upper())
    return types.types[COMPRESSED](
        header=header(types, stamp, frame_id), format=fmt, data=np.frombuffer(buf.getvalue(), dtype=np.uint8)
    )


def camera_info_message(
    types: Any, fx: float, fy: float, cx: float, cy: float, width: int, height: int, stamp: int, frame_id: str
) -> Any:
    """sensor_msgs/CameraInfo of a pinhole camera without distortion."""
    cls = types.types[CAMERA_INFO]
    ros1 = "K" in cls.__dataclass_fields__
    k = np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], dtype=np.float64)
    p = np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0], dtype=np.float64)
    mats = dict(zip(("D", "K", "R", "P") if ros1 else ("d", "k", "r", "p"), (np.zeros(5), k, np.eye(3).reshape(-1), p)))
    roi = types.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return cls(
        header=header(types, stamp, frame_id),
        height=height,
        width=width,
        distortion_model="plumb_bob",
        **mats,
        binning_x=0,
        binning_y=0,
        roi=roi,
    )


def _vector_quaternion(types: Any, matrix: np.ndarray, point: bool) -> tuple[Any, Any]:
    t = types.types
    x, y, z = (float(v) for v in matrix[:3, 3])
    qx, qy, qz, qw = (float(v) for v in transform.Rotation.from_matrix(matrix[:3, :3]).as_quat())
    vec = t["geometry_msgs/msg/Point" if point else "geometry_msgs/msg/Vector3"](x=x, y=y, z=z)
    return vec, t["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw)


def pose_stamped_message(types: Any, matrix: np.ndarray, stamp: int, frame_id: str) -> Any:
    """geometry_msgs/PoseStamped of the [4, 4] pose ``matrix`` in frame ``frame_id``."""
    t = types.types
    position, orientation = _vector_quaternion(types, matrix, point=True)
    return t[POSE_TYPES[0]](
        header=header(types, stamp, frame_id),
        pose=t["geometry_msgs/msg/Pose"](position=position, orientation=orientation),
    )


def tf_message(types: Any, transforms: list[tuple[str, str, np.ndarray]], stamp: int) -> Any:
    """A TFMessage of (parent, child, [4, 4] pose of the child in the parent) transforms: tf2_msgs/TFMessage, or
    tf/tfMessage (what ROS 1 bags such as TUM's carry) in a typestore without tf2_msgs."""
    t = types.types
    stamped = []
    for parent, child, matrix in transforms:
        translation, rotation = _vector_quaternion(types, matrix, point=False)
        stamped.append(
            t["geometry_msgs/msg/TransformStamped"](
                header=header(types, stamp, parent),
                child_frame_id=child,
                transform=t["geometry_msgs/msg/Transform"](translation=translation, rotation=rotation),
            )
        )
    return t[next(k for k in TF_TYPES if k in t)](transforms=stamped)
