"""The codec's envelopes and control messages (schema 5): signatures, limits, bodies, replays, rejection log, keys.

Messages are forged here from docs/wire-format.md ("Frame", "Envelope", "Control bodies"): a msgpack map of the
documented keys in the documented order, packed with use_bin_type=True, followed by the sender's Ed25519 signature
(shared mode: its key derived from the team key), never with the codec's own helpers, so these tests also check the
documentation.
"""

from __future__ import annotations

import msgpack
import pytest
from codec_cases import rejected
from wire_doc import envelope, sign
from wire_doc import frame as doc_frame

from transport.codec import CONTROL_SCHEMAS, KINDS, Codec, CodecConfig, Rejected, RejectionLog, load_team_key
from udon_common.errors import ConfigError

pytestmark = pytest.mark.timeout(60)

KEY = b"envelope-test-key-0123456789abcdef"
NOW = 1_700_000_000.0  # the test clock (seconds since the epoch): seq = microseconds


def clock(start: float = NOW):
    """A deterministic clock for a Codec: each reading is 1 ms after the one before."""
    t = [start]

    def read() -> float:
        t[0] += 1e-3
        return t[0]

    return read


def codec(agent: int, cfg: CodecConfig = CodecConfig(), key: bytes = KEY) -> Codec:
    return Codec(cfg, key, agent, clock=clock())


def frame(env: dict, key: bytes = KEY, signer: int | None = None) -> bytes:
    return doc_frame(env, key, signer)


def signed(packed: bytes) -> bytes:
    return sign(packed, KEY)


CONTROL_BODIES = {
    "ack": {"target": 3, "epoch": 77, "life": 123456789, "version": 9, "held": [4, 8, 9]},
    "status": {
        "round": 12,
        "frames": 340,
        "losses": {"rgb": 0.01, "depth": 0.2},
        "last_contact": {"2": 1.7e9},
        "bytes_in": 10,
        "bytes_out": 20,
        "rejections": {"2": {"replay": 1}, "other": {"bad_signature": 3}},
        "method": "udon",  # extra plain fields
        "nested": {"a": [[[1]]], "b": None, "c": True, "d": -2.5},
    },
    "link_ctl": {
        "src": 1,
        "dst": None,
        "success": 0.1,
        "rate_bytes_per_s": 2e5,
        "latency_s": 0.05,
        "up": True,
        "budget_bytes": 4096,
    },
    "link_query": {"src": 1},
    "roster": {
        "team": "t",
        "operator": bytes(range(32)),
        "agents": {"0": bytes(32), "7": b"\x07" * 32},
        "revoked": [3],
        "signature": b"s" * 64,
    },
    "link_table": {
        "edges": [
            {"src": 1, "dst": 2, "success": 1.0, "rate_bytes_per_s": None, "budget_bytes": None},
            {"src": 2, "dst": None, "up": False},
        ]
    },
}


# ---- the documented example ------------------------------------------------------------------------------------


def test_the_documented_ack_is_what_the_codec_writes_byte_for_byte():
    key = b"example-team-key-0123456789"
    body = {"target": 1, "epoch": 5, "life": 9, "version": 7, "held": [3, 7]}
    env = envelope("ack", body, sender=2, to=1, version=7, seq=1700000000250000, ts=1700000000.25)
    forged = frame(env, key)
    doc_envelope = bytes.fromhex(  # docs/wire-format.md, "Envelope": the example, line by line
        "89"
        "a6736368656d6105"
        "a47465616da475646f6e"
        "a673656e64657202"
        "a2746f01"
        "a46b696e64a361636b"
        "a776657273696f6e07"
        "a3736571cf00060a2418221090"
        "a27473cb41d954fc40100000"
        "a4626f647985"
        "a674617267657401"
        "a565706f636805"
        "a46c69666509"
        "a776657273696f6e07"
        "a468656c64920307"
    )
    doc_signature = bytes.fromhex(
        "ba37f293daed943f3df1898fd7efd967a3906999825b3dfd658ebb29a25cbdfa"
        "65057f8efa67c05c667d95b78eeb72aa20df29a2c727469a83d7dec61f415a05"
    )
    assert forged == doc_envelope + doc_signature and len(forged) == 182
    written = Codec(CodecConfig(), key, 2, clock=lambda: 1700000000.25).encode_control("ack", body, version=7, to=1)
    assert written == forged  # Ed25519 signatures are deterministic
    env = Codec(CodecConfig(), key, 1).open(forged, sender=2)
    assert (env.kind, env.sender, env.to, env.version, env.seq, env.timestamp) == (
        "ack",
        2,
        1,
        7,
        1700000000250000,
        1700000000.25,
    )
    assert env.body == body and env.nbytes == 182
    rejected("wrong_recipient", Codec(CodecConfig(), key, 3).open, forged, sender=2)  # an ack for agent 1 only


