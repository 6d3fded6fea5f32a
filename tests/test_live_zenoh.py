"""Live frames over real Zenoh on loopback: CDR bytes from a StreamPublisher to a bus's stream subscriptions.

Sessions use explicit tcp/127.0.0.1 endpoints with multicast scouting off (the TransportConfig defaults); the
publisher waits on Zenoh's matching status for the subscriber, and the test waits on the arrivals, never on sleeps.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from procs.harness import endpoint, free_port
from test_live import frame

from transport.bus import ZenohBus
from transport.config import TransportConfig
from transport.session import TransportError
from transport.stream import StreamPublisher, check_concrete
from udon_mesh import feed
from udon_mesh.agent.config import TeamConfig, TeamSection
from udon_mesh.data import ros_cdr
from udon_mesh.data import ros_messages as rm
from udon_mesh.data.live import LiveConfig, LiveStream, encode_frame
from udon_mesh.data.registry import open_dataset
from udon_mesh.data.rosbag_writer import write_bag
from udon_mesh.data.synthetic import SyntheticRoom
from udon_mesh.errors import ConfigError

pytestmark = pytest.mark.timeout(60)
TEAM = "livetest"


class Receiver:
    """A bus (agent 0) whose stream subscriptions feed a LiveStream; ``arrived`` counts the payloads per role."""

    def __init__(self, cfg: LiveConfig, namespace: str, port: int, *, connect: bool = False):
        self.stream = LiveStream(cfg, namespace)
        self.arrived: dict[str, int] = {}
        self.cond = threading.Condition()
        sinks = {key: (lambda payload, role=role: self._put(role, payload)) for role, key in self.stream.keys.items()}
        where = {"connect" if connect else "listen": (endpoint(port),)}
        history = [self.stream.keys["tf_static"]] if "tf_static" in self.stream.keys else []
        self.bus = ZenohBus(TransportConfig(team=TEAM, **where), 0, receive=(), streams=sinks, history=history).open()

    def _put(self, role: str, payload: bytes) -> None:
        self.stream.put(role, payload, time.time())
        with self.cond:
            self.arrived[role] = self.arrived.get(role, 0) + 1
            self.cond.notify_all()

    def wait(self, role: str, n: int, timeout: float) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: self.arrived.get(role, 0) >= n, timeout)


def publish(pub: StreamPublisher, cfg: LiveConfig, namespace: str, ks: range) -> None:
    for k in ks:
        for key, payload in encode_frame(frame(k), int((1e9 + k) * 1e9), cfg, namespace):
            pub.put(key, payload)


def send_and_take(rx: Receiver, cfg: LiveConfig, namespace: str, port: int, n: int):
    """Publish frames 0..n-1 on ``cfg``'s keys once ``rx`` subscribes; the frame ``rx`` then takes."""
    roles = {r: k for r, k in cfg.keys(namespace).items() if r != "tf_static"}
    with StreamPublisher(TransportConfig(team="feed", connect=(endpoint(port),)), roles.values()) as pub:
        assert pub.wait_for_subscribers(roles.values(), timeout=30)
        publish(pub, cfg, namespace, range(n))
        for role in roles:  # keys are independent routes: wait for every one, whatever order they come in
            assert rx.wait(role, n, timeout=20), (role, rx.arrived)
        frames = rx.stream.take(time.time())
        return frames[-1] if frames else None


def test_frames_cross_zenoh_as_cdr_and_the_newest_is_taken():
    port, cfg = free_port(), LiveConfig(frames_per_round=1)
    rx = Receiver(cfg, "robot0", port)
    try:
        got = send_and_take(rx, cfg, "robot0", port, 3)
        assert got is not None
        np.testing.assert_allclose(got.c2w, frame(2).c2w, atol=1e-9)
        np.testing.assert_allclose(got.depth, frame(2).depth, atol=0.0005 + 1e-6)
        assert got.intrinsics == frame(2).intrinsics
        c = rx.stream.counters
        assert (c.frames_received, c.frames_dropped, c.messages_bad) == (3, 2, 0)
        assert c.messages == {"colour": 3, "depth": 3, "camera_info": 3, "tf": 3, "tf_static": 0}
    finally:
        rx.bus.close()


