"""Replicas as a checkpoint stores them: exact, and far smaller than their float32 arrays.

A replica of a peer's map is the initial map where that peer never wrote, and lattice values
``theta0 + step * code`` (quantize.lattice_values) where it did, so most of it is small integer codes:

* values: the lattice codes of every entry (zigzag uint32 byte planes, zstd), plus the entries the lattice does
  not reproduce bit for bit (sent as fp16 or float32, clipped by a bound, another step) as int32 indices and their
  float32 values; when those are more than a third of the map the float32 array is stored as it is;
* counters: uint32 byte planes, zstd;
* write versions (the version that last wrote each entry, which the plausibility bounds count from): uint64
  byte planes, zstd.

``restore_*`` gives back the arrays bit for bit; a damaged record raises :class:`CheckpointError`.
"""

from __future__ import annotations

import numpy as np

from transport.codec.arrays import Zstd, planes_decode, planes_encode, zigzag_decode, zigzag_encode
from transport.codec.errors import Rejected
from transport.codec.quantize import lattice_recover, lattice_values
from udon_common.errors import CheckpointError

RAW_SHARE = 1 / 3  # more entries off the lattice than this: store the float32 array instead


def store_values(theta0: np.ndarray, theta: np.ndarray, step: np.float32, zstd: Zstd) -> dict:
    """float32 [N] ``theta`` against the initial map ``theta0`` [N] -> a record of plain values and bytes."""
    codes = lattice_recover(theta0, theta, step).astype(np.int32)
    off = np.flatnonzero(lattice_values(theta0, codes, step).view(np.uint32) != theta.view(np.uint32))
    if off.size > RAW_SHARE * theta.size:
        return {"raw": theta.astype("<f4").tobytes()}
    codes[off] = 0
    record = {"step": float(step), "codes": zstd.compress(planes_encode(zigzag_encode(codes))), "n_off": int(off.size)}
    if off.size:  # (torch.save's pickle cannot give back an empty bytes object under weights_only)
        record |= {
            "off_idx": zstd.compress(planes_encode(off.astype(np.uint32))),
            "off_values": theta[off].astype("<f4").tobytes(),
        }
    return record


def restore_values(record: dict, theta0: np.ndarray, zstd: Zstd) -> np.ndarray:
    """Inverse of :func:`store_values`: float32 [N], a copy of its own."""
    n = theta0.size
    try:
        if "raw" in record:
            return _exact(np.frombuffer(record["raw"], "<f4"), n, "values").astype(np.float32)
        codes = zigzag_decode(planes_decode(zstd.decompress(record["codes"], 4 * n), "<u4", n))
        theta = lattice_values(theta0, codes, np.float32(record["step"]))
        k = int(record["n_off"])
        if k == 0:
            return theta
        off = planes_decode(zstd.decompress(record["off_idx"], 4 * k), "<u4", k).astype(np.int64)
        if int(off.max()) >= n:
            raise CheckpointError(f"a stored replica names entry {int(off.max())} of a map of {n}")
        theta[off] = _exact(np.frombuffer(record["off_values"], "<f4"), k, "off-lattice values")
        return theta
    except Rejected as err:
        raise CheckpointError(f"a stored replica is damaged: {err}") from None
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"a stored replica is damaged ({type(err).__name__}: {err})") from None


def store_counters(counters: np.ndarray, zstd: Zstd) -> bytes:
    """int32 [N] counters (>= 0) -> zstd of their byte planes."""
    return zstd.compress(planes_encode(counters.astype(np.int32).view(np.uint32)))


def restore_counters(blob: bytes, n: int, zstd: Zstd) -> np.ndarray:
    """Inverse of :func:`store_counters`: int32 [n]."""
    try:
        return planes_decode(zstd.decompress(blob, 4 * n), "<u4", n).view(np.int32).copy()
    except (Rejected, TypeError, ValueError) as err:
        raise CheckpointError(f"stored replica counters are damaged: {err}") from None


def store_written(written: np.ndarray, zstd: Zstd) -> bytes:
    """int64 [N] versions that last wrote each entry (0 <= v <= 2^40) -> zstd of their uint64 byte planes (the
    high planes are zeros, which zstd removes)."""
    return zstd.compress(planes_encode(written.astype("<u8")))


def restore_written(blob: bytes, n: int, version: int, zstd: Zstd) -> np.ndarray:
    """Inverse of :func:`store_written`: int64 [n], each at most the replica's ``version``."""
    try:
        written = planes_decode(zstd.decompress(blob, 8 * n), "<u8", n).astype(np.int64)
    except (Rejected, TypeError, ValueError) as err:
        raise CheckpointError(f"stored replica write versions are damaged: {err}") from None
    if n and not 0 <= int(written.min()) <= int(written.max()) <= version:
        raise CheckpointError(f"a stored replica names entries written after its version {version}")
    return written


def _exact(a: np.ndarray, n: int, what: str) -> np.ndarray:
    if a.size != n:
        raise CheckpointError(f"a stored replica holds {a.size} {what}, expected {n}")
    return a