# ---- control kinds ---------------------------------------------------------------------------------------------


def test_every_control_kind_round_trips():
    assert set(CONTROL_BODIES) == set(CONTROL_SCHEMAS) and set(KINDS) == {"map", "snapshot", *CONTROL_SCHEMAS}
    a, b = codec(1), codec(2)
    for kind, body in CONTROL_BODIES.items():
        data = a.encode_control(kind, body, version=5, to=2 if kind == "ack" else None)
        env = b.decode_control(data, sender=1, kind=kind)
        assert (env.kind, env.sender, env.version, env.body, env.nbytes) == (kind, 1, 5, body, len(data))
        forged = frame(envelope(kind, body, version=5, seq=env.seq + 1))  # the doc's layout opens the same way
        assert b.open(forged, sender=1).body == body


ACK, ROSTER = CONTROL_BODIES["ack"], CONTROL_BODIES["roster"]
BAD_BODIES = [
    ("ack", {k: v for k, v in ACK.items() if k != "life"}),  # every field is required
    ("ack", {k: v for k, v in ACK.items() if k != "held"}),
    ("ack", {**ACK, "extra": 1}),  # closed schema
    ("ack", {**ACK, "life": -1}),
    ("ack", {**ACK, "life": "9"}),
    ("ack", {**ACK, "life": True}),
    ("ack", {**ACK, "life": 1.0}),
    ("ack", {**ACK, "epoch": None}),
    ("ack", {**ACK, "target": 10**9}),  # agent ids are 0 .. 10^9 - 1
    ("ack", {**ACK, "held": list(range(66))}),  # <= 65 versions
    ("ack", {**ACK, "held": [1, -2]}),
    ("ack", {**ACK, "held": 3}),
    ("link_ctl", {"src": 1, "dst": 2, "budget_bytes": 0}),  # budget_bytes >= 1 or null
    ("link_ctl", {"src": 1, "dst": 2, "budget_bytes": -5}),
    ("link_ctl", {"src": 1, "dst": 2, "budget_bytes": 1.5}),
    ("link_ctl", {"src": 1, "dst": 2, "budget_bytes": True}),
    ("link_ctl", {"src": 1, "dst": 2, "budget_bytes": "4096"}),
    ("link_ctl", {"src": 1, "dst": 2, "success": 1.5}),
    ("link_ctl", {"src": 1, "dst": 2, "latency_s": float("nan")}),
    ("link_ctl", {"src": 1, "dst": 2, "latency_s": 3601.0}),
    ("link_ctl", {"src": 1, "dst": 2, "rate_bytes_per_s": -1.0}),
    ("link_ctl", {"src": 1, "dst": 2, "up": 1}),
    ("link_ctl", {"src": 1}),  # dst is required (null = every edge of src)
    ("link_query", {"src": 1, "extra": 2}),
    ("link_table", {"edges": [{"src": 1, "dst": 2, "budget_bytes": 0}]}),
    ("link_table", {"edges": [{"src": 1, "dst": 2}] * 4097}),
    ("roster", {**ROSTER, "operator": bytes(31)}),  # 32 raw bytes
    ("roster", {**ROSTER, "agents": {"x": bytes(32)}}),
    ("roster", {**ROSTER, "agents": {str(10**9 - 1): bytes(32)}}),  # the operator's id is no agent's
    ("roster", {**ROSTER, "revoked": [-1]}),
    ("roster", {**ROSTER, "signature": "s" * 64}),
    ("roster", {k: v for k, v in ROSTER.items() if k != "revoked"}),
    ("status", {"round": True}),
    ("status", {"frames": 1}),  # round is required
    ("status", {"round": 1, "x": float("inf")}),
    ("status", {"round": 1, "x": {"a": [[[[1]]]]}}),  # nested deeper than 4
    ("status", {"round": 1, "rejections": {"2": {"replay": -1}}}),
]