def test_a_wildcard_key_takes_rmw_zenoh_style_keys_with_the_type_after_the_topic():
    port = free_port()
    suffix = "sensor_msgs::msg::dds_::Image_/RIHS01_0123"
    sub = LiveConfig(namespace="0/robot{id}", colour="camera/color/image_raw/**", poses="camera/pose/**")
    pub_cfg = LiveConfig(namespace="0/robot{id}", colour=f"camera/color/image_raw/{suffix}", poses="camera/pose/x")
    rx = Receiver(sub, "0/robot1", port)
    try:
        got = send_and_take(rx, pub_cfg, "0/robot1", port, 1)
        assert got is not None and rx.stream.counters.frames_received == 1, rx.stream.waiting_for()
    finally:
        rx.bus.close()


def test_a_static_transform_published_before_the_agent_subscribed_still_reaches_it():
    """tf_static is transient local: published once, with a cache, long before a late subscriber comes."""
    port, cfg = free_port(), LiveConfig(camera_frame="optical")
    mount = np.eye(4)
    mount[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # camera_link -> optical axes (REP 103 -> OpenCV)
    keys = cfg.keys("robot0")
    moving = LiveConfig(camera_frame="camera_link")  # the same keys; tf gives map -> camera_link
    static = ros_cdr.encode(rm.tf_message(ros_cdr.cdr_types(), [("camera_link", "optical", mount)], 0))
    with StreamPublisher(
        TransportConfig(team="feed", listen=(endpoint(port),)),
        [k for r, k in keys.items() if r != "tf_static"],
        cached=[keys["tf_static"]],
    ) as pub:
        pub.put(keys["tf_static"], static)  # nobody subscribes yet
        rx = Receiver(cfg, "robot0", port, connect=True)
        try:
            assert rx.wait("tf_static", 1, timeout=20)  # from the publisher's cache
            assert pub.wait_for_subscribers([k for r, k in keys.items() if r != "tf_static"], timeout=30)
            publish(pub, moving, "robot0", range(1))
            for role in ("colour", "depth", "tf", "camera_info"):
                assert rx.wait(role, 1, timeout=20), (role, rx.arrived)
            got = (rx.stream.take(time.time()) or [None])[-1]
            assert got is not None, rx.stream.waiting_for()
            np.testing.assert_allclose(got.c2w, frame(0).c2w @ mount, atol=1e-9)
        finally:
            rx.bus.close()


def test_udon_feed_plays_a_bag_as_the_robot_would(tmp_path):
    """feed.run (what udon-feed runs) publishes a ROS 1 bag's frames; what arrives is the bag's last frame."""
    bag = write_bag(SyntheticRoom(n_frames=4, width=32, height=24, cache_dir=tmp_path), tmp_path / "room.bag")
    want = open_dataset(str(bag))[3]
    team, port = TeamConfig(team=TeamSection(n_agents=1)), free_port()
    rx = Receiver(team.live, team.namespace(0), port)
    try:
        out = feed.run(
            feed.FeedConfig(fps=20.0, wait_s=30.0),
            team,
            0,
            str(bag),
            TransportConfig(connect=(endpoint(port),)),
            log=lambda line: None,
        )
        assert out["frames"] == 4
        for role in ("colour", "depth", "tf", "camera_info"):
            assert rx.wait(role, 4, timeout=20), (role, rx.arrived)
        got = (rx.stream.take(time.time()) or [None])[-1]
    finally:
        rx.bus.close()
    assert got is not None and rx.stream.counters.frames_received == 4, rx.stream.waiting_for()
    np.testing.assert_allclose(got.c2w, want.c2w, atol=1e-6)
    np.testing.assert_allclose(got.depth, want.depth, atol=0.0005 + 1e-6)
    np.testing.assert_allclose(got.rgb, want.rgb, atol=0.5 / 255 + 1e-6)
    assert got.intrinsics == want.intrinsics


def test_a_publisher_needs_concrete_keys():
    assert check_concrete("robot0/camera/color/image_raw") == "robot0/camera/color/image_raw"
    for bad in ("robot0/camera/**", "/robot0/camera", "robot0//camera", ""):
        with pytest.raises(ConfigError, match="cannot publish on"):
            check_concrete(bad)


def test_a_bad_subscription_key_is_a_clear_error():
    with pytest.raises(TransportError, match="cannot subscribe to 'robot0//camera'"):
        ZenohBus(
            TransportConfig(team=TEAM, listen=(endpoint(free_port()),)),
            0,
            receive=(),
            streams={"robot0//camera": lambda payload: None},
        ).open()
