"""Roster updates while a team runs: the agent's check of a ``roster`` message (docs/security.md, "Roster updates").

The operator (``udon keys push``) publishes the roster of its key folder on ``udon/<team>/ctl/roster/<from>``, and
every agent passes the newest one it adopted on, as it is, to each peer that joins. Only the operator's signature
makes one count, twice: on the envelope (sender ``OPERATOR_ID``) and on the roster itself (``Roster.check``, what a
roster.toml carries). It replaces the roster in force only as its successor (``Roster.succeeds``: same team and
operator key, higher version, no revocation lifted), so a replayed older roster is ignored and no robot's key can
add itself or bring a revoked robot back.
"""

from __future__ import annotations

from dataclasses import dataclass

from transport import keys
from transport.codec import Codec, Rejected, Roster
from udon_common.errors import ConfigError


@dataclass(frozen=True)
class RosterChange:
    """A roster update an agent adopted: its version, the ids it revoked and those it added."""

    version: int
    revoked: frozenset[int]
    added: frozenset[int]

    @classmethod
    def between(cls, old: Roster, new: Roster) -> RosterChange:
        return cls(new.version, frozenset(new.revoked - old.revoked), frozenset(set(new.agents) - set(old.agents)))


def check_update(codec: Codec, payload: bytes) -> tuple[Roster | None, int]:
    """(the roster in ``payload`` if it may replace ``codec``'s, else None when it is not newer: a replay or an
    older one passed on; the message's version). :class:`Rejected` otherwise: ``bad_signature`` when the operator
    did not sign the envelope, ``bad_roster`` when the roster is no successor of ours or its own signature fails.
    Adopting it is the caller's (``Keyring.adopt``)."""
    current = codec.keyring.roster
    env = codec.decode_control(payload, sender=keys.OPERATOR_ID, kind="roster")
    if current is None:
        raise Rejected("bad_roster", "this team runs in shared mode (no key folder): it has no roster to replace")
    roster = Roster.from_body(env.body, env.version)
    if roster.version <= current.version:
        return None, roster.version
    try:
        roster.check("roster update")
    except ConfigError as err:
        raise Rejected("bad_roster", str(err)) from None
    if why := roster.succeeds(current):
        raise Rejected("bad_roster", why)
    return roster, roster.version