def test_bad_control_bodies_are_refused_on_both_ends():
    a, b = codec(1), codec(2)
    for kind, body in [
        ("link_ctl", {"src": 1, "dst": 2, "budget_bytes": 1}),  # the bounds themselves are fine
        ("link_ctl", {"src": 1, "dst": 2, "budget_bytes": None, "latency_s": 3600.0}),
        ("ack", {**ACK, "life": 2**63 - 1, "held": list(range(65))}),
    ]:
        assert b.open(a.encode_control(kind, body, to=2 if kind == "ack" else None), sender=1).body == body
    seq = 2_000_000_000_000_000
    for i, (kind, body) in enumerate(BAD_BODIES):
        with pytest.raises(ValueError):
            a.encode_control(kind, body)
        rejected("bad_body", b.open, frame(envelope(kind, body, seq=seq + i)), sender=1)
    with pytest.raises(ValueError):
        a.encode_control("map", {})
    # a refused body moves no sequence number: an older good message of each kind is still taken
    for kind, body in CONTROL_BODIES.items():
        assert b.open(frame(envelope(kind, body, seq=seq - 1)), sender=1).kind == kind


def test_control_replays_and_older_sequence_numbers_are_refused():
    a, b = codec(1), codec(2)
    first, second = (a.encode_control("ack", {**ACK, "version": v}, to=2) for v in (1, 2))
    b.open(second, sender=1)
    rejected("replay", b.open, second, sender=1)
    rejected("stale", b.open, first, sender=1)
    b.open(a.encode_control("status", {"round": 1}), sender=1)  # sequence numbers count per (sender, kind)
    b.open(frame(envelope("ack", ACK, sender=3, seq=5)), sender=3)  # ... and per sender
    state = b.state_dict()
    restored = codec(2)
    restored.load_state_dict(state)
    rejected("replay", restored.open, second, sender=1)
    rejected("stale", restored.open, frame(envelope("ack", ACK, sender=3, seq=4)), sender=3)
    assert restored.open(a.encode_control("ack", ACK, to=2), sender=1).kind == "ack"
    # the writer's seq: max(previous + 1, microseconds of its clock), strictly increasing even for a stuck clock
    stuck = Codec(CodecConfig(), KEY, 1, clock=lambda: NOW)
    seqs = [msgpack.unpackb(stuck.encode_control("status", {"round": 1})[:-64])["seq"] for _ in range(3)]
    assert seqs == [int(NOW * 1e6), int(NOW * 1e6) + 1, int(NOW * 1e6) + 2]


def good_status(**kw) -> dict:
    return envelope("status", {"round": 1}, **kw)


