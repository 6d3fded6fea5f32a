"""Map messages as sparse zstd deltas: :class:`MapSender` and :class:`MapReceiver` (one pair per local agent).

Protocol (docs/wire-format.md, "Bases"): a sender keeps an undo log of its last ``history_versions`` encoded
versions and can delta against any of them that the peer has acked holding; it announces the oldest version it can
still rebuild (``window``), and the receiver keeps undo entries for what it received down to that version, so a
base the sender may pick is one the receiver still holds. Version 0, the common initial map, is always a base.
"""

from __future__ import annotations

from transport.codec.envelope import Codec, Envelope
from udon_mesh.consensus.messages import MapMessage


class MapSender:
    """Encodes one local agent's map for each peer, as a delta against a version that peer holds.

    ``initial``: the common version-0 map (every agent builds the same one from the team seed).
    Assumes a given version's tensors do not change after its first ``encode``. Not thread-safe.
    """

    def __init__(self, codec: Codec, initial: MapMessage):
        raise NotImplementedError

    def encode(self, peer: int, msg: MapMessage) -> bytes:
        """Kind "map": ``msg`` as a delta against the newest version ``peer`` acked that is still in our history
        (version 0 when none). ``msg.version`` must be >= every version encoded before."""
        raise NotImplementedError

    def encode_snapshot(self, msg: MapMessage | None = None) -> bytes:
        """Kind "snapshot": ``msg`` (default: the newest encoded version) against version 0; any receiver applies it."""
        raise NotImplementedError

    def on_ack(self, env: Envelope) -> bool:
        """Learn what ``env.sender`` holds from an "ack" or "snapshot_request" envelope; False if not about us."""
        raise NotImplementedError

    def acked_version(self, peer: int) -> int:
        """The newest of our versions ``peer`` is known to hold (0: only the initial map); skip sending if >=."""
        raise NotImplementedError


class MapReceiver:
    """Holds one local agent's replicas of its peers' maps, and applies their map messages to them."""

    def __init__(self, codec: Codec, initial: MapMessage):
        raise NotImplementedError

    def decode(self, data: bytes, *, sender: int) -> MapMessage:
        """Apply a "map" or "snapshot" message from ``sender`` (named by the Zenoh key); return the new replica.

        Raises :class:`Rejected` or :class:`NeedSnapshot`, and then changes nothing. On success the replica
        moves to the message's version at once. The returned tensors are the caller's own copies."""
        raise NotImplementedError

    def receive(self, env: Envelope) -> MapMessage:
        """``decode`` for an envelope already opened with ``Codec.open``."""
        raise NotImplementedError

    def ack_for(self, sender: int) -> bytes | None:
        """An "ack" telling ``sender`` which of its versions we hold; None before any of its maps was applied."""
        raise NotImplementedError

    def snapshot_request_for(self, sender: int) -> bytes:
        """A "snapshot_request" for ``sender``'s snapshot queryable (after :class:`NeedSnapshot`)."""
        raise NotImplementedError

    def replica(self, sender: int) -> MapMessage | None:
        """A copy of our replica of ``sender``'s map; None before any of its maps was applied."""
        raise NotImplementedError

    def version(self, sender: int) -> int:
        """The version of ``sender``'s map we hold (0: only the initial map)."""
        raise NotImplementedError

    def state_dict(self) -> dict:
        """Replicas for a checkpoint: ``{"replicas": {sender: {"epoch", "version", "theta", "counters"}}}``."""
        raise NotImplementedError

    def load_state_dict(self, state: dict) -> None:
        """Restore replicas saved by ``state_dict`` (history is not saved: bases restart from the replica)."""
        raise NotImplementedError
