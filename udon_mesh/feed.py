"""udon-feed: play one robot's share of a dataset (or a bag) as its live ROS 2 camera stream over Zenoh.

Every ``1 / fps`` seconds it publishes the next frame of agent N's share (``team.split``, as udon-agent would read
it from disk) on agent N's [live] keys, in the CDR encoding rmw_zenoh and zenoh-bridge-ros2dds carry
(:func:`udon_mesh.data.live.encode_frame`: the pose as tf or PoseStamped, CameraInfo, depth, colour), stamped with
the wall clock as a camera driver stamps its images. So ``udon-agent --source live`` and the whole live path run
without a robot. By default the feed connects to agent N's listen endpoints in agents.toml.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from transport.config import TransportConfig
from transport.stream import StreamPublisher
from udon_mesh.agent.config import TeamConfig, check_agent_id
from udon_mesh.data.live import TF, encode_frame
from udon_mesh.data.registry import open_dataset
from udon_mesh.data.splits import agent_frames
from udon_mesh.errors import ConfigError

DEPTH_ENCODINGS = ("16UC1", "32FC1")
PROGRESS_EVERY_S = 10.0  # seconds between progress lines


@dataclass(frozen=True)
class FeedConfig:
    """How udon-feed plays a robot's frames."""

    fps: float = 5.0  # frames per second published (the camera's rate)
    loop: bool = False  # after the last frame start again at the first (the stamps keep following the wall clock)
    depth_encoding: str = "16UC1"  # "16UC1" (millimetres, as RealSense and Kinect drivers publish) or "32FC1" (metres)
    wait_s: float = 60.0  # seconds to wait for a subscriber to every key before the first frame (0: do not wait)

    def __post_init__(self) -> None:
        if not self.fps > 0:
            raise ValueError(f"fps must be > 0 frames per second, got {self.fps}")
        if self.depth_encoding not in DEPTH_ENCODINGS:
            raise ValueError(f"depth_encoding must be one of {', '.join(DEPTH_ENCODINGS)}, got {self.depth_encoding!r}")
        if not self.wait_s >= 0:
            raise ValueError(f"wait_s must be >= 0 seconds, got {self.wait_s}")


def feed_transport(
    team: TeamConfig, agent_id: int, listen: list[str] | None, connect: list[str] | None
) -> TransportConfig:
    """The feed's endpoints: those given, else a connect to agent ``agent_id``'s listen endpoints in agents.toml."""
    if not listen and not connect:
        connect = list(team.entry(agent_id).listen or team.transport.listen)
        if not connect:
            raise ConfigError(
                f"agent {agent_id} has no fixed listen endpoint in {team.file or 'agents.toml'} to "
                "connect to; pass --connect with the agent's --listen endpoint (or --listen with one "
                "the agent connects to)"
            )
    return team.transport.with_endpoints(listen=listen or None, connect=connect or None)


def run(
    cfg: FeedConfig,
    team: TeamConfig,
    agent_id: int,
    dataset: str,
    transport: TransportConfig,
    *,
    log: Callable[[str], None] = print,
    stop: threading.Event | None = None,
) -> dict[str, Any]:
    """Publish agent ``agent_id``'s frames of ``dataset`` until they end (or for ever with ``loop``) or ``stop``;
    returns what was published."""
    stop = stop or threading.Event()
    check_agent_id(agent_id, team)
    ds = open_dataset(dataset, config_path=team.file)
    frames = agent_frames(len(ds), team.team.n_agents, agent_id, team.team.split)
    namespace = team.namespace(agent_id)
    keys = team.live.keys(namespace)
    used = [keys[r] for r in ("tf" if team.live.poses == TF else "pose", "camera_info", "depth", "colour")]
    log(
        f"udon-feed: agent {agent_id}'s {len(frames)} frames of {ds.name} at {cfg.fps:g} fps on {', '.join(used)} "
        f"(listen {list(transport.listen) or ['tcp/127.0.0.1:0']}, connect {list(transport.connect)})"
    )
    sent, began = 0, time.monotonic()
    with StreamPublisher(transport, used) as pub:
        if cfg.wait_s > 0 and not pub.wait_for_subscribers(used, cfg.wait_s, stop.is_set):
            if not stop.is_set():
                log(f"udon-feed: not every key has a subscriber after {cfg.wait_s:g} s; publishing anyway")
        began = next_at = last_log = time.monotonic()
        while not stop.is_set():
            if sent >= len(frames) and not cfg.loop:
                break
            if stop.wait(max(0.0, next_at - time.monotonic())):
                break
            frame = ds[frames[sent % len(frames)]]
            for key, payload in encode_frame(frame, time.time_ns(), team.live, namespace, cfg.depth_encoding):
                pub.put(key, payload)
            sent += 1
            now = time.monotonic()
            next_at = max(next_at + 1.0 / cfg.fps, now)  # never a burst to catch up: a camera does not
            if now - last_log >= PROGRESS_EVERY_S:
                log(f"udon-feed: {sent} frames published, {pub.bytes_out / 1e6:.1f} MB")
                last_log = now
        out = {
            "frames": sent,
            "seconds": round(time.monotonic() - began, 2),
            "bytes": pub.bytes_out,
            "namespace": namespace,
        }
    log(f"udon-feed: published {sent} frames in {out['seconds']:g} s ({out['bytes'] / 1e6:.1f} MB)")
    return out


def run_until_signal(
    cfg: FeedConfig,
    team: TeamConfig,
    agent_id: int,
    dataset: str,
    transport: TransportConfig,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """:func:`run`, stopped cleanly by SIGINT or SIGTERM."""
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        return run(cfg, team, agent_id, dataset, transport, log=log, stop=stop)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
