"""The live stream (udon_mesh/data/live.py): CDR frames in, paired frames out; newest kept, drops, pauses, restarts."""

from __future__ import annotations

import numpy as np
import pytest
import tomli_w

from udon_mesh.data import ros_cdr
from udon_mesh.data import ros_messages as rm
from udon_mesh.data.frame import Frame, Intrinsics
from udon_mesh.data.images import IntrinsicsConfig
from udon_mesh.data.live import LiveConfig, LiveStream, encode_frame, namespace_of
from udon_mesh.errors import ConfigError

NS = "robot0"
T0 = 1_700_000_000.0  # seconds: the stamps of the first frame


def frame(k: int, w: int = 16, h: int = 12) -> Frame:
    rng = np.random.default_rng(k)
    c2w = np.eye(4)
    c2w[:3, 3] = (0.1 * k, 0.0, 1.0)
    return Frame(
        k,
        rng.random((h, w, 3)).astype(np.float32),
        rng.uniform(0.5, 3.0, (h, w)).astype(np.float32),
        c2w,
        Intrinsics(20.0, 21.0, w / 2 - 0.5, h / 2 - 0.5, w, h),
    )


def feed(stream: LiveStream, msgs: list[tuple[str, bytes]], arrival: float, skip: tuple[str, ...] = ()) -> None:
    roles = {key: role for role, key in stream.keys.items()}
    for key, payload in msgs:
        if roles[key] not in skip:
            stream.put(roles[key], payload, arrival)


def newest(frames: list) -> object:
    """The newest of the frames a take returned (None: it returned none)."""
    return frames[-1] if frames else None


def publish(stream: LiveStream, k: int, t: float, skip: tuple[str, ...] = (), **kw) -> None:
    feed(stream, encode_frame(frame(k), int(t * 1e9), stream.cfg, NS, **kw), t + 0.01, skip)


@pytest.mark.parametrize("poses, depth", [("tf", "16UC1"), ("camera/pose", "32FC1")])
def test_a_frame_survives_the_round_trip(poses, depth):
    stream = LiveStream(LiveConfig(poses=poses), NS)
    publish(stream, 3, T0, depth_encoding=depth)
    got = newest(stream.take(T0 + 0.05))
    want = frame(3)
    assert got is not None and got.intrinsics == want.intrinsics
    np.testing.assert_allclose(got.rgb, want.rgb, atol=0.5 / 255 + 1e-6)
    np.testing.assert_allclose(got.depth, want.depth, atol=0.0005 + 1e-6 if depth == "16UC1" else 1e-6)
    np.testing.assert_allclose(got.c2w, want.c2w, atol=1e-9)
    c = stream.counters
    assert (c.frames_received, c.frames_dropped, c.messages_bad) == (1, 0, 0)
    assert c.lag_s == pytest.approx(0.04) and c.age_s == pytest.approx(0.05)
    assert stream.take(T0 + 0.1) == []  # taken once


def test_the_newest_frames_are_kept_and_the_others_counted_dropped():
    stream = LiveStream(LiveConfig(frames_per_round=3), NS)
    for k in range(5):
        publish(stream, k, T0 + 0.2 * k)
    got = stream.take(T0 + 1.0)
    assert [f.c2w[0, 3] for f in got] == pytest.approx([0.2, 0.3, 0.4])  # frames 2, 3, 4, oldest first
    assert (stream.counters.frames_received, stream.counters.frames_dropped) == (5, 2)
    assert stream.take(T0 + 1.1) == []


def test_a_burst_longer_than_the_buffer_pairs_whole_between_two_takes():
    """A round slower than the camera: 12 frames (more than buffer_frames, 8) arrive before one take; all pair."""
    stream = LiveStream(LiveConfig(frames_per_round=16), NS)
    for k in range(12):
        publish(stream, k, T0 + 0.2 * k)
    got = stream.take(T0 + 3.0)
    assert len(got) == 12 and (stream.counters.frames_received, stream.counters.frames_unpaired) == (12, 0)


def test_pairing_takes_the_nearest_depth_within_the_tolerance():
    stream = LiveStream(LiveConfig(time_tolerance=0.05), NS)
    publish(stream, 0, T0, skip=("depth",))
    depth_only = [
        m for m in encode_frame(frame(1), int((T0 + 0.03) * 1e9), stream.cfg, NS) if m[0] == stream.keys["depth"]
    ]
    feed(stream, depth_only, T0 + 0.04)
    assert stream.take(T0 + 0.1)  # depth 30 ms away: paired (the depth stream has passed T0)
    publish(stream, 2, T0 + 1.0, skip=("depth",))
    far = [m for m in encode_frame(frame(2), int((T0 + 1.2) * 1e9), stream.cfg, NS) if m[0] == stream.keys["depth"]]
    feed(stream, far, T0 + 1.2)
    assert stream.take(T0 + 1.3) == []
    assert stream.counters.frames_unpaired == 1  # 200 ms from the nearest depth image


def test_a_colour_image_waits_for_its_depth_and_pose():
    stream = LiveStream(LiveConfig(), NS)
    publish(stream, 0, T0, skip=("depth", "tf"))
    assert stream.take(T0 + 0.1) == [] and stream.counters.frames_unpaired == 0  # still waiting
    publish(stream, 0, T0, skip=("colour",))
    assert stream.take(T0 + 0.2)


