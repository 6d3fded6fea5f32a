"""Per-edge link model: delivery probability, bandwidth token bucket, latency, up/down.

One implementation for both drivers: the simulator drives a :class:`Link` with simulated seconds, the agent
daemon (through :class:`transport.node.Node`) with ``time.monotonic()``. A link never reads a clock itself.

Model of one directed edge ``src -> dst`` (UDON's communication model: every agent tries to send to every
neighbour each round, each attempt succeeds with some probability):

* a token bucket refilled at ``rate_bytes_per_s`` holds at most ``max(rate * burst_s, size of the queued
  message)`` bytes; a message waits until the bucket covers its size, so a message larger than what the link
  carries before the next attempt is delayed;
* at most one message waits: a newer message replaces an older one still queued (stale maps are useless);
* when a message leaves the bucket one uniform draw decides delivered (``< success``) or dropped;
* a delivered message appears ``latency_s`` after it left; a down link drops everything.
"""

from __future__ import annotations

import dataclasses
import hashlib
import heapq
import json
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from udon_common.conf import parse_dataclass
from udon_common.errors import ConfigError

BURST_S = 1.0  # bucket capacity in seconds of traffic (a 1 s burst, see the module docstring)


@dataclass(frozen=True)
class LinkPolicy:
    """How one directed edge behaves."""

    success: float = 1.0  # probability that a message leaving the bucket is delivered
    rate_bytes_per_s: float | None = None  # bandwidth cap in bytes/s; None = unlimited
    latency_s: float = 0.0  # seconds between leaving the bucket and arriving
    up: bool = True  # False: the edge drops every message (partition / cut link)
    budget_bytes: int | None = None  # bytes per map message on this edge; unset: [transport] map_budget, or the rate's

    def __post_init__(self) -> None:
        if self.budget_bytes is not None and not self.budget_bytes > 0:
            raise ValueError(f"budget_bytes must be > 0 (or unset), got {self.budget_bytes}")
        if not 0.0 <= self.success <= 1.0:
            raise ValueError(f"success must be a probability in [0, 1], got {self.success}")
        if self.rate_bytes_per_s is not None and not self.rate_bytes_per_s > 0:
            raise ValueError(f"rate_bytes_per_s must be > 0 (or None for unlimited), got {self.rate_bytes_per_s}")
        if not self.latency_s >= 0:
            raise ValueError(f"latency_s must be >= 0, got {self.latency_s}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(data: dict[str, Any], *, where: str = "policy") -> LinkPolicy:
        """Strict parse (unknown keys and wrong types raise :class:`ConfigError` naming ``where``)."""
        return parse_dataclass(LinkPolicy, data, where=where)

    def describe(self) -> str:
        """Short human form, e.g. ``up p=0.05 200.0kB/s 50ms``."""
        if not self.up:
            return "DOWN"
        rate = "unlimited" if self.rate_bytes_per_s is None else format_rate(self.rate_bytes_per_s)
        budget = "" if self.budget_bytes is None else f" {self.budget_bytes}B/msg"
        return f"up p={self.success:g} {rate} {self.latency_s * 1000:g}ms{budget}"


@dataclass
class LinkStats:
    """Counters of one link (messages and bytes)."""

    offered: int = 0  # messages handed to offer()
    delivered: int = 0  # messages returned by poll()
    dropped: int = 0  # lost: success draw failed, link down, or in flight when the link went down
    replaced: int = 0  # queued messages superseded by a newer one before they left the bucket
    bytes_offered: int = 0
    bytes_delivered: int = 0
    last_delivery_time: float | None = None  # clock time at which the last delivered message arrived

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class Link:
    """One directed edge, deterministic given ``seed`` and the sequence of ``now`` values it is driven with."""

    def __init__(
        self,
        policy: LinkPolicy | None = None,
        *,
        seed: int | np.random.Generator | None = 0,
        now: float = 0.0,
        burst_s: float = BURST_S,
    ):
        self.policy = policy or LinkPolicy()
        self.stats = LinkStats()
        self._rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        self._burst_s = burst_s
        self._t = now  # clock time up to which the bucket has been refilled
        self._tokens = self._idle_capacity()  # bytes the bucket holds at _t (a new link starts full)
        self._queued: bytes | None = None  # the one message waiting for tokens
        self._in_flight: list[tuple[float, int, bytes]] = []  # heap of (arrival time, sequence, payload)
        self._seq = 0

    # -- driving the link ------------------------------------------------------------------------------------
    def offer(self, payload: bytes, now: float) -> None:
        """Hand ``payload`` to the link at clock time ``now`` (replaces a message still waiting for tokens)."""
        self._advance(now)
        self.stats.offered += 1
        self.stats.bytes_offered += len(payload)
        if not self.policy.up:
            self.stats.dropped += 1
            return
        if self._queued is not None:
            self.stats.replaced += 1
        self._queued = bytes(payload)
        self._release_if_covered(now)

    def poll(self, now: float) -> list[bytes]:
        """Messages that have arrived by ``now``, in arrival order."""
        self._advance(now)
        out = []
        while self._in_flight and self._in_flight[0][0] <= now:
            due, _, payload = heapq.heappop(self._in_flight)
            self.stats.delivered += 1
            self.stats.bytes_delivered += len(payload)
            self.stats.last_delivery_time = due
            out.append(payload)
        return out

    def set_policy(self, policy: LinkPolicy, now: float | None = None) -> None:
        """Switch to ``policy`` (at ``now`` if given: the bucket is refilled under the old rate up to ``now``).

        Taking a link down loses the queued message and every message in flight.
        """
        if now is not None:
            self._advance(now)
        self.policy = policy
        if not policy.up:
            lost = len(self._in_flight) + (self._queued is not None)
            self.stats.dropped += lost
            self._in_flight.clear()
            self._queued = None
        self._tokens = min(self._tokens, self._capacity())
        if now is not None:
            self._release_if_covered(now)

    # -- inspection ------------------------------------------------------------------------------------------
    @property
    def queued_bytes(self) -> int:
        """Size of the message waiting for tokens (0 if none)."""
        return 0 if self._queued is None else len(self._queued)

    @property
    def in_flight(self) -> int:
        """Messages that left the bucket and have not arrived yet."""
        return len(self._in_flight)

    def next_event_time(self) -> float | None:
        """Earliest clock time at which poll() can return something new (None: nothing pending)."""
        times = [self._in_flight[0][0]] if self._in_flight else []
        if self._queued is not None and self.policy.rate_bytes_per_s is not None:
            wait = max(0.0, len(self._queued) - self._tokens) / self.policy.rate_bytes_per_s
            times.append(self._t + wait + self.policy.latency_s)
        return min(times) if times else None

    # -- internals -------------------------------------------------------------------------------------------
    def _idle_capacity(self) -> float:
        rate = self.policy.rate_bytes_per_s
        return float("inf") if rate is None else rate * self._burst_s

    def _capacity(self) -> float:
        return max(self._idle_capacity(), float(self.queued_bytes))

    def _advance(self, now: float) -> None:
        """Refill the bucket up to ``now``; the queued message leaves at the instant the bucket covers it."""
        if now < self._t:
            raise ValueError(f"link clock went backwards: now={now} < {self._t}; drive a Link with one clock")
        rate = self.policy.rate_bytes_per_s
        if rate is None:
            self._t = now
            return
        if self._queued is not None:
            size = len(self._queued)
            t_leave = self._t + max(0.0, size - self._tokens) / rate
            if t_leave <= now:
                self._tokens = max(0.0, self._tokens + (t_leave - self._t) * rate - size)
                self._t = t_leave
                self._depart(t_leave)
        self._tokens = min(self._capacity(), self._tokens + (now - self._t) * rate)
        self._t = now

    def _release_if_covered(self, now: float) -> None:
        if self._queued is None:
            return
        size = len(self._queued)
        if self.policy.rate_bytes_per_s is None:
            self._depart(now)
        elif self._tokens >= size:
            self._tokens -= size
            self._depart(now)
            self._tokens = min(self._tokens, self._capacity())

    def _depart(self, t: float) -> None:
        payload, self._queued = self._queued, None
        assert payload is not None
        if self._rng.random() < self.policy.success:
            heapq.heappush(self._in_flight, (t + self.policy.latency_s, self._seq, payload))
            self._seq += 1
        else:
            self.stats.dropped += 1


@dataclass
class LinkTable:
    """Policies of every directed edge of a team: a default plus explicit per-edge overrides.

    A partition is explicit too: :meth:`partition` cuts the edges between an agent and the ``others`` named.
    ``version`` orders tables written by different processes (udon-link bumps it); between two tables of the
    same version the one with the larger :meth:`digest` wins, so every agent makes the same choice.
    The wire form (codec kind ``link_table``) is :meth:`edges` plus the version; the default stays local config.
    """

    default: LinkPolicy = field(default_factory=LinkPolicy)
    overrides: dict[tuple[int, int], LinkPolicy] = field(default_factory=dict)  # (src, dst) -> policy
    version: int = 0

    def policy(self, src: int, dst: int) -> LinkPolicy:
        """The effective policy of edge ``src -> dst``."""
        return self.overrides.get((src, dst), self.default)

    def set(self, src: int, dst: int, **changes: Any) -> LinkPolicy:
        """Override fields of edge ``src -> dst`` (others keep their current value); returns the new policy."""
        _check_edge(src, dst)
        pol = dataclasses.replace(self.policy(src, dst), **changes)
        self.overrides[(src, dst)] = pol
        return pol

    def drop(self, src: int, dst: int) -> None:
        """Cut edge ``src -> dst``."""
        self.set(src, dst, up=False)

    def restore(self, src: int, dst: int) -> None:
        """Bring edge ``src -> dst`` back up (its success/rate/latency stay)."""
        self.set(src, dst, up=True)

    def reset(self, src: int, dst: int) -> None:
        """Forget the override of edge ``src -> dst`` (back to the default)."""
        self.overrides.pop((src, dst), None)

    def partition(self, agent: int, others: Iterable[int]) -> None:
        """Cut every edge between ``agent`` and each of ``others``, both directions."""
        for other in set(others) - {agent}:
            self.drop(agent, other)
            self.drop(other, agent)

    def heal(self, agent: int, others: Iterable[int]) -> None:
        """Bring every edge between ``agent`` and ``others`` back up (also edges cut one by one)."""
        for other in set(others) - {agent}:
            self.restore(agent, other)
            self.restore(other, agent)

    def agents(self) -> set[int]:
        """Every agent named by an override."""
        return {a for edge in self.overrides for a in edge}

    def edges(self) -> list[dict[str, Any]]:
        """The overrides as plain dicts ``{src, dst, success, rate_bytes_per_s, latency_s, up}``, sorted."""
        return [{"src": s, "dst": d, **p.to_dict()} for (s, d), p in sorted(self.overrides.items())]

    def digest(self) -> str:
        """Content hash of :meth:`edges` (tie-break between tables of equal version)."""
        return hashlib.sha256(json.dumps(self.edges(), sort_keys=True).encode()).hexdigest()

    def newer_than(self, other: LinkTable) -> bool:
        return (self.version, self.digest()) > (other.version, other.digest())

    def copy(self) -> LinkTable:
        return LinkTable(self.default, dict(self.overrides), self.version)

    @staticmethod
    def from_edges(
        edges: Iterable[dict[str, Any]], *, default: LinkPolicy | None = None, version: int = 0, where: str = "edges"
    ) -> LinkTable:
        """Inverse of :meth:`edges`; strict (errors name the entry). Fields absent from an entry take the
        default's value."""
        table = LinkTable(default=default or LinkPolicy(), version=version)
        for i, edge in enumerate(edges):
            if not isinstance(edge, dict):
                raise ConfigError(f"'{where}[{i}]' must be a table with src, dst and policy fields")
            edge = dict(edge)
            src = _int(edge.pop("src", None), f"{where}[{i}].src")
            dst = _int(edge.pop("dst", None), f"{where}[{i}].dst")
            try:
                _check_edge(src, dst)
            except ValueError as err:
                raise ConfigError(f"'{where}[{i}]': {err}") from None
            base = {**table.default.to_dict(), **edge}
            table.overrides[(src, dst)] = LinkPolicy.from_dict(base, where=f"{where}[{i}]")
        return table

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (msgpack/JSON/TOML friendly): ``{"version", "default", "edges"}``."""
        return {"version": self.version, "default": self.default.to_dict(), "edges": self.edges()}

    @staticmethod
    def from_dict(data: dict[str, Any], *, where: str = "links") -> LinkTable:
        """Inverse of :meth:`to_dict` (every key optional); strict (errors name the key)."""
        if not isinstance(data, dict):
            raise ConfigError(f"'{where}' must be a table, got {type(data).__name__}")
        unknown = sorted(set(data) - {"version", "default", "edges"})
        if unknown:
            raise ConfigError(f"unknown key '{where}.{unknown[0]}'; known keys are: default, edges, version")
        default = LinkPolicy.from_dict(data.get("default", {}), where=f"{where}.default")
        edges = data.get("edges", [])
        if not isinstance(edges, list):
            raise ConfigError(f"'{where}.edges' must be an array of tables")
        version = _int(data.get("version", 0), f"{where}.version")
        return LinkTable.from_edges(edges, default=default, version=version, where=f"{where}.edges")


def _check_edge(src: int, dst: int) -> None:
    if src < 0 or dst < 0:
        raise ValueError(f"agent ids are >= 0, got edge {src} -> {dst}")
    if src == dst:
        raise ValueError(f"an edge joins two different agents, got {src} -> {dst}")


def _int(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"'{where}' must be an integer, got {value!r}")
    return value


# -- units -------------------------------------------------------------------------------------------------------
_RATE_UNITS = {  # bytes per second per unit
    "B/s": 1.0,
    "kB/s": 1e3,
    "KB/s": 1e3,
    "MB/s": 1e6,
    "GB/s": 1e9,
    "KiB/s": 1024.0,
    "MiB/s": 1024.0**2,
    "bit/s": 1 / 8,
    "kbit/s": 1e3 / 8,
    "Mbit/s": 1e6 / 8,
    "Gbit/s": 1e9 / 8,
}
_DURATION_UNITS = {"us": 1e-6, "ms": 1e-3, "s": 1.0, "min": 60.0}
_SIZE_UNITS = {"B": 1, "kB": 1000, "KB": 1000, "MB": 10**6, "GB": 10**9, "KiB": 1024, "MiB": 1024**2}
_NUMBER_UNIT = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*([A-Za-z/]+)\s*$")


def parse_rate(text: str) -> float:
    """``"200kB/s"`` -> 200000.0 bytes/s. Units: B/s, kB/s, MB/s, GB/s, KiB/s, MiB/s, bit/s, kbit/s, Mbit/s, Gbit/s."""
    value, unit = _split(text, "rate", "200kB/s or 2Mbit/s")
    if unit not in _RATE_UNITS:
        raise ConfigError(f"unknown rate unit '{unit}' in {text!r}; use one of {', '.join(_RATE_UNITS)}")
    if value <= 0:
        raise ConfigError(f"rate {text!r} must be > 0; leave the rate out for an unlimited link")
    return value * _RATE_UNITS[unit]


def parse_size(text: str) -> int:
    """``"64kB"`` -> 64000 bytes (a bare number is bytes). Units: B, kB, MB, GB, KiB, MiB."""
    if isinstance(text, str) and text.strip().isdigit():
        return int(text)
    value, unit = _split(text, "size", "64kB or 1MB")
    if unit not in _SIZE_UNITS:
        raise ConfigError(f"unknown size unit '{unit}' in {text!r}; use one of {', '.join(_SIZE_UNITS)}")
    return int(value * _SIZE_UNITS[unit])


def parse_duration(text: str) -> float:
    """``"50ms"`` -> 0.05 seconds. Units: us, ms, s, min."""
    value, unit = _split(text, "duration", "50ms or 1.5s")
    if unit not in _DURATION_UNITS:
        raise ConfigError(f"unknown duration unit '{unit}' in {text!r}; use one of {', '.join(_DURATION_UNITS)}")
    return value * _DURATION_UNITS[unit]


def format_rate(bytes_per_s: float) -> str:
    for unit, scale in (("MB/s", 1e6), ("kB/s", 1e3)):
        if bytes_per_s >= scale:
            return f"{bytes_per_s / scale:g}{unit}"
    return f"{bytes_per_s:g}B/s"


def _split(text: str, what: str, example: str) -> tuple[float, str]:
    match = _NUMBER_UNIT.match(text) if isinstance(text, str) else None
    if match is None:
        raise ConfigError(f"cannot read {what} {text!r}: write a number and a unit, e.g. {example}")
    return float(match.group(1)), match.group(2)