def test_envelope_field_rejections_in_the_documented_order():
    b = codec(2)
    ok = frame(good_status())
    cfg_small = CodecConfig(max_message_bytes=1024)
    rejected("oversize", codec(2, cfg_small).open, ok + bytes(1025 - len(ok)), sender=1)
    rejected("oversize", codec(2, cfg_small).open, frame(good_status()) + bytes(2000), sender=1)
    rejected("truncated", b.open, ok[:64], sender=1)
    rejected("truncated", b.open, b"", sender=1)
    rejected("self_sender", b.open, frame(good_status(sender=2)), sender=2)  # a key naming the receiver itself
    rejected("bad_signature", b.open, ok[:65], sender=1)
    rejected("bad_signature", b.open, ok, sender=3)  # agent 1's signature on a key naming agent 3
    rejected("bad_signature", codec(2, cfg_small).open, ok + bytes(1024 - len(ok)), sender=1)  # 1024: not oversize
    rejected("bad_signature", b.open, ok[1:], sender=1)
    rejected("bad_signature", b.open, frame(good_status(), b"another-key-0123456789"), sender=1)
    rejected("bad_signature", b.open, ok[:-1] + bytes([ok[-1] ^ 1]), sender=1)
    env = good_status()
    cases = {
        "bad_envelope": [
            signed(b"\xc1" * 10),  # not msgpack
            signed(msgpack.packb(env) + b"\x00"),  # trailing data
            signed(msgpack.packb(list(env.values()))),  # not a map
            signed(msgpack.packb({**env, "extra": 1})),
            signed(msgpack.packb({k: v for k, v in env.items() if k != "ts"})),
            signed(msgpack.packb({**env, "team": 7})),
            signed(msgpack.packb({**env, "sender": "1"})),
            signed(msgpack.packb({**env, "version": True})),
            signed(msgpack.packb({**env, "seq": 1.5})),
            signed(msgpack.packb({**env, "seq": -1})),
            signed(msgpack.packb({**env, "version": 2**63})),
            signed(msgpack.packb({**env, "ts": 1})),
            signed(msgpack.packb({**env, "body": [1]})),
            signed(msgpack.packb({**env, "body": {"round": 1, "x": msgpack.ExtType(1, b"x")}})),  # no ext types
            signed(msgpack.packb({**env, "body": {"round": 1, "x": "s" * (64 * 1024 + 1)}})),  # str <= 64 KiB
            signed(msgpack.packb({**env, "body": {"round": 1, "x": [0] * 65537}})),  # arrays <= 65536
            signed(msgpack.packb({**env, "body": {"round": 1, "x": {str(i): 0 for i in range(4097)}}})),  # maps
            signed(b"\x91" * 5000 + b"\xc0"),  # nested 5000 deep
            signed(b"\xdf\xff\xff\xff\xff"),  # a map header claiming 2^32 - 1 entries
            signed(msgpack.packb({**env, "body": {"round": 1, "x": {1: 2}}})),  # map keys are str
            signed(msgpack.packb({**env, "body": {"round": 1, "x": [{}] * 20_000}})),  # > 16384 containers
            signed(msgpack.packb({**env, "body": {"round": 1, "x": [[0] * 60_000] * 5}})),  # > 2^18 elements
            signed(msgpack.packb({k: v for k, v in env.items() if k != "to"})),
            signed(msgpack.packb({**env, "to": 2})),  # a status names no recipient
            signed(msgpack.packb({**env, "ts": float("inf")})),  # ts is finite
        ],
        "unknown_schema": [frame(good_status(schema=s)) for s in (1, 2, 3, 4, 6, "5", None, True, 5.0)]
        + [signed(msgpack.packb({k: v for k, v in good_status(schema=6).items() if k != "ts"}))],  # schema first
        "wrong_team": [frame(good_status(team="other")), frame({**good_status(team="other"), "kind": "teleport"})],
        "unknown_kind": [frame(envelope(k, {"round": 1})) for k in ("teleport", "MAP", "", "snapshot_request")]
        + [frame(envelope("teleport", {"round": 1}, sender=4), signer=1)],  # unknown_kind before wrong_sender
    }
    for reason, frames in cases.items():
        for data in frames:
            rejected(reason, b.open, data, sender=1)
    rejected("wrong_sender", b.open, frame(good_status(), signer=4), sender=4)  # 4 signs "I am 1"
    rejected("wrong_sender", b.decode_control, frame(good_status(), signer=4), sender=4, kind="ack")  # before kind
    ack = envelope("ack", ACK, seq=1_700_000_000_600_000)
    rejected("wrong_recipient", b.open, frame({**ack, "to": 3}), sender=1)
    rejected("wrong_recipient", b.open, frame({**ack, "to": None}), sender=1)
    rejected("wrong_recipient", b.open, frame({**ack, "to": "2"}), sender=1)
    rejected("implausible", b.open, frame(good_status(version=2**40 + 1)), sender=1)  # versions <= 2^40
    rejected("wrong_kind", b.decode_control, ok, sender=1, kind="ack")
    rejected("wrong_kind", b.open, ok, sender=1, kinds=("map", "snapshot"))
    assert b.open(ok, sender=1).kind == "status"  # none of the rejections above took its sequence number
    rejected("replay", b.open, ok, sender=1)
    rejected("bad_body", b.open, frame({**good_status(), "body": {"round": -1}}), sender=1)  # before replay


def test_flipping_any_byte_breaks_the_signature():
    a, b = codec(1), codec(2)
    data = a.encode_control("ack", ACK, to=2)
    for i in range(len(data)):
        for bit in (0x01, 0x80):
            flipped = bytearray(data)
            flipped[i] ^= bit
            rejected("bad_signature", b.open, bytes(flipped), sender=1)
    assert b.open(data, sender=1).body == ACK


# ---- rejection log, keys, config ---------------------------------------------------------------------------------


def test_rejection_log_counts_and_says_first_time():
    log = RejectionLog()
    assert log.first_time(2, "replay") and not log.first_time(2, "replay")
    assert log.first_time(3, "replay") and log.first_time(2, "bad_signature")
    assert log.count() == 4 and log.count(peer=2) == 3 and log.count(reason="replay") == 3
    assert log.count(peer=3, reason="bad_signature") == 0
    assert log.as_dict() == {"2": {"bad_signature": 1, "replay": 2}, "3": {"replay": 1}}
    with pytest.raises(ValueError, match="unknown rejection reason"):
        Rejected("need_snapshot", "schema 2 has none")


