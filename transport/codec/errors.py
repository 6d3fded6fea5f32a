"""What a receiver says about a message it will not apply: :class:`Rejected`, and a log of them."""

from __future__ import annotations

from collections import Counter

# Every reason code a ``Rejected`` can carry, with what it means (docs/wire-format.md, "Rejections").
REASONS: dict[str, str] = {
    "oversize": "the message is longer than CodecConfig.max_message_bytes",
    "truncated": "the payload is too short to hold its team seal, or an envelope and its 64-byte signature",
    "bad_tag": "the team seal does not match: not sealed with the team key, altered, or moved to another Zenoh key",
    "self_sender": "the message claims to come from the receiving agent itself",
    "unknown_signer": "the sender has no public key in the roster (never listed, or revoked)",
    "bad_signature": "the sender's Ed25519 signature does not match (signed with another key, or altered)",
    "bad_envelope": "the signed bytes are not a msgpack envelope with the documented fields and types",
    "unknown_schema": "the envelope's schema version is not one this codec speaks",
    "wrong_team": "the envelope names another team",
    "unknown_kind": "the envelope's kind is not a known message kind",
    "wrong_kind": "a known kind, but not the one the caller asked to decode",
    "wrong_sender": "the envelope's sender differs from the sender in the Zenoh key",
    "wrong_recipient": "a directed message (map, ack) names another recipient than the receiving agent",
    "replay": "the same message (map version, or control sequence number) was already accepted",
    "stale": "older than what was already accepted from this sender",
    "bad_body": "a control message body does not match its kind's schema",
    "bad_payload": "a map payload is malformed (fields, counts, steps, lattice codes)",
    "wrong_initial": "the sender's initial map (version 0) differs from ours: different seed or grid config",
    "bad_shape": "the map's [P, F] shape differs from ours",
    "bad_dtype": "an unknown value or counter encoding",
    "oversize_decompressed": "the payload would decompress beyond CodecConfig.max_decompressed_bytes",
    "bad_compression": "the zstd frame is corrupt, or decompresses to a different length than declared",
    "index_range": "an entry index lies outside the [P, F] map",
    "index_order": "entry indices are not strictly increasing",
    "non_finite": "a NaN or Inf parameter value",
    "implausible": "beyond the plausibility bounds: |theta|, counters, or a version that jumps too far",
    "bad_roster": "a roster update that may not replace the roster in force: another team or operator key, a "
    "revocation lifted, or the roster's own operator signature fails",
    "quarantined": "the peer is in quarantine after repeated rejections: its messages are refused unread",
}


class Rejected(Exception):
    """A message that is refused; the receiver's state is unchanged. ``reason_code`` is a key of ``REASONS``."""

    def __init__(self, reason_code: str, detail: str):
        if reason_code not in REASONS:
            raise ValueError(f"unknown rejection reason {reason_code!r}; use one of {', '.join(REASONS)}")
        super().__init__(f"{reason_code}: {detail}")
        self.reason_code = reason_code
        self.detail = detail


OTHER_PEERS = -1  # RejectionLog books peers beyond its first ``max_peers`` here (status key "other")
MAX_TRACKED_PEERS = 256  # distinct peers counted one by one; keys name any id, so a flood must not grow this


class RejectionLog:
    """Counts rejections per (peer, reason) so a driver logs each kind of trouble once and reports the rest.

    The peer is whoever the key expression names, before any signature is checked, so anyone on the network can
    make up ids: the first ``max_peers`` distinct peers are counted one by one, later ones together under
    :data:`OTHER_PEERS` (status key ``"other"``), which keeps memory and the status message bounded.
    """

    def __init__(self, max_peers: int = MAX_TRACKED_PEERS) -> None:
        self._counts: Counter[tuple[int, str]] = Counter()
        self._peers: set[int] = set()
        self._max_peers = max_peers

    def first_time(self, peer: int, reason: str) -> bool:
        """Count one rejection of ``peer``'s message for ``reason``; True when it is the first such one."""
        if peer not in self._peers:
            if len(self._peers) < self._max_peers:
                self._peers.add(peer)
            else:
                peer = OTHER_PEERS
        self._counts[(peer, reason)] += 1
        return self._counts[(peer, reason)] == 1

    def count(self, peer: int | None = None, reason: str | None = None) -> int:
        """How many rejections were counted, optionally only for one peer and/or one reason."""
        return sum(
            n for (p, r), n in self._counts.items() if (peer is None or p == peer) and (reason is None or r == reason)
        )

    def as_dict(self) -> dict[str, dict[str, int]]:
        """``{str(peer): {reason: count}}``: plain values, ready for a status message."""
        out: dict[str, dict[str, int]] = {}
        for (p, r), n in sorted(self._counts.items()):
            out.setdefault("other" if p == OTHER_PEERS else str(p), {})[r] = n
        return out

    def merged(self, other: RejectionLog) -> dict[str, dict[str, int]]:
        """:meth:`as_dict` of both logs' counts added up."""
        both = RejectionLog()
        both._counts = self._counts + other._counts
        return both.as_dict()

    def copy(self) -> RejectionLog:
        out = RejectionLog(self._max_peers)
        out._counts, out._peers = Counter(self._counts), set(self._peers)
        return out
