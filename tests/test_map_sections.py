"""A map payload's sections as docs/wire-format.md writes them: widths, items packed a few a byte or as byte planes,
a zstd frame each, and the decompressed-size limit they add up to. Forged with tests/wire_doc.py, never with the
codec's helpers; what the codec writes is read back the same way.
"""

from __future__ import annotations

import numpy as np
import pytest
import zstandard
from codec_cases import KEY, F, N, body, frame, initial, receiver, rejected
from wire_doc import fingerprint, peek, sections, zstd

from transport.codec import Codec, CodecConfig, MapSender
from transport.messages import MapMessage

pytestmark = pytest.mark.timeout(60)


def test_the_worked_example_decodes_as_documented():
    doc = [  # docs/wire-format.md, the worked example: widths 2, 32, 4, 2
        bytes.fromhex("0d"),
        bytes.fromhex("00 00 00 00  00 00 00 00  00 00 80 80  3f c0 3f 3e"),
        bytes.fromhex("26"),
        bytes.fromhex("02"),
    ]
    assert sections([0, 3], [0.5, -2.0, 1.0, 0.25], [3, 4, 1, 1], F) == ([2, 32, 4, 2], doc)
    zero = initial(np.zeros((4, 2), np.float32))
    r = receiver(CodecConfig(quantize="none"), zero)
    b = {**body(init=fingerprint(np.zeros((4, 2), np.float32)), shape=(4, 2)), "rows": 2}
    b |= {"widths": [2, 32, 4, 2], "zstd": [zstd(d) for d in doc]}
    out = r.decode(frame(b, version=1), sender=1)
    assert out.theta.reshape(-1).tolist() == [0.5, -2.0, 0, 0, 0, 0, 1.0, 0.25]
    assert out.counters.reshape(-1).tolist() == [3, 4, 0, 0, 0, 0, 1, 1] and out.version == 1
    sender = MapSender(Codec(CodecConfig(quantize="none"), KEY, 1), zero)  # the codec writes the same bytes
    sender.advance(MapMessage(1, 1, out.theta, out.counters))
    written = peek(sender.encode(2))["body"]
    assert [zstandard.ZstdDecompressor().decompress(z) for z in written["zstd"]] == doc
    assert list(written) == ["epoch", "init", "shape", "values", "counters", "rows", "widths", "zstd"]
    assert (written["values"], written["counters"], written["rows"], written["shape"]) == ("f32", "i32z", 2, [4, 2])
    assert written["widths"] == [2, 32, 4, 2]


def test_a_section_of_small_items_packs_several_a_byte():
    rows = np.arange(9)  # gaps 1: width 1, eight a byte; lattice codes 0, -1, 1 zigzag to 0, 1, 2: width 2
    widths, blobs = sections(rows, [0, -1, 1] * 6, [5] * 18, F, "lat")
    assert widths == [1, 2, 4, 0] and blobs[0] == bytes([0xFF, 0x01]) and blobs[3] == b""
    assert blobs[1][:2] == bytes([0b00_10_01_00, 0b01_00_10_01])  # items 0, 1, 2, 0 | 1, 2, 0, 1 from the low bits
    assert blobs[2] == bytes([0xAA] * 4 + [0x0A])  # zigzag(5) = 10 = 0xA, two a byte


def test_the_decompressed_size_limits_are_exact():
    rng = np.random.default_rng(5)
    for coding in ("f32", "f16d", "lat"):  # the sections' sizes as the widths state: at the limit accepted,
        r = 110  # one row more refused before decompressing
        k = r * F
        values = {"f32": rng.normal(0, 1, k + F), "f16d": rng.normal(0, 1, k + F), "lat": rng.integers(-9, 9, k + F)}
        counts = rng.integers(-(2**31), 2**31, k + F)
        ok = body(rows=np.arange(r), values=values[coding][:k], counters=counts[:k], coding=coding)
        limit = sum(-(-n * w // 8) for n, w in zip((r, k, r, k - r), ok["widths"], strict=True))
        assert limit >= 1024 and ok["widths"][2:] == [32, 32]
        shape = (r + 1, F)
        t0 = np.zeros(shape, np.float32)
        rec = receiver(CodecConfig(max_decompressed_bytes=limit), initial(t0))
        ok |= {"init": fingerprint(t0), "shape": list(shape)}
        assert rec.decode(frame(ok, 1), sender=1).version == 1
        over = body(rows=np.arange(r + 1), values=values[coding], counters=counts, coding=coding)
        over |= {"init": fingerprint(t0), "shape": list(shape), "zstd": [b"junk"] * 4}
        rejected("oversize_decompressed", rec.decode, frame(over, 2), sender=1)
    whole = receiver().decode(frame(body(idx=np.arange(N), values=np.ones(N), counters=np.ones(N)), 1), sender=1)
    assert (whole.theta == 1).all()  # R == P is fine
