"""A live ROS 2 camera stream as frames: colour, depth, camera info and poses arriving as CDR messages (no I/O).

What rmw_zenoh and zenoh-bridge-ros2dds carry on Zenoh keys (names from :class:`LiveConfig`, ``[live]`` in
agents.toml): ``sensor_msgs/Image`` or ``CompressedImage`` colour and depth, ``CameraInfo`` (intrinsics, unless
``intrinsics`` is given), and the camera's pose from a ``PoseStamped`` key or from tf (the chain ``world_frame`` ->
``camera_frame`` of the ``tf`` and ``tf_static`` keys). A driver hands every payload to :meth:`LiveStream.put`
(any thread: it only enqueues) and calls :meth:`LiveStream.take` on its own thread, which decodes what arrived,
pairs it and returns the complete frames not taken yet (the newest ``frames_per_round``; the driver maps them as
one burst, :meth:`udon_mesh.optim.mapper.Mapper.add_frames`).

Pairing is the TUM / rosbag rule: a colour image is paired with the nearest depth image and the pose at its header
stamp, both within ``time_tolerance``. A colour image waits until the depth and pose streams have passed its
stamp, so the nearest ones have arrived; then it becomes a frame, or is counted unpaired. What arrived between two
takes pairs whole; then at most ``buffer_frames`` colour images keep waiting. Only the newest ``frames_per_round``
frames are kept for the driver: one pushed out by newer ones before the driver took it is counted dropped. A
message that does not decode is counted and skipped. A stamp more than ``RESTART_JUMP_S`` older than the newest of
its key means the publisher restarted (a bag played again): that key's buffer starts afresh.

Times are seconds of the wall clock (``time.time()``, the clock of the header stamps).
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from udon_mesh.data import ros_cdr
from udon_mesh.data import ros_messages as rm
from udon_mesh.data.frame import Frame, Intrinsics, SceneBounds, rigid
from udon_mesh.data.images import IntrinsicsConfig, depth_to_metres, pose_problem, resize_depth, resize_rgb
from udon_mesh.data.tf_tree import TfTree
from udon_mesh.data.tum import TUM_TIME_TOLERANCE

TF = "tf"  # `poses` value that selects the tf chain
RESTART_JUMP_S = 1.0  # a stamp this much older than the newest of its key: the publisher started again
INBOX = 64  # payloads per key waiting for take(); the oldest beyond this are dropped (counted)
POSE_HISTORY = 256  # poses (per tf edge) kept for pairing


@dataclass(frozen=True)
class LiveConfig:
    """``[live]``: the Zenoh keys of a robot's ROS 2 camera stream (udon-agent --source live, udon-feed)."""

    namespace: str = "robot{id}"  # prefix of every key below, {id} = the agent id ([[agents]] namespace overrides)
    colour: str = "camera/color/image_raw"  # sensor_msgs/Image (rgb8, bgr8, mono8...) or CompressedImage (JPEG, PNG)
    depth: str = "camera/aligned_depth_to_color/image_raw"  # Image 16UC1 (mm) / 32FC1 (m), registered to colour
    camera_info: str = "camera/color/camera_info"  # CameraInfo of the depth images (unused when intrinsics are given)
    poses: str = TF  # "tf": the chain world_frame -> camera_frame on keys tf and tf_static; else a PoseStamped key
    world_frame: str = "map"  # tf frame the poses are expressed in
    camera_frame: str = "camera_color_optical_frame"  # tf frame of the camera, optical axes (RealSense's name)
    time_tolerance: float = TUM_TIME_TOLERANCE  # max seconds between paired colour, depth and pose (TUM: 0.08)
    intrinsics: IntrinsicsConfig | None = None  # of the depth images; None: from CameraInfo
    depth_scale: float | None = None  # raw depth units per metre; None: from the encoding (16UC1: 1000, 32FC1: 1)
    downscale: float = 1.0  # images and intrinsics shrink by this factor (e.g. 4 for CPU runs)
    # [[x_lo, y_lo, z_lo], [x_hi, y_hi, z_hi]] metres the map covers: required (no trajectory is known in advance)
    bounds: tuple[tuple[float, ...], ...] | None = None
    buffer_frames: int = 8  # colour images waiting for their depth and pose; the oldest beyond this are unpaired
    # frames a round takes at most, the newest (older ones are dropped, counted): a round slower than the camera
    # maps the whole burst (its current rays come from all of them) and the keyframe rule picks among them
    frames_per_round: int = 16
    wait_s: float = 30.0  # seconds an agent waits for its first frame before it stops with what arrived

    def __post_init__(self) -> None:
        if not self.time_tolerance > 0:
            raise ValueError(f"time_tolerance must be > 0 seconds, got {self.time_tolerance}")
        if self.depth_scale is not None and not self.depth_scale > 0:
            raise ValueError(f"depth_scale must be > 0 raw units per metre, got {self.depth_scale}")
        if not self.downscale >= 1.0:
            raise ValueError(f"downscale must be >= 1 (e.g. 4 for CPU runs), got {self.downscale}")
        if self.buffer_frames < 1 or self.frames_per_round < 1:
            raise ValueError(
                f"buffer_frames and frames_per_round must be >= 1, got {self.buffer_frames} and {self.frames_per_round}"
            )
        if not self.wait_s > 0:
            raise ValueError(f"wait_s must be > 0 seconds, got {self.wait_s}")
        for name in ("colour", "depth", "camera_info", "poses"):
            if not getattr(self, name).strip("/"):
                raise ValueError(f"`{name}` must name a topic, got {getattr(self, name)!r}")
        if self.bounds is not None:
            self.scene_bounds()

    def scene_bounds(self) -> SceneBounds | None:
        """``bounds`` as :class:`SceneBounds` (None when not given)."""
        if self.bounds is None:
            return None
        if len(self.bounds) != 2 or any(len(row) != 3 for row in self.bounds):
            raise ValueError(
                f"`bounds` must be [[x_lo, y_lo, z_lo], [x_hi, y_hi, z_hi]] in metres, got "
                f"{[list(r) for r in self.bounds]}"
            )
        return SceneBounds(tuple(self.bounds[0]), tuple(self.bounds[1]))

    def keys(self, namespace: str) -> dict[str, str]:
        """{role: Zenoh key} under ``namespace``: colour, depth, camera_info, and pose or tf and tf_static."""
        topics = {"colour": self.colour, "depth": self.depth, "camera_info": self.camera_info}
        if self.poses == TF:
            topics.update(tf="tf", tf_static="tf_static")
        else:
            topics["pose"] = self.poses
        prefix = namespace.strip("/")
        return {role: f"{prefix}/{t.strip('/')}" if prefix else t.strip("/") for role, t in topics.items()}


