"""The codec: the one place where message bytes appear (envelopes, sparse zstd map messages, signatures, limits).

Typical use by a driver (the in-process simulator or the Zenoh daemon), for local agent ``i``::

    codec = Codec(cfg, team_key, agent_id=i, keyring=Keyring.from_folder(keys, cfg.team, i))  # None: shared mode
    sender, receiver = MapSender(codec, initial), MapReceiver(codec, initial)
    sender.advance(agent.make_message(peer))
    bus.put(peer, sender.encode(peer))                                # bytes out: the rows holding what it lacks
    env = codec.open(data, sender=peer_from_key)                      # bytes in: Rejected on anything wrong
    if env.kind in MAP_KINDS:     agent.receive(peer, receiver.receive(env)); bus.put(receiver.ack_for(peer))
    elif env.kind == "ack":       sender.on_ack(env)
    else:                         handle(env.kind, env.body)          # status, link_ctl, link_query, link_table

Byte layout and the base-selection protocol: docs/wire-format.md.
"""

from transport.codec.config import CodecConfig, load_team_key
from transport.codec.envelope import CONTROL_SCHEMAS, DIRECTED, KINDS, MAP_KINDS, MAX_VERSION, Codec, Envelope
from transport.codec.errors import REASONS, Rejected, RejectionLog
from transport.codec.identity import Keyring, Roster
from transport.codec.receiver import MapReceiver, Proposal, Screen, Screened
from transport.codec.seal import TeamSeal
from transport.codec.sender import MapSender, Owed, OwedState

__all__ = [
    "CONTROL_SCHEMAS",
    "DIRECTED",
    "KINDS",
    "MAP_KINDS",
    "MAX_VERSION",
    "REASONS",
    "Codec",
    "CodecConfig",
    "Envelope",
    "Keyring",
    "MapReceiver",
    "MapSender",
    "Owed",
    "OwedState",
    "Proposal",
    "Rejected",
    "RejectionLog",
    "Roster",
    "Screen",
    "Screened",
    "TeamSeal",
    "load_team_key",
]
