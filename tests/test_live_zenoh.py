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

from transport.bus import TransportError, ZenohBus
from transport.config import TransportConfig
from transport.stream import StreamPublisher, check_concrete
from udon_mesh.data.live import LiveConfig, LiveStream, encode_frame
from udon_mesh.errors import ConfigError

pytestmark = pytest.mark.timeout(60)
TEAM = "livetest"


class Receiver:
    """A bus (agent 0) whose stream subscriptions feed a LiveStream; ``arrived`` counts colour payloads."""

    def __init__(self, cfg: LiveConfig, namespace: str, port: int):
        self.stream = LiveStream(cfg, namespace)
        self.colours = 0
        self.cond = threading.Condition()
        sinks = {key: (lambda payload, role=role: self._put(role, payload)) for role, key in self.stream.keys.items()}
        self.bus = ZenohBus(TransportConfig(team=TEAM, listen=(endpoint(port),)), 0, receive=(), streams=sinks).open()

    def _put(self, role: str, payload: bytes) -> None:
        self.stream.put(role, payload, time.time())
        with self.cond:
            self.colours += role == "colour"
            self.cond.notify_all()

    def wait_colours(self, n: int, timeout: float) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: self.colours >= n, timeout)


def publish(pub: StreamPublisher, cfg: LiveConfig, namespace: str, ks: range) -> None:
    for k in ks:
        for key, payload in encode_frame(frame(k), int((1e9 + k) * 1e9), cfg, namespace):
            pub.put(key, payload)


def send_and_take(rx: Receiver, cfg: LiveConfig, namespace: str, port: int, n: int):
    """Publish frames 0..n-1 on ``cfg``'s keys once ``rx`` subscribes; the frame ``rx`` then takes."""
    keys = [k for r, k in cfg.keys(namespace).items() if r != "tf_static"]
    with StreamPublisher(TransportConfig(team="feed", connect=(endpoint(port),)), keys) as pub:
        assert pub.wait_for_subscriber(cfg.keys(namespace)["colour"], timeout=30)
        publish(pub, cfg, namespace, range(n))
        assert rx.wait_colours(n, timeout=20)
        return rx.stream.take(time.time())


def test_frames_cross_zenoh_as_cdr_and_the_newest_is_taken():
    port, cfg = free_port(), LiveConfig()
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
        assert got is not None and rx.stream.counters.frames_received == 1
    finally:
        rx.bus.close()


def test_a_publisher_needs_concrete_keys():
    assert check_concrete("robot0/camera/color/image_raw") == "robot0/camera/color/image_raw"
    for bad in ("robot0/camera/**", "/robot0/camera", "robot0//camera", ""):
        with pytest.raises(ConfigError, match="cannot publish on"):
            check_concrete(bad)


def test_a_bad_subscription_key_is_a_clear_error():
    with pytest.raises(TransportError, match="cannot subscribe to 'robot0//camera'"):
        ZenohBus(TransportConfig(team=TEAM, listen=(endpoint(free_port()),)), 0, receive=(),
                 streams={"robot0//camera": lambda payload: None}).open()
