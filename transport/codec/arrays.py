"""Array sections of a map payload: zigzag integers, byte planes, and zstd with hard output limits.

Integers are written as little-endian uint32 byte planes (all low bytes, then all second bytes, ...): for small
values (index gaps, counter increments) the upper planes are runs of zeros that zstd removes, which gives the
same compressed size as LEB128 varints at a tenth of the encode time. All vectorised with numpy.
"""

from __future__ import annotations

import numpy as np
import zstandard

from transport.codec.errors import Rejected

MAX_WINDOW_BYTES = 1 << 25  # refuse zstd frames that ask for a larger window (levels <= 19 use <= 8 MiB)


def zigzag_encode(d: np.ndarray) -> np.ndarray:
    """int32 [N] -> uint32 [N]: 0, -1, 1, -2, ... -> 0, 1, 2, 3, ... (small magnitudes keep their high bytes 0)."""
    d = d.astype(np.int32, copy=False)
    return ((d << 1) ^ (d >> 31)).view(np.uint32)


def zigzag_decode(z: np.ndarray) -> np.ndarray:
    """uint32 [N] -> int32 [N], inverse of :func:`zigzag_encode`."""
    return (z >> np.uint32(1)).view(np.int32) ^ -(z & np.uint32(1)).view(np.int32)


def planes_encode(a: np.ndarray) -> bytes:
    """Little-endian values [N] as byte planes (all first bytes, then all second bytes, ...): zstd likes it."""
    a = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))
    return a.view(np.uint8).reshape(a.size, a.itemsize).T.tobytes()


def planes_into(out: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Write ``a``'s byte planes (as :func:`planes_encode`) at the start of uint8 ``out``; returns the rest of
    ``out`` (sections written one after another into one buffer, without joining copies)."""
    a = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))
    n = a.size * a.itemsize
    out[:n].reshape(a.itemsize, a.size)[:] = a.view(np.uint8).reshape(a.size, a.itemsize).T
    return out[n:]


def planes_decode(buf: np.ndarray, dtype: str, count: int) -> np.ndarray:
    """Inverse of :func:`planes_encode`: ``count`` values of little-endian ``dtype`` from uint8 ``buf``."""
    dt = np.dtype(dtype)
    return np.ascontiguousarray(buf.reshape(dt.itemsize, count).T).view(dt).reshape(count)


class Zstd:
    """zstd with checksums and exact, bounded output: the frame header is checked against our own limits first."""

    def __init__(self, level: int):
        self._cctx = zstandard.ZstdCompressor(level=level, write_checksum=True, write_content_size=True)
        self._dctx = zstandard.ZstdDecompressor(max_window_size=MAX_WINDOW_BYTES)

    def compress(self, data: bytes) -> bytes:
        return self._cctx.compress(data)

    def decompress(self, blob: bytes, size: int) -> np.ndarray:
        """Exactly ``size`` bytes (uint8 [size]) from one frame. ``size`` must already be within the limits:
        a frame whose header states another size, no size, no checksum or a huge window is refused before
        allocating."""
        try:
            params = zstandard.get_frame_parameters(blob)
        except zstandard.ZstdError as err:
            raise Rejected("bad_compression", f"no zstd frame header: {err}") from None
        if params.content_size != size:
            stated = "no size" if params.content_size >= zstandard.CONTENTSIZE_ERROR else params.content_size
            raise Rejected("bad_compression", f"zstd frame header states {stated}, the payload declares {size} bytes")
        if not params.has_checksum:
            raise Rejected("bad_compression", "the zstd frame carries no checksum (the format requires one)")
        if params.window_size > MAX_WINDOW_BYTES:
            raise Rejected("bad_compression", f"zstd window of {params.window_size} bytes > {MAX_WINDOW_BYTES}")
        if size == 0:
            return np.empty(0, np.uint8)
        try:
            out = self._dctx.decompress(blob, max_output_size=size, allow_extra_data=False)
        except zstandard.ZstdError as err:
            raise Rejected("bad_compression", f"zstd: {err}") from None
        if len(out) != size:
            raise Rejected("bad_compression", f"decompressed {len(out)} bytes, {size} declared")
        return np.frombuffer(out, np.uint8)
