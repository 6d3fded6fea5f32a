"""docs/wire-format.md (schema 5) written down once more, without the codec: frames, envelopes, map payloads.

tests/test_envelope.py, tests/test_map_codec.py and tests/procs/fuzz_messages.py forge messages with these helpers
and read the codec's own messages back with them, so the codec and its documentation cannot drift apart silently.
Signing keys are those of a team in shared mode (docs/wire-format.md, "Frame"): derived from the team key.
"""

from __future__ import annotations

import hashlib
import hmac
import struct

import msgpack
import numpy as np
import zstandard
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

TAG = 64  # Ed25519 signature bytes
ENVELOPE_KEYS = ("schema", "team", "sender", "to", "kind", "version", "seq", "ts", "body")  # in the documented order
DIRECTED = ("map", "ack")  # kinds whose "to" names the recipient
WIDTHS = (0, 1, 2, 4, 8, 16, 24, 32)  # bits per item of a payload section


# ---- frames and envelopes ----------------------------------------------------------------------------------------


def shared_key(key: bytes, signer: int, team: str = "udon") -> Ed25519PrivateKey:
    """Shared mode: agent ``signer``'s Ed25519 seed = HMAC-SHA256(team key, "udon-shared-identity/1\\0" team \\0 id)."""
    seed = hmac.new(key, b"udon-shared-identity/1\x00" + f"{team}\x00{signer}".encode(), hashlib.sha256).digest()
    return Ed25519PrivateKey.from_private_bytes(seed)


def sign(packed: bytes, key: bytes, signer: int = 1, team: str = "udon") -> bytes:
    """frame = envelope ‖ Ed25519(signer's key, "udon-envelope/3\\0" ‖ SHA-256(envelope))."""
    return packed + shared_key(key, signer, team).sign(b"udon-envelope/3\x00" + hashlib.sha256(packed).digest())


def envelope(
    kind: str,
    body,
    *,
    sender: int = 1,
    to: int | None | str = "default",
    version: int = 0,
    seq: int = 1_700_000_000_500_000,
    ts: float = 1.7e9,
    schema=5,
    team="udon",
) -> dict:
    """The envelope map, keys in the documented order; ``to`` defaults to agent 2 for directed kinds, else nil."""
    if to == "default":
        to = 2 if kind in DIRECTED else None
    return dict(zip(ENVELOPE_KEYS, (schema, team, sender, to, kind, version, seq, ts, body)))


def frame(env: dict, key: bytes, signer: int | None = None, team: str = "udon") -> bytes:
    """The envelope packed and signed by ``signer`` (default: its own sender) of ``team`` (whatever it says)."""
    who = env["sender"] if signer is None and isinstance(env.get("sender"), int) else (signer or 1)
    return sign(msgpack.packb(env, use_bin_type=True), key, who, team)


def resign(data: bytes, mutate, key: bytes, signer: int | None = None, team: str = "udon") -> bytes:
    """``data`` with its envelope changed by ``mutate(env)`` and signed again (by ``signer`` of ``team``, default
    the changed envelope's sender), as a holder of the team key could in shared mode."""
    env = msgpack.unpackb(data[:-TAG], raw=False)
    mutate(env)
    return frame(env, key, signer, team)


def peek(data: bytes) -> dict:
    """The envelope of a frame, unverified."""
    return msgpack.unpackb(data[:-TAG], raw=False)


# ---- map payloads ------------------------------------------------------------------------------------------------


def fingerprint(theta0: np.ndarray, counters0: np.ndarray | None = None) -> bytes:
    """``init``: BLAKE2b-128 of int64 LE [P, F] ‖ theta0 as <f4 ‖ counters0 as <i4 (zero by default)."""
    h = hashlib.blake2b(digest_size=16)
    c0 = np.zeros(theta0.shape, "<i4") if counters0 is None else counters0.astype("<i4")
    for part in (np.array(theta0.shape, "<i8"), theta0.astype("<f4"), c0):
        h.update(part.tobytes())
    return h.digest()


def zigzag(x) -> np.ndarray:
    d = np.asarray(x, np.int64)
    return (((d << 1) ^ (d >> 63)) & 0xFFFFFFFF).astype("<u4")


def unzigzag(z: np.ndarray) -> np.ndarray:
    z = z.astype(np.int64)
    return (z >> 1) ^ -(z & 1)