def test_a_pause_yields_nothing_and_the_stream_then_goes_on():
    stream = LiveStream(LiveConfig(), NS)
    publish(stream, 0, T0)
    assert stream.take(T0 + 0.1)
    for dt in (1.0, 5.0, 30.0):
        assert stream.take(T0 + dt) == []
    publish(stream, 1, T0 + 31.0)
    assert stream.take(T0 + 31.1)
    assert stream.counters.frames_received == 2 and stream.counters.restarts == 0


def test_a_publisher_that_starts_again_with_older_stamps_is_followed():
    stream = LiveStream(LiveConfig(), NS)
    for k in range(3):
        publish(stream, k, T0 + 100 + k)
    assert stream.take(T0 + 103)
    for k in range(2):  # the bag plays again from its start
        publish(stream, k, T0 + k)
        got = newest(stream.take(T0 + k + 0.1))
        assert got is not None and got.c2w[0, 3] == pytest.approx(0.1 * k)
    assert stream.counters.restarts == 1


def test_corrupt_messages_are_counted_and_skipped():
    stream = LiveStream(LiveConfig(), NS)
    stream.put("colour", b"\x00\x01garbage", T0)
    stream.put("tf", b"", T0)
    publish(stream, 0, T0 + 0.5)
    assert stream.take(T0 + 1)
    assert stream.counters.messages_bad == 2 and "colour" in stream.counters.problem


def test_intrinsics_come_from_camera_info_unless_configured():
    stream = LiveStream(LiveConfig(intrinsics=IntrinsicsConfig(30.0, 31.0, 8.0, 6.0)), NS)
    publish(stream, 0, T0, skip=("camera_info",))
    got = newest(stream.take(T0 + 0.1))
    assert got is not None and got.intrinsics == Intrinsics(30.0, 31.0, 8.0, 6.0, 16, 12)
    bare = LiveStream(LiveConfig(), NS)
    publish(bare, 0, T0, skip=("camera_info",))
    assert bare.take(T0 + 0.1) == [] and bare.counters.messages_bad == 1
    text = bare.waiting_for()
    assert "missing: camera info on robot0/camera/color/camera_info" in text
    assert "colour robot0/camera/color/image_raw: 1 messages" in text


def test_a_downscaled_stream_shrinks_images_and_intrinsics():
    stream = LiveStream(LiveConfig(downscale=2.0), NS)
    publish(stream, 0, T0)
    got = newest(stream.take(T0 + 0.1))
    assert got.rgb.shape == (6, 8, 3) and got.depth.shape == (6, 8) and got.intrinsics.width == 8


def test_the_inbox_is_bounded():
    stream = LiveStream(LiveConfig(), NS)
    for _ in range(70):
        stream.put("tf", b"x", T0)
    assert stream.counters.messages_dropped == 6 and stream.counters.messages["tf"] == 70


def test_keys_and_namespaces():
    cfg = LiveConfig(colour="/camera/color/image_raw/compressed", poses="/slam/pose")
    assert cfg.keys("robot2") == {
        "colour": "robot2/camera/color/image_raw/compressed",
        "depth": "robot2/camera/aligned_depth_to_color/image_raw",
        "camera_info": "robot2/camera/color/camera_info",
        "pose": "robot2/slam/pose",
    }
    assert LiveConfig().keys("")["tf"] == "tf"
    assert namespace_of(LiveConfig(), 2) == "robot2" and namespace_of(LiveConfig(), 2, "/scout/") == "scout"


@pytest.mark.parametrize("key", ["camera/color/image_raw/compressed", "camera/color/image_raw/compressed/**"])
def test_compressed_colour_on_an_image_transport_key(key):
    cfg = LiveConfig(colour=key)
    stream = LiveStream(cfg, NS)
    f = frame(0)
    msgs = [m for m in encode_frame(f, int(T0 * 1e9), cfg, NS) if m[0] != stream.keys["colour"]]
    png = rm.compressed_message(ros_cdr.cdr_types(), np.round(f.rgb * 255).astype(np.uint8), "png", int(T0 * 1e9), "c")
    feed(stream, msgs + [(stream.keys["colour"], ros_cdr.encode(png))], T0)
    got = newest(stream.take(T0 + 0.1))
    assert got is not None
    np.testing.assert_allclose(got.rgb, f.rgb, atol=0.5 / 255 + 1e-6)


def test_bad_settings_are_config_errors():
    from udon_common.conf import parse_dataclass

    with pytest.raises(ConfigError, match="`bounds` must be"):
        parse_dataclass(LiveConfig, {"bounds": [[0, 0], [1, 1]]}, where="live")
    with pytest.raises(ConfigError, match="buffer_frames"):
        parse_dataclass(LiveConfig, {"buffer_frames": 0}, where="live")


def test_agents_toml_live_section_and_namespaces(tmp_path):
    from udon_mesh.agent.config import load_team_config

    def team(doc: dict):
        (tmp_path / "agents.toml").write_text(tomli_w.dumps(doc))
        return load_team_config(tmp_path / "agents.toml")

    t = team(
        {
            "team": {"n_agents": 3},
            "agents": [{"id": 1, "namespace": "/scout"}],
            "live": {"bounds": [[-1, -1, -1], [1, 1, 1]], "poses": "slam/pose", "time_tolerance": 0.02},
        }
    )
    assert (t.namespace(0), t.namespace(1), t.namespace(2)) == ("robot0", "scout", "robot2")
    assert t.live_bounds().hi == (1, 1, 1) and t.live.keys("scout")["pose"] == "scout/slam/pose"
    with pytest.raises(ConfigError, match="needs `bounds"):
        team({}).live_bounds()
    with pytest.raises(ConfigError, match="unknown key 'live.topic'"):
        team({"live": {"topic": "x"}})
