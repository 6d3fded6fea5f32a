"""Plausibility bounds: how far a peer's map message may move our replica of its map, checked before the consensus
agent sees it (no I/O). A member holding one robot's key can then move a victim's map only as fast as an honest
optimiser could, never with absurd values (docs/security.md).

An honest map changes only by Adam steps, B (``primal_steps``) per round, and Adam moves an entry by at most
``lr * R`` per step, ``R = max_t |m_hat_t / sqrt(v_hat_t)|`` (:func:`adam_step_ratio`; 10.5 for Co-SLAM's betas
(0.9, 0.99)); its counters (Eq. 4) grow by at most 1 per step. So a message of version v may

* move an entry by at most ``margin * (v - v0) * B * lr * R`` plus its coding's error (the lattice step, float16),
  v0 the version that last wrote that entry (under a budget an entry can go unsent for many versions);
  an entry beyond is **clipped** to that distance, and the version is then not acked as held, so the sender sends
  the entry again (an honest map still converges; a forged one crawls);
* raise a counter by at most ``(v - v0) * B`` plus the counter step (beyond: clipped), never lower it (rejected)
  (v0 = 0 for the initial map: a new sender or a new epoch of it; checkpoints keep v0 across our restarts);

and the whole message is **rejected** (``implausible``) when a value has |theta| > ``theta_limit`` or its version runs
further ahead of the sender's last accepted one than ``version_slack + rounds_per_s * seconds since``.

A peer that signed ``quarantine_after`` rejected messages within ``quarantine_window_s`` (:class:`Quarantine`) is
quarantined for ``quarantine_s``: its messages are refused unread (``quarantined``). Only rejections of messages
that carry the peer's valid signature count (so nobody can get another member quarantined), and replays and stale
copies, which lossy links produce, do not.

The checks run in one compiled pass over a message's entries (``bounds_cpu.cpp``, ``backend``); numpy is the
reference, and clips the rare message that needs it.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from transport.codec import Proposal, Rejected, Screened
from udon_common.jit import PYBIND_KERNEL_HEADER, JitExtension

FP16_ERROR = 2.0**-10  # relative error of a float16 value of theta - theta0 (docs/wire-format.md, twice the bound)
BACKENDS = ("auto", "cpp", "numpy")  # of Bounds.screen's checks: "cpp" = bounds_cpu.cpp (the same verdicts)
_KERNEL = JitExtension(
    "udon_bounds_cpu",
    Path(__file__).with_name("bounds_cpu.cpp"),
    ["-O3", "-ffp-contract=off", "-fno-trapping-math"],  # float64 rounding as numpy's; no FP traps assumed
    [],
    what="plausibility screen kernel",
    hint="check the compiler; maps are screened with numpy meanwhile (slower, the same verdicts)",
    compile_seconds=5,
    headers=(PYBIND_KERNEL_HEADER,),
)


@dataclass(frozen=True)
class BoundsConfig:
    """``[bounds]`` of agents.toml (and SimConfig.bounds): what a received map may claim. The defaults never touch an
    honest run (measured: docs/security.md)."""

    theta_limit: float = 100.0  # |theta| of a received entry beyond this rejects the message (honest maps: < 5)
    margin: float = 2.0  # times the optimiser's bound on an entry's change per round (Adam's R * lr * B)
    version_slack: int = 256  # a map version may run this many rounds ahead of the sender's last accepted one ...
    rounds_per_s: float = 100.0  # ... plus this many per second since that one arrived (driver clock)
    quarantine_after: int = 50  # signed messages of one peer rejected within quarantine_window_s (0: never) ...
    quarantine_window_s: float = 10.0  # ... the window those rejections are counted in, seconds (driver clock) ...
    quarantine_s: float = 60.0  # ... put it in quarantine this long (driver clock): its messages are refused unread

    def __post_init__(self) -> None:
        if not (math.isfinite(self.theta_limit) and self.theta_limit > 0):
            raise ValueError(f"theta_limit must be a finite number > 0, got {self.theta_limit}")
        if not (math.isfinite(self.margin) and self.margin >= 1.0):
            raise ValueError(f"margin must be a finite number >= 1 (1: Adam's exact bound), got {self.margin}")
        if isinstance(self.version_slack, bool) or not 1 <= self.version_slack <= 2**40:
            raise ValueError(f"version_slack must be an integer in [1, 2**40], got {self.version_slack}")
        if not (math.isfinite(self.rounds_per_s) and self.rounds_per_s > 0):
            raise ValueError(f"rounds_per_s must be a finite number > 0, got {self.rounds_per_s}")
        if isinstance(self.quarantine_after, bool) or not 0 <= self.quarantine_after <= 10**6:
            raise ValueError(f"quarantine_after must be an integer in [0, 10**6], got {self.quarantine_after}")
        for name in ("quarantine_window_s", "quarantine_s"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be a finite number of seconds > 0, got {getattr(self, name)}")


def adam_step_ratio(beta1: float, beta2: float, steps: int = 100_000) -> float:
    """The largest |m_hat / sqrt(v_hat)| Adam can produce (its step over lr), for any gradients.

    For the uncorrected moments |m_t| <= (1 - b1) sum_k b1^k |g_(t-k)| and v_t >= (1 - b2) b2^k g_(t-k)^2 for each k,
    so |m_t| / sqrt(v_t) <= (1 - b1) / sqrt(1 - b2) * sum_k (b1 / sqrt(b2))^k; bias correction multiplies by
    sqrt(1 - b2^t) / (1 - b1^t), at most its largest value over t. Infinite when b1 >= sqrt(b2)."""
    q = beta1 / math.sqrt(beta2)
    if q >= 1.0:
        return math.inf
    t = np.arange(1, steps + 1, dtype=np.float64)
    correction = float(np.max(np.sqrt(1.0 - beta2**t) / (1.0 - beta1**t)))
    return (1.0 - beta1) / math.sqrt(1.0 - beta2) / (1.0 - q) * max(correction, 1.0)


class Bounds:
    """The screen one member's receiver applies to every map message (``MapReceiver.receive(env, screen)``).

    ``step``: the largest honest change of an entry per round of the sender (margin * B * lr * R); ``counts``: the
    largest honest counter growth per round (B). Keeps the version and driver time of each sender's last accepted
    message (one entry per authenticated sender). ``backend``: BACKENDS."""

    def __init__(self, cfg: BoundsConfig, *, step: float, counts: int, backend: str = "auto"):
        if backend not in BACKENDS:
            raise ValueError(f"unknown backend {backend!r}; choose one of {BACKENDS}")
        self.cfg, self.step, self.counts, self.backend = cfg, float(step), int(counts), backend
        self._last: dict[int, tuple[int, float]] = {}  # sender -> (version, driver time) of its last accepted map
        self.quarantine = Quarantine(cfg)
        self.clipped = self.clipped_entries = 0  # messages with an entry clipped, and such entries (an honest run: 0)

    @classmethod
    def for_optimiser(cls, cfg: BoundsConfig, mapper: Any, primal_steps: int) -> Bounds:
        """The bounds of a team whose maps are trained by Adam(``mapper.lr``, ``mapper.betas``) (a MapperConfig)
        with ``primal_steps`` steps per round."""
        step = cfg.margin * primal_steps * mapper.lr * adam_step_ratio(*mapper.betas)
        return cls(cfg, step=step, counts=primal_steps)

    def status(self, now: float) -> dict[str, Any]:
        """For an agent's status: the peers in quarantine and how many maps were clipped."""
        return {"quarantined": self.quarantine.peers(now), "clipped": self.clipped}

    def screen(self, p: Proposal, now: float) -> Screened:
        """The values ``p`` may write: clipped to the bounds, or :class:`Rejected` (``implausible``)."""
        cfg = self.cfg
        last = self._last.get(p.sender)
        if last is not None:
            allowed = last[0] + cfg.version_slack + cfg.rounds_per_s * max(0.0, now - last[1])
            if p.version > allowed:
                raise Rejected(
                    "implausible",
                    f"agent {p.sender}'s map version {p.version} runs ahead of its last "
                    f"one ({last[0]}) by more than {allowed - last[0]:.0f} rounds",
                )
        kernel = _KERNEL.for_backend(self.backend, BACKENDS, "maps are screened with numpy")
        if kernel is not None and p.idx.size:  # one pass; the numpy path below clips what it finds beyond
            largest, below, exact_t, exact_c = kernel.verdict(*self._kernel_args(p))
        else:
            largest = float(np.abs(p.theta).max()) if p.idx.size else 0.0
            below = bool(p.idx.size and (int(p.counters.min()) < 0 or bool((p.counters < p.old_counters).any())))
            exact_t = exact_c = False  # not known yet
        if largest > cfg.theta_limit:
            raise Rejected("implausible", f"|theta| up to {largest:.3g} > theta_limit {cfg.theta_limit:g}")
        if below:
            raise Rejected("implausible", "a counter below zero or below the one we hold (counters only grow)")
        if exact_t and exact_c:
            self._last[p.sender] = (p.version, now)
            return Screened(p.theta, p.counters, True)
        rounds = np.maximum(p.version - p.old_written, 1)  # int64 [K]: the sender's rounds since each entry was written
        theta, exact_t = self._clip_theta(p, rounds)
        cstep = _slack(p)[1]
        top = np.minimum(p.old_counters.astype(np.int64) + rounds * self.counts + cstep, 2**31 - 1)
        exact_c = bool((p.counters <= top).all())
        counters = p.counters if exact_c else np.minimum(p.counters, top).astype(np.int32)
        if not (exact_t and exact_c):
            self.clipped += 1
            self.clipped_entries += int(((theta != p.theta) | (counters != p.counters)).sum())
        self._last[p.sender] = (p.version, now)
        return Screened(theta, counters, exact_t and exact_c)

    def _kernel_args(self, p: Proposal) -> tuple:
        """``p``'s arrays and this screen's limits for bounds_cpu.cpp's ``verdict`` (the dtypes it takes)."""
        arrays = (
            np.ascontiguousarray(p.theta, np.float32),
            np.ascontiguousarray(p.old_theta, np.float32),
            np.ascontiguousarray(p.counters, np.int32),
            np.ascontiguousarray(p.old_counters, np.int32),
            np.ascontiguousarray(p.old_written, np.int64),
        )
        error, cstep = _slack(p)
        f16 = p.body.get("values") == "f16d"
        return (*arrays, int(p.version), self.step, error, f16, FP16_ERROR, self.counts, cstep)

    def _clip_theta(self, p: Proposal, rounds: np.ndarray) -> tuple[np.ndarray, bool]:
        """theta moved by at most ``rounds * step`` plus the coding's error from what we hold; exact or not."""
        if not math.isfinite(self.step):
            return p.theta, True
        distance = rounds * self.step + _slack(p)[0] + 1e-6  # [K]
        delta = p.theta.astype(np.float64) - p.old_theta
        if p.body.get("values") == "f16d":
            allowed = distance + FP16_ERROR * (np.abs(p.theta) + np.abs(p.old_theta))  # [K]
        else:
            allowed = distance
        if bool((np.abs(delta) <= allowed).all()):
            return p.theta, True
        return (p.old_theta + np.clip(delta, -allowed, allowed)).astype(np.float32), False