def namespace_of(cfg: LiveConfig, agent_id: int, override: str | None = None) -> str:
    """Agent ``agent_id``'s key namespace: its [[agents]] namespace, else [live].namespace with {id} filled in."""
    return (override if override is not None else cfg.namespace.replace("{id}", str(agent_id))).strip("/")


MESSAGE_TYPES = {
    "colour": rm.IMAGE,
    "depth": rm.IMAGE,
    "camera_info": rm.CAMERA_INFO,
    "pose": rm.POSE_TYPES[0],
    "tf": rm.TF_TYPES[0],
    "tf_static": rm.TF_TYPES[0],
}  # what each role carries (images: or compressed)


def encode_frame(
    frame: Frame, stamp_ns: int, cfg: LiveConfig, namespace: str, depth_encoding: str = "16UC1"
) -> list[tuple[str, bytes]]:
    """The (key, CDR bytes) a robot publishes for ``frame`` at ``stamp_ns``: pose or tf, camera info, depth, colour
    (rgb8; depth 16UC1 millimetres or 32FC1 metres)."""
    keys, t = cfg.keys(namespace), ros_cdr.cdr_types()
    k = frame.intrinsics
    if depth_encoding not in ("16UC1", "32FC1"):
        raise ValueError(f"depth encoding {depth_encoding!r}: use 16UC1 (millimetres) or 32FC1 (metres)")
    depth = (
        np.round(frame.depth * 1000.0).clip(0, 65535).astype(np.uint16)
        if depth_encoding == "16UC1"
        else frame.depth.astype(np.float32)
    )  # [H, W]
    rgb = np.round(frame.rgb * 255.0).clip(0, 255).astype(np.uint8)  # [H, W, 3]
    out = []
    if cfg.poses == TF:
        out.append((keys["tf"], rm.tf_message(t, [(cfg.world_frame, cfg.camera_frame, frame.c2w)], stamp_ns)))
    else:
        out.append((keys["pose"], rm.pose_stamped_message(t, frame.c2w, stamp_ns, cfg.world_frame)))
    out += [
        (
            keys["camera_info"],
            rm.camera_info_message(t, k.fx, k.fy, k.cx, k.cy, k.width, k.height, stamp_ns, cfg.camera_frame),
        ),
        (keys["depth"], rm.image_message(t, depth, depth_encoding, stamp_ns, cfg.camera_frame)),
        (keys["colour"], rm.image_message(t, rgb, "rgb8", stamp_ns, cfg.camera_frame)),
    ]
    return [(key, ros_cdr.encode(msg)) for key, msg in out]