def test_rejection_log_stays_bounded_under_made_up_peer_ids():
    log = RejectionLog(max_peers=3)
    for peer in range(1000):  # anyone can publish on map/0/<any id>: the ids are not authenticated
        log.first_time(peer, "bad_signature")
    assert not log.first_time(500, "bad_signature")  # "other" already counted this reason
    assert log.first_time(999, "truncated")  # ... but not this one
    log.first_time(1, "replay")  # a peer counted one by one stays so
    assert log.count() == 1003 and log.count(peer=1) == 2
    assert log.as_dict() == {
        "0": {"bad_signature": 1},
        "1": {"bad_signature": 1, "replay": 1},
        "2": {"bad_signature": 1},
        "other": {"bad_signature": 998, "truncated": 1},
    }


def test_load_team_key(tmp_path, monkeypatch):
    path = tmp_path / "team.key"
    path.write_text("s3cret-s3cret-s3cret\n")
    for mode in (0o644, 0o640, 0o604, 0o660):  # readable by group or others: refused, with the fix
        path.chmod(mode)
        with pytest.raises(ConfigError, match=f"mode {mode:04o}.*chmod 600"):
            load_team_key(str(path), None)
    path.chmod(0o600)
    assert load_team_key(str(path), None) == b"s3cret-s3cret-s3cret"
    path.write_bytes(b" \t\x00binary-key-bytes\xff\r\n")  # bytes as they are, ASCII whitespace stripped
    assert load_team_key(str(path), None) == b"\x00binary-key-bytes\xff"
    monkeypatch.setenv("UDON_TEST_KEY", "  env-key-0123456789-\u00e9 ")
    assert load_team_key(None, "UDON_TEST_KEY") == "env-key-0123456789-\u00e9".encode()
    monkeypatch.delenv("UDON_TEST_UNSET_KEY", raising=False)
    for args, match in [
        ((None, None), "no team key"),
        ((str(path), "UDON_TEST_KEY"), "only one"),
        ((str(tmp_path / "missing"), None), "does not exist"),
        ((None, "UDON_TEST_UNSET_KEY"), "not set"),
    ]:
        with pytest.raises(ConfigError, match=match):
            load_team_key(*args)
    path.write_text("  fifteen-bytes!!  \n")
    with pytest.raises(ConfigError, match="at least 16"):
        load_team_key(str(path), None)
    path.write_text("sixteen-bytes!!!\n")
    assert load_team_key(str(path), None) == b"sixteen-bytes!!!"


def test_config_validation():
    for bad in (
        dict(quantize="int8"),
        dict(schema_version=4),
        dict(schema_version=6),
        dict(zstd_level=0),
        dict(zstd_level=20),
        dict(team=""),
        dict(team="a/b"),
        dict(team="\u00e9quipe"),
        dict(max_message_bytes=1023),
        dict(max_decompressed_bytes=10),
        dict(max_control_bytes=1023),
        dict(lattice_step=float("nan")),
        dict(lattice_step=0.0),
        dict(lattice_step=2.0**-61),
        dict(lattice_step=1.5),
        dict(lattice_step=float("inf")),
        dict(counter_step=0),
        dict(counter_step=2**20 + 1),
        dict(pending_versions=0),
        dict(pending_versions=65),
        dict(pending_maps=-1.0),
        dict(pending_maps=float("nan")),
    ):
        with pytest.raises(ValueError):
            CodecConfig(**bad)
    for fine in (
        dict(lattice_step=2.0**-60),
        dict(lattice_step=1.0),
        dict(counter_step=1),
        dict(counter_step=2**20),
        dict(zstd_level=19),
        dict(pending_versions=64),
        dict(pending_maps=0.0),
        dict(quantize="none"),
        dict(quantize="fp16"),
        dict(max_message_bytes=1024),
    ):
        CodecConfig(**fine)
    assert CodecConfig().quantize == "lattice" and CodecConfig().pending_cap(1000) == 2 * 1000 * 12
    with pytest.raises(ValueError, match="16 bytes"):
        Codec(CodecConfig(), b"short", 1)
    with pytest.raises(ValueError, match="agent_id"):
        Codec(CodecConfig(), KEY, 10**9)
    with pytest.raises(ValueError, match="agent_id"):
        Codec(CodecConfig(), KEY, -1)