def _slack(p: Proposal) -> tuple[float, int]:
    """What ``p``'s coding adds to the bounds: the error of a value (the lattice step; 0 otherwise) and the counter
    step (1 without a counter lattice)."""
    error = float(p.body["step"]) if p.body.get("values") == "lat" else 0.0
    return error, int(p.body.get("counter_step", 1))


UNSIGNED = ("oversize", "truncated", "bad_tag", "self_sender", "unknown_signer", "bad_signature")  # not the peer's
HARMLESS = ("replay", "stale", "quarantined")  # duplicates and late copies: what a lossy link delivers


class Quarantine:
    """Which peers are quarantined (``BoundsConfig.quarantine_*``), on the driver's clock. Keyed by authenticated
    senders only (rejections of unsigned messages are not counted), so its memory is bounded by the team."""

    def __init__(self, cfg: BoundsConfig):
        self.cfg = cfg
        self._recent: dict[int, deque[float]] = {}  # peer -> driver times of its counted rejections
        self._until: dict[int, float] = {}  # peer -> end of its quarantine

    def holds(self, peer: int, now: float) -> bool:
        """Whether ``peer`` is in quarantine at ``now``."""
        until = self._until.get(peer)
        if until is not None and now >= until:
            del self._until[peer]
            until = None
        return until is not None

    def count(self, peer: int, reason: str, now: float) -> bool:
        """Count a rejection of ``peer``'s message; True when it puts the peer in quarantine."""
        cfg = self.cfg
        if cfg.quarantine_after == 0 or reason in UNSIGNED or reason in HARMLESS:
            return False
        recent = self._recent.setdefault(peer, deque())
        recent.append(now)
        while recent and recent[0] < now - cfg.quarantine_window_s:
            recent.popleft()
        if len(recent) < cfg.quarantine_after:
            return False
        recent.clear()
        self._until[peer] = now + cfg.quarantine_s
        return True

    def peers(self, now: float) -> list[int]:
        """The peers in quarantine at ``now``."""
        return sorted(p for p in list(self._until) if self.holds(p, now))


def load_cpu_kernel() -> ModuleType:
    """The compiled screen kernel (built on first call per machine); raises KernelBuildError."""
    return _KERNEL.load()
