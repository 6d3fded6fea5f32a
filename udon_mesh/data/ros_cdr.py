"""ROS 2 CDR bytes <-> messages: what rmw_zenoh and zenoh-bridge-ros2dds carry for the live input (issue 20).

The message types of a live camera stream: ``sensor_msgs/Image``, ``CompressedImage``, ``CameraInfo``,
``geometry_msgs/PoseStamped`` and ``tf2_msgs/TFMessage``, serialised with ``rosbags``' CDR serializer (ROS 2
Humble definitions; the same bytes as a ROS 2 bag stores). Build the messages with
:mod:`udon_mesh.data.ros_messages` (``types=cdr_types()``) and read them with its array functions. A payload that
does not decode raises ``ValueError`` (a live reader counts and skips it).
"""

from __future__ import annotations

import functools
from typing import Any

from udon_common.lazy import lazy
from udon_mesh.data import ros_messages as rm

typesys = lazy("rosbags.typesys")  # built once a live stream is read or written
LIVE_TYPES = (rm.IMAGE, rm.COMPRESSED, rm.CAMERA_INFO, rm.POSE_TYPES[0], rm.TF_TYPES[0])


@functools.cache
def cdr_types() -> Any:
    """rosbags' typestore of the ROS 2 Humble message definitions (built on first use, once per process)."""
    return typesys.get_typestore(typesys.Stores.ROS2_HUMBLE)


def _check(msgtype: str) -> None:
    if msgtype not in LIVE_TYPES:
        raise ValueError(f"message type {msgtype} is not one of the live stream's: {', '.join(LIVE_TYPES)}")


def encode(msg: Any) -> bytes:
    """The CDR bytes (with their 4-byte encapsulation header) of a message of one of :data:`LIVE_TYPES`."""
    _check(msg.__msgtype__)
    return bytes(cdr_types().serialize_cdr(msg, msg.__msgtype__))


def decode(data: bytes, msgtype: str) -> Any:
    """The ``msgtype`` message in the CDR bytes ``data``; ValueError when they do not hold one."""
    _check(msgtype)
    try:
        return cdr_types().deserialize_cdr(data, msgtype)
    except Exception as err:  # rosbags raises struct, index, value and its own errors for bad bytes
        raise ValueError(f"{len(data)} bytes are not a CDR {msgtype} ({type(err).__name__}: {err})") from None
