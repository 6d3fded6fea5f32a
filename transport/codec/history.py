"""Undo logs: how a sender (and a receiver) rebuild an older version of a map from the current one, sparsely.

A step records, for the elements where version ``v`` differs from the next version held, ``v``'s values. Applying
the steps from the newest back to ``v`` turns the current map into version ``v`` at those elements only, so a
delta against ``v`` costs O(changed elements), never a full copy per retained version.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Step:
    """Version ``version`` of a map, where it differs from the next version held."""

    version: int
    idx: np.ndarray  # int64 [K], sorted flat element indices into [P * F]
    theta: np.ndarray  # float32 [K], version's theta at idx
    counters: np.ndarray  # int32 [K], version's counters at idx

    @property
    def nbytes(self) -> int:
        return self.idx.nbytes + self.theta.nbytes + self.counters.nbytes


def differs(ta: np.ndarray, ca: np.ndarray, tb: np.ndarray, cb: np.ndarray) -> np.ndarray:
    """bool [N]: theta differs bit for bit (so -0.0 != 0.0), or the counter differs."""
    return (ta.view(np.uint32) != tb.view(np.uint32)) | (ca != cb)


class Scratch:
    """Full-size work buffers ([P * F] each), reused: fresh full-size temporaries cost more than the work."""

    def __init__(self, size: int):
        self.mask = np.zeros(size, bool)  # kept all-False between uses
        self.theta = np.empty(size, np.float32)
        self.counters = np.empty(size, np.int32)
        self._a, self._b = np.empty(size, bool), np.empty(size, bool)

    def changed(self, ta: np.ndarray, ca: np.ndarray, tb: np.ndarray, cb: np.ndarray) -> np.ndarray:
        """Sorted indices (int64) where full-size maps differ bit for bit (theta float32, or float16 codes)."""
        bits = f"u{ta.itemsize}"
        np.not_equal(ta.view(bits), tb.view(bits), out=self._a)
        np.not_equal(ca, cb, out=self._b)
        return np.flatnonzero(np.logical_or(self._a, self._b, out=self._a))


class UndoLog:
    """Steps back from the current version of one map, oldest first; bounded in count and bytes."""

    def __init__(self) -> None:
        self.steps: list[Step] = []

    def versions(self) -> list[int]:
        """Versions that :meth:`rebuild` can produce, oldest first (the current version is not among them)."""
        return [s.version for s in self.steps]

    @property
    def nbytes(self) -> int:
        return sum(s.nbytes for s in self.steps)

    def push(self, step: Step) -> None:
        assert not self.steps or step.version > self.steps[-1].version
        self.steps.append(step)

    def clear(self) -> None:
        self.steps.clear()

    def trim(self, *, before: int = 0, max_steps: int, max_bytes: int) -> None:
        """Forget versions older than ``before``, then the oldest until ``max_steps`` and ``max_bytes`` hold."""
        steps = [s for s in self.steps if s.version >= before]
        total = sum(s.nbytes for s in steps)
        while steps and (len(steps) > max_steps or total > max_bytes):
            total -= steps.pop(0).nbytes
        self.steps = steps

    def rebuild(
        self, version: int, theta: np.ndarray, counters: np.ndarray, extra: np.ndarray, scratch: Scratch
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Map ``version`` around the current ``theta``/``counters`` (flat [P * F]).

        Returns ``(S, theta_v, counters_v)``: sorted indices S (int64 [M]) covering every element where ``version``
        differs from the current map, plus ``extra`` (sorted int64); and ``version``'s values at S.
        """
        first = self.versions().index(version)
        steps = self.steps[first:]
        if len(steps) == 1 and not extra.size:  # the usual case: the base is the previous version
            return steps[0].idx, steps[0].theta, steps[0].counters
        mask = scratch.mask
        for s in steps:
            mask[s.idx] = True
        mask[extra] = True
        where = np.flatnonzero(mask)  # [M]
        mask[where] = False
        t, c = scratch.theta, scratch.counters
        t[where], c[where] = theta[where], counters[where]
        for s in reversed(steps):  # newest first, so the oldest step (closest to `version`) writes last
            t[s.idx], c[s.idx] = s.theta, s.counters
        return where, t[where], c[where]