def wrap32(x) -> np.ndarray:
    """int32 wrapping of integers."""
    return (np.asarray(x, np.int64) + 2**31) % 2**32 - 2**31


def wire_values(values, coding: str) -> np.ndarray:
    """The value section's K items: float32 theta bits (f32), float16 bits (f16d), zigzag lattice codes (lat)."""
    if coding == "lat":
        return zigzag(values)
    return np.asarray(values, {"f32": "<f4", "f16d": "<f2"}[coding]).view({"f32": "<u4", "f16d": "<u2"}[coding])


def width(items) -> int:
    """The smallest of WIDTHS that holds every item."""
    top = int(np.max(items)) if len(items) else 0
    return next(w for w in WIDTHS if top < 2**w)


def packed(items, w: int) -> bytes:
    """A section's items in ``w`` bits: w < 8 packs 8 / w items a byte, the first in the lowest bits; w >= 8 writes
    w / 8 byte planes (all first bytes, then all second bytes, ...)."""
    a = np.asarray(items, np.uint64)
    if w >= 8:
        return b"".join(((a >> np.uint64(8 * p)) & np.uint64(0xFF)).astype(np.uint8).tobytes() for p in range(w // 8))
    out = np.zeros(-(-a.size * w // 8), np.uint64)
    if w == 0:
        return b""
    at = np.arange(a.size, dtype=np.uint64) * np.uint64(w)
    np.add.at(out, (at // np.uint64(8)).astype(np.int64), a << (at % np.uint64(8)))
    return out.astype(np.uint8).tobytes()


def unpacked(buf: bytes, w: int, n: int) -> np.ndarray:
    """Inverse of :func:`packed`: ``n`` items (int64)."""
    b = np.frombuffer(buf, np.uint8).astype(np.int64)
    assert len(buf) == -(-n * w // 8), (len(buf), n, w)
    if w >= 8:
        return sum(b[p * n : (p + 1) * n] << (8 * p) for p in range(w // 8)) if n else np.zeros(0, np.int64)
    at = np.arange(n) * w
    return (b[at // 8] >> (at % 8)) & (2**w - 1) if w else np.zeros(n, np.int64)


def sections(rows, values, u, features: int, coding: str = "f32") -> tuple[list[int], list[bytes]]:
    """The four sections of whole rows (values and u: R * F each, entry order) as (widths, bytes): row gaps,
    values, the feature-0 counter codes, the other counter codes minus their row's feature-0 code. Forged rows may
    go backwards: their gaps wrap."""
    rows = np.asarray(rows, np.int64)
    gaps = np.diff(rows, prepend=-1) & 0xFFFFFFFF
    u = np.asarray(u, np.int64).reshape(-1, features)
    items = [gaps, wire_values(values, coding), zigzag(u[:, 0]), zigzag(wrap32(u[:, 1:] - u[:, :1]).reshape(-1))]
    widths = [width(a) for a in items]
    return widths, [packed(a, w) for a, w in zip(items, widths)]


def frames(blobs: list[bytes]) -> list[bytes]:
    """The ``zstd`` field: one frame per section, none (b"") for a section of no bytes."""
    return [zstd(b) if b else b"" for b in blobs]


def zstd(raw: bytes, **kw) -> bytes:
    """One zstd frame with content size and checksum in its header (unless ``kw`` says otherwise)."""
    return zstandard.ZstdCompressor(**{"write_checksum": True, **kw}).compress(raw)


def rle(total: int, stated: int | None, window_log: int = 20, checksum: bool = True) -> bytes:
    """A zstd frame (RFC 8878) of ``total`` zero bytes in RLE blocks (4 bytes per 128 KiB) whose header states
    ``stated`` bytes (None: no size) and a window of 2^window_log bytes; with ``checksum`` its content checksum
    (the right one up to 1 MiB; beyond, four zero bytes: a receiver must refuse such a frame before reading it)."""
    block = min(1 << 17, 1 << window_log, total) or 1
    descriptor = (0x00 if stated is None else 0xC0) | (0x04 if checksum else 0x00)
    out = bytearray(struct.pack("<I", 0xFD2FB528) + bytes([descriptor, (window_log - 10) << 3]))
    out += b"" if stated is None else struct.pack("<Q", stated)
    n = max(1, -(-total // block))
    for i in range(n):
        size = min(block, total - i * block) if total else 0
        out += struct.pack("<I", (size << 3) | (1 << 1) | int(i == n - 1))[:3] + b"\0"
    if checksum:  # XXH64 of the content, low 4 bytes: what zstd itself writes for the same content
        out += zstd(bytes(total))[-4:] if total <= 1 << 20 else bytes(4)
    return bytes(out)


def map_body(
    rows,
    values,
    counters,
    *,
    coding="f32",
    ccoding="i32z",
    step=0.25,
    cstep=4,
    epoch: int,
    init: bytes,
    shape: tuple[int, int],
    blob: bytes | None = None,
    gaps_blob: bytes | None = None,
) -> dict:
    """A map body of R whole rows: ``values`` (R * F, entry order) as :func:`wire_values` takes them,
    ``counters`` the counter codes u (R * F); ``blob`` / ``gaps_blob``: the values / gaps section's frame as given."""
    widths, blobs = sections(rows, values, counters, shape[1], coding)
    z = frames(blobs)
    z[1] = z[1] if blob is None else blob
    z[0] = z[0] if gaps_blob is None else gaps_blob
    b = {
        "epoch": epoch,
        "init": init,
        "shape": list(shape),
        "values": coding,
        "counters": ccoding,
        "rows": len(rows),
        "widths": widths,
        "zstd": z,
    }
    if coding == "lat":
        b["step"] = step
    if ccoding == "lat":
        b["counter_step"] = cstep
    return b


def read_map(data: bytes) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray]:
    """A map frame parsed by the doc: (envelope, entries int64 [K], raw value bits [K], counter codes u [K]) of
    its R rows, K = R * F."""
    env = peek(data)
    b = env["body"]
    r, features = b["rows"], b["shape"][1]
    k = r * features
    raws = []
    for blob, w, n in zip(b["zstd"], b["widths"], (r, k, r, k - r), strict=True):
        raw = zstandard.ZstdDecompressor().decompress(blob) if blob else b""
        assert len(raw) == -(-n * w // 8) and (
            not blob or zstandard.get_frame_parameters(blob).content_size == len(raw)
        )
        raws.append(unpacked(raw, w, n))
    gaps, bits, heads, rest = raws
    bits = bits.astype("<u2" if b["values"] == "f16d" else "<u4")
    rows = np.cumsum(gaps, dtype=np.int64) - 1
    idx = (rows[:, None] * features + np.arange(features)).reshape(-1)
    u = np.empty((r, features), np.int64)
    u[:, 0] = unzigzag(heads)
    u[:, 1:] = wrap32(unzigzag(rest).reshape(r, features - 1) + u[:, :1])
    return env, idx, bits, u.reshape(-1)


# ---- what a receiver holds ---------------------------------------------------------------------------------------


def fp16_view(theta: np.ndarray, theta0: np.ndarray) -> np.ndarray:
    """theta0 + float32(h), h = float16(theta - theta0); theta0 exactly where h == 0."""
    h = (theta - theta0).astype(np.float16)
    return np.where(h == 0, theta0, (theta0 + h.astype(np.float32)).astype(np.float32))


def lattice_codes(theta: np.ndarray, theta0: np.ndarray, step: float) -> np.ndarray:
    """c = rint(float32(theta - theta0) * float32(1 / step)), in float32."""
    inverse = np.float32(1.0 / float(np.float32(step)))
    return np.rint((theta - theta0).astype(np.float32) * inverse)


def lattice_view(theta: np.ndarray, theta0: np.ndarray, step: float) -> np.ndarray:
    """L(c) = float32(theta0 + float32(float32(c) * step)), theta0 exactly where c == 0."""
    c = lattice_codes(theta, theta0, step)
    return np.where(c == 0, theta0, (theta0 + (c.astype(np.float32) * np.float32(step))).astype(np.float32))


def counter_view(u, step: int) -> np.ndarray:
    """Counters as sent: exactly (step 1, i32z), else step * floor((u + step // 2) / step), clipped."""
    if step == 1:
        return np.asarray(u).astype(np.int32)
    lim = (2**31 - 1) // step
    return (step * np.clip((np.asarray(u, np.int64) + step // 2) // step, -lim, lim)).astype(np.int32)
