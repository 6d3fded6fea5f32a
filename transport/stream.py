"""StreamPublisher: a Zenoh session that publishes a robot's sensor stream on foreign keys (what udon-feed plays).

The keys are a robot's ROS 2 topics as rmw_zenoh / zenoh-bridge-ros2dds name them (``robot2/camera/color/image_raw``),
not the team's ``udon/<team>/...`` layout; the payloads are opaque bytes (ROS 2 CDR, made by the caller). An agent
subscribes to them on its own team session (``ZenohBus(streams=...)``). Sensor data is published as a camera driver
does: congestion control DROP (a slow subscriber loses frames, the publisher never waits), reliable otherwise.
Keys in ``cached`` keep their last sample for subscribers that come later (transient-local topics such as tf_static,
as rmw_zenoh publishes them: zenoh-ext's advanced publisher; ``ZenohBus(history=...)`` fetches it).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable

import zenoh
import zenoh.ext

from transport.config import TransportConfig, short_zenoh_error
from transport.session import TransportError, open_session, quietly
from udon_common.errors import ConfigError

WILDCARDS = ("*", "$*")


def check_concrete(key: str) -> str:
    """``key`` if a publisher can use it (no wildcard part, no empty part, no leading '/'), else ConfigError."""
    parts = key.split("/")
    if not key or any(not p for p in parts) or any(w in p for p in parts for w in WILDCARDS):
        raise ConfigError(
            f"cannot publish on {key!r}: a key to publish on is a/b/c, without a leading '/', empty "
            "parts or wildcards (* and ** only select keys to subscribe to)"
        )
    return key


class StreamPublisher:
    """Publishers on ``keys`` in one Zenoh session opened from ``cfg`` (its endpoints; the team name is unused)."""

    def __init__(self, cfg: TransportConfig, keys: Iterable[str], cached: Iterable[str] = ()) -> None:
        self.cfg = cfg
        self.keys = tuple(check_concrete(k) for k in keys)
        self.cached = tuple(check_concrete(k) for k in cached)
        self._session: zenoh.Session | None = None
        self._publishers: dict[str, zenoh.Publisher | zenoh.ext.AdvancedPublisher] = {}
        self.bytes_out = 0  # payload bytes handed to Zenoh

    def __enter__(self) -> StreamPublisher:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def open(self) -> StreamPublisher:
        session = self._session = open_session(self.cfg, timestamping=bool(self.cached))
        qos = dict(congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA)  # reliable
        try:
            self._publishers = {key: session.declare_publisher(key, **qos) for key in self.keys}
            cache = zenoh.ext.CacheConfig(max_samples=1)
            self._publishers.update(
                {
                    key: zenoh.ext.declare_advanced_publisher(
                        session, key, cache=cache, publisher_detection=True, **qos
                    )
                    for key in self.cached
                }
            )
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        """Undeclare the publishers, then close the session. Idempotent."""
        for pub in self._publishers.values():
            quietly(pub.undeclare)
        self._publishers.clear()
        if self._session is not None:
            quietly(self._session.close)
            self._session = None

    def put(self, key: str, payload: bytes) -> None:
        pub = self._publishers.get(key)
        if pub is None:
            raise TransportError(f"no publisher on {key!r}; open the StreamPublisher with that key")
        try:
            pub.put(payload)
        except zenoh.ZError as err:
            raise TransportError(f"cannot publish on {key}: {short_zenoh_error(err)}") from None
        self.bytes_out += len(payload)

    def matched(self, key: str) -> bool:
        """Whether a subscriber to ``key`` (not a cached key) is reachable now."""
        pub = self._publishers.get(key)
        return isinstance(pub, zenoh.Publisher) and pub.matching_status.matching

    def wait_for_subscribers(
        self, keys: Iterable[str], timeout: float, stop: Callable[[], bool] = lambda: False
    ) -> bool:
        """Block until a subscriber to each of ``keys`` (not cached keys) is reachable (True), ``timeout`` seconds
        pass or ``stop()`` (False). Each key's route comes on its own: one matched key says nothing of the others."""
        pubs = [self._publishers[k] for k in keys]
        matched = threading.Event()  # set on any change; the loop checks every key again
        listeners = [p.declare_matching_listener(lambda status: matched.set()) for p in pubs]
        try:
            deadline = time.monotonic() + timeout
            while not all(p.matching_status.matching for p in pubs):
                left = deadline - time.monotonic()
                if left <= 0 or stop():
                    return False
                matched.wait(min(0.2, left))
                matched.clear()
            return True
        finally:
            for listener in listeners:
                quietly(listener.undeclare)
