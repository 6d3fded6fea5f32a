"""Array sections of a map payload: zigzag integers, packed items, byte planes, and zstd with hard output limits.

A section of N uint32 items is written in a width w of ``WIDTHS``, the smallest that holds its largest item
(:func:`item_width`): w = 0 writes nothing (every item 0); w = 1, 2, 4 packs 8 / w items a byte, the first in the
lowest bits; w = 8 .. 32 writes w / 8 little-endian byte planes (all low bytes, then all second bytes, ...). Small
integers so cost no zero planes, and a byte holding two 4-bit items lets zstd's byte-wise entropy coder spend
less than one bit on the common item. Checkpoints (stored.py) keep uint32 byte planes. All vectorised with numpy.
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


WIDTHS = (0, 1, 2, 4, 8, 16, 24, 32)  # bits per item of a section


def item_width(items: np.ndarray) -> int:
    """The smallest of ``WIDTHS`` that holds every one of the uint32 ``items``."""
    top = int(np.bitwise_or.reduce(items, initial=0))
    return next(w for w in WIDTHS if top < (1 << w))


def width_bytes(items: int, width: int) -> int:
    """Bytes of a section of ``items`` items in ``width`` bits each."""
    return -(-items * width // 8)


def items_encode(items: np.ndarray, width: int) -> np.ndarray:
    """uint32 [N] ``items`` (each < 2**width) as a section of ``width`` bits (uint8 [width_bytes(N, width)])."""
    items = np.ascontiguousarray(items, "<u4")
    if width >= 8:  # the low width / 8 byte planes
        return np.ascontiguousarray(items.view(np.uint8).reshape(items.size, 4)[:, : width // 8].T).reshape(-1)
    out = np.zeros(width_bytes(items.size, width), np.uint8)
    if width == 0:
        return out
    per = 8 // width
    padded = np.zeros(out.size * per, np.uint32)
    padded[: items.size] = items
    shifts = np.arange(per, dtype=np.uint32) * np.uint32(width)
    out[:] = (padded.reshape(-1, per) << shifts).sum(axis=1, dtype=np.uint32).astype(np.uint8)
    return out


def items_decode(buf: np.ndarray, width: int, count: int) -> np.ndarray:
    """Inverse of :func:`items_encode`: ``count`` uint32 items from uint8 ``buf`` (width_bytes(count, width))."""
    if width >= 8:
        out = np.zeros((count, 4), np.uint8)
        out[:, : width // 8] = np.asarray(buf, np.uint8).reshape(width // 8, count).T
        return out.view("<u4").reshape(count).astype(np.uint32)
    if width == 0:
        return np.zeros(count, np.uint32)
    per = 8 // width
    shifts = np.arange(per, dtype=np.uint32) * np.uint32(width)
    mask = np.uint32((1 << width) - 1)
    return ((np.asarray(buf, np.uint8).astype(np.uint32)[:, None] >> shifts) & mask).reshape(-1)[:count]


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