@dataclass
class _Timed:
    """A decoded message of one key: its header stamp, when it arrived, and its content."""

    stamp: float
    arrival: float
    value: Any  # the message (colour), (raw depth [H, W], units per metre) (depth), [4, 4] pose (pose)


@dataclass
class LiveCounters:
    """What a live stream brought, for the agent's status."""

    messages: dict[str, int] = field(default_factory=dict)  # payloads received per role
    messages_bad: int = 0  # payloads that did not decode or made no usable frame (skipped)
    messages_dropped: int = 0  # payloads dropped unread because more than INBOX of a key waited
    frames_received: int = 0  # colour images paired with a depth image and a pose
    frames_dropped: int = 0  # received frames never taken because a newer one came first
    frames_unpaired: int = 0  # colour images without depth or pose within the tolerance (or waiting too long)
    restarts: int = 0  # times the colour stamps jumped back (the publisher started again)
    lag_s: float | None = None  # last taken frame: seconds from its last part's arrival to take()
    age_s: float | None = None  # last taken frame: seconds from its stamp to take() (needs synchronised clocks)
    last_arrival: float | None = None  # when the newest payload of any key arrived
    problem: str | None = None  # why the last message or frame was skipped


class LiveStream:
    """The frames of one robot's live stream (see the module docstring)."""

    def __init__(self, cfg: LiveConfig, namespace: str) -> None:
        self.cfg = cfg
        self.keys = cfg.keys(namespace)
        self.counters = LiveCounters(messages={role: 0 for role in self.keys})
        self._lock = threading.Lock()
        self._inbox: dict[str, deque[tuple[bytes, float]]] = {role: deque() for role in self.keys}
        self._colour: deque[_Timed] = deque()  # waiting for depth and pose, oldest first
        self._depth: deque[_Timed] = deque()  # bounded after each pairing (_bound_waiting)
        self._poses: deque[_Timed] = deque(maxlen=POSE_HISTORY)
        self._tf: dict[tuple[str, str], deque[_Timed]] = {}  # moving edges
        self._tf_static: dict[tuple[str, str], np.ndarray] = {}
        self._camera: tuple[float, float, float, float, int, int] | None = None  # newest CameraInfo
        self._ready: list[tuple[_Timed, _Timed, np.ndarray, float]] = []  # (colour, depth, pose, newest arrival)
        self._newest: dict[str, float] = {}  # newest stamp per role (restart detection)

    # -- any thread ----------------------------------------------------------------------------------------------
    def put(self, role: str, payload: bytes, arrival: float) -> None:
        """Enqueue one payload of key ``role`` that arrived at ``arrival`` (a Zenoh callback: no decoding here)."""
        with self._lock:
            box = self._inbox[role]
            if len(box) >= INBOX:
                box.popleft()
                self.counters.messages_dropped += 1
            box.append((payload, arrival))
            self.counters.messages[role] += 1
            self.counters.last_arrival = arrival

    # -- the driver's thread ---------------------------------------------------------------------------------------
    def take(self, now: float) -> list[Frame]:
        """The complete frames that arrived since the last call, oldest first (at most the newest
        ``frames_per_round``; none: []), decoded and converted."""
        with self._lock:
            arrived = {role: list(box) for role, box in self._inbox.items()}
            for box in self._inbox.values():
                box.clear()
        for role in ("camera_info", "tf_static", "tf", "pose", "depth", "colour"):
            for payload, arrival in arrived.get(role, ()):
                self._decode(role, payload, arrival)
        self._pair()
        ready, self._ready = self._ready, []
        frames = []
        for colour, depth, c2w, last in ready:
            frame = self._frame(colour, depth, c2w)
            if frame is not None:
                frames.append(frame)
                self.counters.lag_s, self.counters.age_s = max(now - last, 0.0), now - colour.stamp
        return frames

    def waiting_for(self) -> str:
        """What has arrived on each key and what is missing, for the error when no frame ever came."""
        c = self.counters
        parts = [f"{role} {key}: {c.messages[role]} messages" for role, key in self.keys.items()]
        missing = []
        if self.cfg.intrinsics is None and self._camera is None:
            missing.append(f"camera info on {self.keys['camera_info']} (or give [live] intrinsics)")
        missing += [
            f"{role} on {self.keys[role]}"
            for role in ("colour", "depth", "pose", "tf")
            if role in self.keys and not c.messages[role]
        ]
        text = f"missing: {', '.join(missing)}; " if missing else ""
        why = f"; last problem: {c.problem}" if c.problem else ""
        return f"{text}received: {', '.join(parts)}; {c.frames_unpaired} colour images unpaired{why}"

    # -- decoding --------------------------------------------------------------------------------------------------
    def _decode(self, role: str, payload: bytes, arrival: float) -> None:
        try:
            msg = self._message(role, payload)
            if role == "camera_info":
                self._camera = rm.camera_matrix(msg)
            elif role in ("tf", "tf_static"):
                for tr in msg.transforms:
                    self._add_tf(tr, arrival, static=role == "tf_static")
            else:
                value = {"colour": lambda: msg, "depth": lambda: rm.depth_array(msg), "pose": lambda: rm.pose_of(msg)}
                item = _Timed(rm.stamp_ns(msg.header) / 1e9, arrival, value[role]())
                self._restarted(role, item.stamp)
                {"colour": self._colour, "depth": self._depth, "pose": self._poses}[role].append(item)
        except ValueError as err:
            self._bad(f"{role} message on {self.keys[role]}: {err}")

    def _message(self, role: str, payload: bytes) -> Any:
        """The message of ``payload``: its role's type; an image key with a part that starts with "compressed"
        (image_transport's ``image_raw/compressed``, ``compressedDepth``) carries a CompressedImage."""
        compressed = role in ("colour", "depth") and any(p.startswith("compressed") for p in self.keys[role].split("/"))
        return ros_cdr.decode(payload, rm.COMPRESSED if compressed else MESSAGE_TYPES[role])

    def _add_tf(self, tr: Any, arrival: float, static: bool) -> None:
        edge = (tr.header.frame_id.lstrip("/"), tr.child_frame_id.lstrip("/"))
        pose = rm.transform_of(tr.transform)
        if static:
            self._tf_static[edge] = pose
            return
        stamp = rm.stamp_ns(tr.header) / 1e9
        samples = self._tf.setdefault(edge, deque(maxlen=POSE_HISTORY))
        if samples and stamp < samples[-1].stamp - RESTART_JUMP_S:
            samples.clear()
        samples.append(_Timed(stamp, arrival, pose))

    def _restarted(self, role: str, stamp: float) -> None:
        """Start ``role``'s buffer afresh when its stamps jump back (the colour key counts the restart)."""
        newest = self._newest.get(role)
        if newest is not None and stamp < newest - RESTART_JUMP_S:
            {"colour": self._colour, "depth": self._depth, "pose": self._poses}[role].clear()
            if role == "colour":
                self.counters.restarts += 1
                self.counters.frames_dropped += len(self._ready)
                self._ready = []
            newest = None
        self._newest[role] = stamp if newest is None else max(newest, stamp)

    def _bad(self, problem: str) -> None:
        self.counters.messages_bad += 1
        self.counters.problem = problem

    # -- pairing ---------------------------------------------------------------------------------------------------
    def _pair(self) -> None:
        """Turn the waiting colour images whose depth and pose have arrived into frames (the newest are kept)."""
        tol = self.cfg.time_tolerance
        tree = self._tree() if self.cfg.poses == TF else None
        while self._colour:
            colour = self._colour[0]
            t = colour.stamp
            if not self._depth or self._depth[-1].stamp < t:
                break  # the depth stream has not passed t yet: its nearest image may still come
            pose = self._pose_at(t, tree)
            if pose is None:
                break
            self._colour.popleft()
            depth = min(self._depth, key=lambda d: abs(d.stamp - t))  # the nearest depth image
            c2w, pose_arrival = pose
            if abs(depth.stamp - t) > tol or c2w is None:
                self.counters.frames_unpaired += 1
                continue
            self.counters.frames_received += 1
            self._ready.append((colour, depth, c2w, max(colour.arrival, depth.arrival, pose_arrival)))
            if len(self._ready) > self.cfg.frames_per_round:
                self._ready.pop(0)
                self.counters.frames_dropped += 1
        self._bound_waiting()

    def _bound_waiting(self) -> None:
        """After pairing (so a burst that arrived between two rounds pairs whole): at most ``buffer_frames`` colour
        images keep waiting (the oldest are unpaired), and the depth images that could still be the nearest one."""
        while len(self._colour) > self.cfg.buffer_frames:
            self._colour.popleft()
            self.counters.frames_unpaired += 1
        if self._depth:
            oldest = self._colour[0].stamp if self._colour else self._depth[-1].stamp
            keep = 2 * self.cfg.buffer_frames + 2
            while len(self._depth) > 1 and (
                len(self._depth) > keep or self._depth[0].stamp < oldest - self.cfg.time_tolerance
            ):
                self._depth.popleft()

    def _pose_at(self, t: float, tree: TfTree | None) -> tuple[np.ndarray | None, float] | None:
        """(pose at ``t`` or None when none lies within the tolerance, its arrival); None while it may still come."""
        tol = self.cfg.time_tolerance
        if tree is None:
            if not self._poses or self._poses[-1].stamp < t:
                return None
            near = min(self._poses, key=lambda p: abs(p.stamp - t))
            return (near.value if abs(near.stamp - t) <= tol else None), near.arrival
        try:
            span = tree.span(self.cfg.world_frame, self.cfg.camera_frame)
            if span is not None and span[1] < t:
                return None
            poses, ok = tree.lookup(self.cfg.world_frame, self.cfg.camera_frame, np.array([t]), tol)
        except ValueError as err:  # the chain is not (yet) in the tree
            self.counters.problem = f"tf on {self.keys['tf']}: {err}"
            return None
        arrival = max((s[-1].arrival for s in self._tf.values() if s), default=0.0)
        return (poses[0] if ok[0] else None), arrival

    def _tree(self) -> TfTree:
        """The tf tree of the poses kept (rebuilt: the history per edge is bounded)."""
        tree = TfTree()
        for (parent, child), pose in self._tf_static.items():
            tree.add(parent, child, 0.0, pose, static=True)
        for (parent, child), samples in self._tf.items():
            for s in samples:
                tree.add(parent, child, s.stamp, s.value)
        return tree

    # -- frames ----------------------------------------------------------------------------------------------------
    def _frame(self, colour: _Timed, depth: _Timed, c2w: np.ndarray) -> Frame | None:
        """The :class:`Frame` of a pairing (images converted, intrinsics applied), or None (counted bad)."""
        cfg = self.cfg
        try:
            raw, units = depth.value  # [H, W] raw, units per metre
            rgb = rm.colour_array(colour.value).astype(np.float32) / 255.0  # [H, W, 3]
        except ValueError as err:
            self._bad(f"colour message on {self.keys['colour']}: {err}")
            return None
        h, w = raw.shape
        if cfg.intrinsics is not None:
            intr = cfg.intrinsics.resolve(w, h)
        elif self._camera is not None:
            intr = Intrinsics(*self._camera)
        else:
            self._bad(f"no CameraInfo on {self.keys['camera_info']} yet (or give [live] intrinsics)")
            return None
        problem = pose_problem(c2w)
        if (intr.width, intr.height) != (w, h) or rgb.shape[:2] != (h, w) or problem is not None:
            self._bad(
                f"pose at {colour.stamp:.3f} s: {problem}"
                if problem
                else f"colour {rgb.shape[1]}x{rgb.shape[0]}, depth {w}x{h} and intrinsics {intr.width}x"
                f"{intr.height} differ; publish registered depth or set [live] intrinsics"
            )
            return None
        depth_m = depth_to_metres(raw, cfg.depth_scale or units)  # [H, W] metres, 0 = missing
        if cfg.downscale != 1.0:
            intr = intr.scaled(cfg.downscale)
            rgb, depth_m = resize_rgb(rgb, intr.width, intr.height), resize_depth(depth_m, intr.width, intr.height)
        return Frame(index=self.counters.frames_received - 1, rgb=rgb, depth=depth_m, c2w=rigid(c2w), intrinsics=intr)
