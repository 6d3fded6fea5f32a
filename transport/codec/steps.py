"""UDON's step records on the wire: :class:`StepRecord` <-> a signed "steps" control message (docs/wire-format.md)."""

from __future__ import annotations

from transport.codec.envelope import MAX_STEP_PAIRS, Codec, Envelope
from transport.codec.errors import Rejected
from udon_mesh.consensus.messages import STEP_WINDOW, StepRecord

assert MAX_STEP_PAIRS == STEP_WINDOW, "a record lists at most one step per round of its window"


def encode_steps(codec: Codec, target: int, record: StepRecord) -> bytes:
    """``record`` (made by ``codec``'s own agent for its edge to ``target``) as a signed "steps" message."""
    if record.sender != codec.agent_id:
        raise ValueError(f"step record of agent {record.sender} given to agent {codec.agent_id}'s codec")
    body = {"target": int(target), "round": int(record.round), "pairs": [[int(a), int(b)] for a, b in record.pairs],
            "life": int(record.life), "peer_life": int(record.peer_life)}
    return codec.encode_control("steps", body, version=record.round)


def decode_steps(env: Envelope, me: int) -> StepRecord | None:
    """The :class:`StepRecord` in an opened "steps" envelope; None when it is about another agent's edge.

    Raises Rejected("bad_body") when a pair names a version of the sender that its record says is not final yet, or
    when the life is 0 (lives are non-zero ids; 0 only ever means "none" in ``peer_life``)."""
    if env.kind != "steps":
        raise ValueError(f"not a steps message: {env.kind}")
    body = env.body
    if body["target"] != me:
        return None
    pairs = tuple((a, b) for a, b in body["pairs"])
    if any(a >= body["round"] for a, _ in pairs):
        raise Rejected("bad_body", f"step record of round {body['round']} lists a step of a later version")
    if body["life"] == 0:
        raise Rejected("bad_body", "step record with life 0 (a life is a non-zero id)")
    return StepRecord(env.sender, body["round"], pairs, body["life"], body["peer_life"])
