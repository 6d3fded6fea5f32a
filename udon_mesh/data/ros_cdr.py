"""ROS 2 CDR bytes <-> messages: what rmw_zenoh and zenoh-bridge-ros2dds carry for the live input (issue 20).

The message types of a live camera stream: ``sensor_msgs/Image``, ``CompressedImage``, ``CameraInfo``,
``geometry_msgs/PoseStamped`` and ``tf2_msgs/TFMessage``, serialised with ``rosbags``' CDR serializer (ROS 2
Humble definitions; the same bytes as a ROS 2 bag stores). Build the messages with
:mod:`udon_mesh.data.ros_messages` (``types=CDR_TYPES``) and read them with its array functions. A payload that
does not decode raises ``ValueError`` (a live reader counts and skips it).
"""

from __future__ import annotations

from typing import Any

from rosbags.typesys import Stores, get_typestore

from udon_mesh.data import ros_messages as rm

CDR_TYPES = get_typestore(Stores.ROS2_HUMBLE)
LIVE_TYPES = (rm.IMAGE, rm.COMPRESSED, rm.CAMERA_INFO, rm.POSE_TYPES[0], rm.TF_TYPES[0])


def _check(msgtype: str) -> None:
    if msgtype not in LIVE_TYPES:
        raise ValueError(f"message type {msgtype} is not one of the live stream's: {', '.join(LIVE_TYPES)}")


def encode(msg: Any) -> bytes:
    """The CDR bytes (with their 4-byte encapsulation header) of a message of one of :data:`LIVE_TYPES`."""
    _check(msg.__msgtype__)
    return bytes(CDR_TYPES.serialize_cdr(msg, msg.__msgtype__))


def decode(data: bytes, msgtype: str) -> Any:
    """The ``msgtype`` message in the CDR bytes ``data``; ValueError when they do not hold one."""
    _check(msgtype)
    try:
        return CDR_TYPES.deserialize_cdr(data, msgtype)
    except Exception as err:  # rosbags raises struct, index, value and its own errors for bad bytes
        raise ValueError(f"{len(data)} bytes are not a CDR {msgtype} ({type(err).__name__}: {err})") from None
