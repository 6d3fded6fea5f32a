"""The mutations of tests/procs/fuzz_messages.py's Forger: (a valid message of a channel, channel, peer) -> bad bytes.

A mixin: the methods use the Forger's random generator, keys, shapes and valid messages (``self.rng``, ``pick``,
``_resign``, ``key``, ``shape``, ``n``, ...); ``Forger.make`` calls ``_m_<label>`` for the label it drew.
"""

from __future__ import annotations

import msgpack
import numpy as np
from wire_doc import TAG, frames, rle, sections, zstd

from transport import keys
from transport.qos import ZENOH_SLACK

AGENT = 0  # the agent under fuzz
OPERATOR = keys.OPERATOR_ID  # link tables are signed (and their rejections booked) as udon-link
WRONG_KEY = b"not-the-team-key-0123456789abcdef"
JUNK = (None, -1, 0, 2**62, 2**64 - 1, "x", b"\0" * 16, [1], {"a": 1}, 1.5, True, float("nan"), float("inf"), "map")


class Mutations:
    """Every ``_m_<label>`` mutation of the fuzzer (see fuzz_messages.Forger for the labels of each channel)."""

    # -- mutations: (a valid message of the channel, channel, peer) -> bad bytes ------------------------------------
    def _m_truncate_short(self, src, ch, peer):
        return src[: int(self.rng.integers(0, TAG + 1))]

    def _m_truncate(self, src, ch, peer):
        return src[: int(self.rng.integers(TAG + 1, len(src)))]

    def _m_bitflip(self, src, ch, peer):
        out = bytearray(src)
        for i in self.rng.choice(len(out), int(self.rng.integers(1, 9)), replace=False):
            out[i] ^= 1 << int(self.rng.integers(8))
        return bytes(out)

    def _m_extend(self, src, ch, peer):
        return src + self.rng.bytes(int(self.rng.integers(1, 65)))

    def _m_oversize(self, src, ch, peer):  # 1 to ZENOH_SLACK / 2 bytes past max_message_bytes
        # Zenoh itself drops a sample over the bus's limits + ZENOH_SLACK, before the gate can count it; the map
        # part's header, the seal and Zenoh's own message header ride on top of these bytes
        over = int(self.rng.integers(1, ZENOH_SLACK // 2 + 1))
        return src + bytes(self.cfg.max_message_bytes - len(src) + over)

    def _m_wrong_key(self, src, ch, peer):
        return self._resign(src, lambda e: None, WRONG_KEY, peer)

    def _m_garbage(self, src, ch, peer):
        return self.rng.bytes(int(self.rng.integers(1, 4096)))

    def _m_forged_sender(self, src, ch, peer):  # the key names one sender, the envelope another
        other = self.pick([a for a in (AGENT, 1, 2, 5, 99, OPERATOR) if a != peer])
        return self._resign(src, lambda e: e.update(sender=other), self.key, peer)  # signed by the key's sender

    def _m_schema(self, src, ch, peer):
        schema = self.pick((0, 1, 2, 99, 2**40, "3", None, -1, 3.0))
        return self._resign(src, lambda e: e.update(schema=schema), self.key, peer)

    def _m_team(self, src, ch, peer):
        team = self.pick(("rivals", "", self.team.upper(), 7, None))
        return self._resign(src, lambda e: e.update(team=team), self.key, peer)

    def _m_kind(self, src, ch, peer):
        kind = self.pick(("bogus", "MAP", "", "ack ", "k" * 300))
        return self._resign(src, lambda e: e.update(kind=kind), self.key, peer)

    def _m_envelope(self, src, ch, peer):
        env = msgpack.unpackb(src[:-TAG], raw=False)
        choice = int(self.rng.integers(9))
        if choice == 0:
            env.pop(self.pick(sorted(env)))
        elif choice == 1:
            env["extra"] = 1
        elif choice == 2:
            env[self.pick(("ts", "seq", "version", "sender"))] = self.pick((-1, 2**63, 2**64 - 1, "1", 1.0, [1]))
        elif choice == 3:
            env["body"] = self.pick(([1, 2], "body", None, b"\0"))
        elif choice == 4:
            return self._sign(b"\xc1" + src[1:-TAG], self.key, peer)  # 0xc1: a byte msgpack never uses
        elif choice == 5:
            return self._sign(msgpack.packb(list(env.values()), use_bin_type=True), self.key, peer)  # not a map
        elif choice == 6:
            return self._sign(src[:-TAG] + b"\x00", self.key, peer)  # trailing data
        elif choice == 7:
            return self._sign(b"\x91" * 5000 + b"\xc0", self.key, peer)  # 5000 nested arrays
        else:
            return self._sign(b"\xdf\xff\xff\xff\xff", self.key, peer)  # a map header claiming 2^32 - 1 entries
        return self._sign(msgpack.packb(env, use_bin_type=True), self.key, peer)

    def _m_junk(self, src, ch, peer):  # as tests/test_codec.py's fuzz loop: one field of envelope or body := junk
        def mutate(env):
            where = env["body"] if self.rng.random() < 0.6 and env["body"] else env
            where[self.pick(sorted(where))] = self.pick(JUNK)

        return self._resign(src, mutate, self.key, peer)

    def _m_wrong_kind(self, src, ch, peer):  # a real message of a kind this key does not carry, from the peer
        signer = self.codec(peer)
        if ch == "map":
            return self.pick(
                (
                    lambda: signer.encode_control("ack", self.held(), version=3, to=AGENT),
                    lambda: signer.encode_control("status", {"round": 3, "frames": 1}),
                    lambda: signer.encode_control("link_query", {"src": 1}),
                )
            )()
        if ch == "ctl":
            return self.pick(
                (
                    lambda: self._resign(self._maps[0], lambda e: e.update(sender=OPERATOR), self.key),
                    lambda: signer.encode_control("link_ctl", {"src": 1, "dst": None, "up": False}),
                    lambda: signer.encode_control("status", {"round": 3}),
                )
            )()
        return self.pick(
            (
                lambda: self._resign(self._maps[0], lambda e: e.update(sender=peer), self.key),
                lambda: signer.encode_control("status", {"round": 3}),
                lambda: signer.encode_control("link_table", {"edges": []}),
            )
        )()

    # map payloads (docs/wire-format.md, "Map payload"); the agent holds no replica of the key senders' maps
    def _body(self, src, mutate):
        return self._resign(src, lambda e: mutate(e["body"], e), self.key, self._peer)

    def _m_body_keys(self, src, ch, peer):
        return self._body(
            src,
            lambda b, e: b.pop(self.pick(sorted(b))) if self.rng.random() < 0.5 else b.update(extra=self.pick(JUNK)),
        )

    def _m_body_types(self, src, ch, peer):
        field, value = self.pick(
            (
                ("epoch", -1),
                ("epoch", 2**63),
                ("rows", True),
                ("zstd", "x"),
                ("init", [1] * 16),
                ("rows", 1.5),
                ("rows", -5),
                ("epoch", None),
                ("init", "x" * 16),
            )
        )
        return self._body(src, lambda b, e: b.update({field: value}))

    def _m_shape(self, src, ch, peer):
        p, f = self.shape
        shape = self.pick(([p, f + 1], [f, p], [p], "x", [p, f, 1], [-p, f], [p * 2, f], None, [float(p), f]))
        return self._body(src, lambda b, e: b.update(shape=shape))

    def _m_initial(self, src, ch, peer):
        return self._body(src, lambda b, e: b.update(init=self.rng.bytes(self.pick((16, 15, 0)))))

    def _m_dtype(self, src, ch, peer):  # an unknown coding of one section (without that section's lattice step)
        if self.rng.random() < 0.5:
            return self._body(
                src, lambda b, e: (b.pop("step", None), b.update(values=self.pick(("f64", "i8", "F32", 7, None))))
            )
        return self._body(
            src,
            lambda b, e: (
                b.pop("counter_step", None),
                b.update(counters=self.pick(("i64", "", None, "I32Z", "i32zd"))),
            ),
        )

    def _m_lattice_step(self, src, ch, peer):
        step = self.pick((2.0, 0.0, -0.5, float("nan"), float("inf"), 1e-30, 0.1, "0.2"))
        return self._body(src, lambda b, e: b.update(values="lat", step=step))

    def _m_rows_bomb(self, src, ch, peer):
        return self._body(src, lambda b, e: b.update(rows=self.pick((10**9, 2**62, self.shape[0] * 1000))))

    def _m_rows_over(self, src, ch, peer):
        return self._body(src, lambda b, e: b.update(rows=self.shape[0] + int(self.rng.integers(1, 1000))))

    def _m_zstd_truncate(self, src, ch, peer):
        def mutate(b, e):
            i = self._largest(b)
            b["zstd"][i] = b["zstd"][i][: int(self.rng.integers(0, len(b["zstd"][i])))]

        return self._body(src, mutate)

    def _m_zstd_flip(self, src, ch, peer):
        def mutate(b, e):
            i = self._largest(b)
            z = bytearray(b["zstd"][i])
            z[int(self.rng.integers(len(z)))] ^= 1 << int(self.rng.integers(8))
            b["zstd"][i] = bytes(z)

        return self._body(src, mutate)

    def _m_zstd_bomb(self, src, ch, peer):  # 1 GiB of zeros in ~32 kB; the header states 1 GiB, nothing, or the truth
        def mutate(b, e):
            i = self._largest(b)
            b["zstd"][i] = rle(2**30, self.pick((2**30, None, self._section_bytes(b, i))))

        return self._body(src, mutate)

    def _m_zstd_length(self, src, ch, peer):  # a sound frame of the wrong length
        def mutate(b, e):
            i = self._largest(b)
            size = self._section_bytes(b, i) + int(self.pick((-12, -1, 1, 12, 4096)))
            b["zstd"][i] = zstd(bytes(max(0, size)))

        return self._body(src, mutate)

    @staticmethod
    def _largest(b: dict) -> int:
        """The section of a map body with the longest frame (the one a zstd mutation hits)."""
        return max(range(len(b["zstd"])), key=lambda i: len(b["zstd"][i]))

    def _section_bytes(self, b: dict, i: int) -> int:
        """The decompressed size of section ``i`` that a map body's ``rows`` and ``widths`` state
        (docs/wire-format.md)."""
        r, f = b["rows"], self.shape[1]
        return -(-(r, r * f, r, r * (f - 1))[i] * b["widths"][i] // 8)

    def forge(self, src, rows, values, counters, coding="f32", step=0.25) -> bytes:
        """``src`` with its payload replaced by ``rows`` [R] (gaps may be 0), their entries' values (``coding``)
        and counter codes [R * F], as the doc's sections, a zstd frame each (a ``step`` with lattice values, else
        none)."""
        widths, blobs = sections(rows, values, counters, self.shape[1], coding)

        def mutate(b, e):
            b.update(rows=len(rows), values=coding, widths=widths, zstd=frames(blobs))
            b.pop("step", None)
            b.update({"step": step} if coding == "lat" else {})

        return self._body(src, mutate)

    def _some_rows(self, k: int) -> np.ndarray:
        return np.sort(self.rng.choice(self.shape[0], k, replace=False))

    def _m_non_finite(self, src, ch, peer):
        k, f = int(self.rng.integers(1, 64)), self.shape[1]
        values = self.rng.normal(0, 1e-2, k * f)
        values[int(self.rng.integers(k * f))] = self.pick((np.nan, np.inf, -np.inf))
        return self.forge(src, self._some_rows(k), values, np.ones(k * f, np.int32), self.pick(("f32", "f16d")))

    def _m_index_range(self, src, ch, peer):
        k, f = int(self.rng.integers(1, 64)), self.shape[1]
        rows = self._some_rows(k)
        rows[-1] = self.shape[0] + int(self.rng.integers(0, 2**20))
        return self.forge(src, rows, np.zeros(k * f), np.ones(k * f, np.int32))

    def _m_index_order(self, src, ch, peer):  # a row listed twice: a gap of 0
        k, f = int(self.rng.integers(2, 64)), self.shape[1]
        rows = self._some_rows(k)
        j = int(self.rng.integers(1, k))
        rows[j] = rows[j - 1]
        return self.forge(src, rows, np.zeros(k * f), np.ones(k * f, np.int32))

    def _m_lattice_code(self, src, ch, peer):  # lattice codes beyond +-2^21 steps
        k, f = int(self.rng.integers(1, 64)), self.shape[1]
        codes = np.full(k * f, 2**21 + int(self.rng.integers(1, 2**20)), np.int64) * self.pick((1, -1))
        return self.forge(src, self._some_rows(k), codes, np.ones(k * f, np.int32), "lat")

    # control bodies (ack, link_table)
    def _m_control_body(self, src, ch, peer):
        def mutate(b, e):
            field = self.pick(sorted(b) + ["extra"])
            if self.rng.random() < 0.3:
                b.pop(field, None)
            else:
                b[field] = self.pick(
                    (
                        -1,
                        10**9,
                        "0",
                        None,
                        float("nan"),
                        float("inf"),
                        1.5,
                        list(range(66)),
                        ["a"],
                        [-1],
                        {"a": [[[[[1]]]]]},
                    )
                )

        return self._body(src, mutate)

    def _m_replay(self, src, ch, peer):
        return self.primers[(ch, peer)]

    def _m_stale(self, src, ch, peer):
        return self._resign(
            self.primers[(ch, peer)],
            lambda e: e.update(seq=e["seq"] - int(self.rng.integers(1, 10**6))),
            self.key,
            peer,
        )

    def _m_table_body(self, src, ch, peer):
        edges = self.pick(
            ("x", [1], None, [{"src": 1}], [{"src": 1, "dst": 0, "extra": 1}] * 2, [{"src": 1, "dst": 0}] * 4097)
        )
        return self._body(src, lambda b, e: b.update(edges=edges))

    def _m_table_edge(self, src, ch, peer):  # one edge field out of range (the schema), or an edge LinkTable refuses
        field, value = self.pick(
            (
                ("success", 2.0),
                ("success", float("nan")),
                ("latency_s", -1.0),
                ("latency_s", 1e9),
                ("rate_bytes_per_s", -5.0),
                ("rate_bytes_per_s", 0.0),
                ("up", "yes"),
                ("src", -1),
                ("dst", 1),
                ("dst", None),
                ("src", 10**9),
            )
        )
        return self._body(src, lambda b, e: b["edges"][0].update({field: value}))

    def _m_table_signer(self, src, ch, peer):  # a link table signed by an agent, not by udon-link
        return self.codec(self.pick((AGENT, 1, 2))).encode_control("link_table", {"edges": []}, version=9)
