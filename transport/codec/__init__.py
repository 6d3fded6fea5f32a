"""The codec: the one place where message bytes appear (envelopes, sparse zstd map deltas, signatures, limits).

Typical use by a driver (the in-process simulator or the Zenoh daemon), for local agent ``i``::

    codec = Codec(cfg, load_team_key(key_file, key_env), agent_id=i)
    sender, receiver = MapSender(codec, initial), MapReceiver(codec, initial)
    bus.put(peer, sender.encode(peer, agent.make_message(peer)))     # bytes out
    env = codec.open(data, sender=peer_from_key)                      # bytes in: Rejected on anything wrong
    if env.kind in MAP_KINDS:     agent.receive(peer, receiver.receive(env)); bus.put(receiver.ack_for(peer))
    elif env.kind in ("ack", "snapshot_request"): sender.on_ack(env)
    else:                         handle(env.kind, env.body)          # status, link_ctl, link_query, link_table

Byte layout and the base-selection protocol: docs/wire-format.md.
"""

from transport.codec.config import CodecConfig, load_team_key
from transport.codec.envelope import CONTROL_SCHEMAS, KINDS, MAP_KINDS, Codec, Envelope
from transport.codec.errors import REASONS, NeedSnapshot, Rejected, RejectionLog
from transport.codec.receiver import MapReceiver
from transport.codec.sender import MapSender

__all__ = [
    "CONTROL_SCHEMAS",
    "KINDS",
    "MAP_KINDS",
    "REASONS",
    "Codec",
    "CodecConfig",
    "Envelope",
    "MapReceiver",
    "MapSender",
    "NeedSnapshot",
    "Rejected",
    "RejectionLog",
    "load_team_key",
]
