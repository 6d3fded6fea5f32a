"""Undo logs: how a sender (and a receiver) rebuild an older version of a map from the current one, sparsely.

A step records, for the elements where version ``v`` differs from the next version held, ``v``'s values. Applying
the steps from the newest back to ``v`` turns the current map into version ``v`` at those elements only, so a
delta against ``v`` costs O(changed elements), never a full copy per retained version. Steps older than the
newest are packed (zstd of byte planes, values as differences to the next version), since on real maps a round
changes most elements (docs/wire-format.md, "Bases").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from transport.codec.arrays import Zstd, zigzag_decode
from transport.codec.kernels import NumpyKernels
from transport.codec.quantize import lattice_values


@dataclass(frozen=True)
class Step:
    """Version ``version`` of a map, where it differs from the next version held."""

    version: int
    idx: np.ndarray  # int64 [K], sorted flat element indices into [P * F]
    theta: np.ndarray  # float32 [K], version's theta at idx
    counters: np.ndarray  # int32 [K], version's counters at idx
    codes: np.ndarray | None = None  # int32 [K]: lattice codes of version minus those of the next (both on it)

    @property
    def nbytes(self) -> int:
        return self.idx.nbytes + self.theta.nbytes + self.counters.nbytes


class Scratch:
    """Full-size work buffers ([P * F] each), reused: fresh full-size temporaries cost more than the work."""

    def __init__(self, size: int):
        self.mask = np.zeros(size, bool)  # kept all-False between uses
        self.theta = np.empty(size, np.float32)
        self.counters = np.empty(size, np.int32)


@dataclass(frozen=True)
class PackedStep:
    """A :class:`Step` compressed once a newer one exists: one zstd frame of byte planes, values as differences
    from the next version (lattice codes when both versions are on the lattice there, else float32 bits)."""

    version: int
    size: int  # K, the step's elements
    lattice: bool  # theta as lattice-code differences (else the float32 values themselves)
    blob: bytes

    @property
    def nbytes(self) -> int:
        return len(self.blob)


class Lattice:
    """The theta lattice of quantize = "lattice" (theta0 + step * code): steps with ``codes`` pack tightly."""

    def __init__(self, theta0: np.ndarray, step: np.float32):
        self.theta0, self.step = theta0, step  # float32 [P * F], float32


class UndoLog:
    """Steps back from the current version of one map, oldest first; bounded in count and bytes.

    The newest step is kept as is (a delta against the previous version needs it, every round); older ones are
    packed (``PackedStep``: a lattice step costs ~1-2 bits per element instead of 16 bytes), so the log reaches
    dozens of versions back even when every round changes most of the map.
    """

    def __init__(self, zstd: Zstd, kernels: NumpyKernels, lattice: Lattice | None = None) -> None:
        self.steps: list[Step | PackedStep] = []
        self._zstd, self._k, self._lattice = zstd, kernels, lattice
        self._next: tuple[np.ndarray, np.ndarray] | None = None  # the next version's values at steps[-1].idx

    def versions(self) -> list[int]:
        """Versions that :meth:`rebuild` can produce, oldest first (the current version is not among them)."""
        return [s.version for s in self.steps]

    @property
    def nbytes(self) -> int:
        return sum(s.nbytes for s in self.steps)

    def push(self, step: Step, theta_next: np.ndarray, counters_next: np.ndarray) -> None:
        """Log ``step``; ``theta_next``/``counters_next`` [K] are the next version's values at ``step.idx``."""
        assert not self.steps or step.version > self.steps[-1].version
        if self.steps and self._next is not None:
            self.steps[-1] = self._pack(self.steps[-1], *self._next)  # type: ignore[arg-type]
        self.steps.append(step)
        self._next = (theta_next, counters_next)

    def clear(self) -> None:
        self.steps.clear()
        self._next = None

    def trim(self, *, before: int = 0, max_steps: int, max_bytes: int) -> None:
        """Forget versions older than ``before``, then the oldest until ``max_steps`` and ``max_bytes`` hold."""
        steps = [s for s in self.steps if s.version >= before]
        total = sum(s.nbytes for s in steps)
        while steps and (len(steps) > max_steps or total > max_bytes):
            total -= steps.pop(0).nbytes
        if not steps:
            self._next = None
        self.steps = steps

    def rebuild(
        self, version: int, theta: np.ndarray, counters: np.ndarray, extra: np.ndarray, scratch: Scratch
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Map ``version`` around the current ``theta``/``counters`` (flat [P * F]).

        Returns ``(S, theta_v, counters_v)``: sorted indices S (int64 [M]) covering every element where ``version``
        differs from the current map, plus ``extra`` (sorted int64); and ``version``'s values at S.
        """
        steps = self.steps[self.versions().index(version) :]
        if len(steps) == 1 and not extra.size:  # the usual case: the base is the previous version
            return steps[0].idx, steps[0].theta, steps[0].counters  # type: ignore[union-attr]
        unpacked = [self._unpack(s) if isinstance(s, PackedStep) else s for s in steps]
        mask = scratch.mask
        for s in unpacked:
            mask[s[1] if isinstance(s, tuple) else s.idx] = True
        mask[extra] = True
        where = np.flatnonzero(mask)  # [M]
        mask[where] = False
        t, c = scratch.theta, scratch.counters
        t[where], c[where] = theta[where], counters[where]
        for s in reversed(unpacked):  # newest first, so the oldest step (closest to `version`) writes last
            self._apply(s, t, c)
        return where, t[where], c[where]

    def rebuild_full(self, version: int, theta: np.ndarray, counters: np.ndarray) -> None:
        """Turn the full current map ``theta``/``counters`` (flat [P * F], modified in place) into ``version``."""
        for s in reversed(self.steps[self.versions().index(version) :]):
            self._apply(self._unpack(s) if isinstance(s, PackedStep) else s, theta, counters)

    # ---- packing ---------------------------------------------------------------------------------------------

    def _pack(self, s: Step, theta_next: np.ndarray, counters_next: np.ndarray) -> PackedStep:
        codes, lat = s.codes, self._lattice
        if codes is None and lat is not None:  # a receiver's step: on the lattice if both versions round-trip
            codes = self._k.step_codes(lat.theta0, s.idx, s.theta, theta_next, lat.step)
        on_lattice = codes is not None and lat is not None
        # gaps, values (zigzag of code differences, or float32), zigzag(counters - next counters), int32 wrapping
        raw = self._k.pack(s.idx, codes if on_lattice else s.theta, s.counters, counters_next,  # type: ignore[arg-type]
                           features=1, rows=False, zigzag_values=on_lattice)
        return PackedStep(s.version, s.idx.size, on_lattice, self._zstd.compress(raw))

    def _unpack(self, p: PackedStep) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, bool]:
        """(version, idx int64 [K], theta values or code differences, counter differences int32 [K], lattice)."""
        raw = self._zstd.decompress(p.blob, 12 * p.size)
        idx, values, dcount = self._k.unpack(raw, p.size, "<u4" if p.lattice else "<f4", features=1, rows=False)
        return p.version, idx, values, dcount, p.lattice

    def _apply(self, s: Step | tuple, t: np.ndarray, c: np.ndarray) -> None:
        """Write one step's version into the full-size ``t``/``c`` (which hold the next version at its elements)."""
        if isinstance(s, Step):
            t[s.idx], c[s.idx] = s.theta, s.counters
            return
        _, idx, values, dcount, on_lattice = s
        if on_lattice:
            lat = self._lattice
            t0 = lat.theta0[idx]  # type: ignore[union-attr]
            code = self._k.recover(t0, t[idx], lat.step) + zigzag_decode(values)  # type: ignore[union-attr]
            t[idx] = lattice_values(t0, code, lat.step)  # type: ignore[union-attr]
        else:
            t[idx] = values
        c[idx] = c[idx] + dcount  # int32, wrapping: exactly the step's counters
