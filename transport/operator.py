"""What only the operator's signature makes count, as an agent checks it: link tables and roster updates.

Link tables (udon-link; docs/keys.md, "Link policy protocol"): :func:`decode_table`. Roster updates while a team runs
(docs/security.md, "Roster updates"): :func:`check_update`.

The operator (``udon keys push``) publishes the roster of its key folder on ``udon/<team>/ctl/roster/<from>``, and
every agent passes the newest one it adopted on, as it is, to each peer that joins. Only the operator's signature
makes one count, twice: on the envelope (sender ``OPERATOR_ID``) and on the roster itself (``Roster.check``, what a
roster.toml carries). It replaces the roster in force only as its successor (``Roster.succeeds``: same team and
operator key, higher version, no revocation lifted), so a replayed older roster is ignored and no robot's key can
add itself or bring a revoked robot back. A roster that rotates the team key (transport/codec/team_key.py) makes
the agent seal with the new key; it still opens the old one's payloads for ROTATION_GRACE_S.
"""

from __future__ import annotations

from dataclasses import dataclass

from transport import keys
from transport.codec import Codec, Keyring, Rejected, Roster, TeamSeal
from transport.codec.team_key import team_key_of
from transport.link import LinkPolicy, LinkTable
from udon_common.errors import ConfigError, UdonError

ROTATION_GRACE_S = 120.0  # after a team key rotation, payloads sealed with the key before are still opened this long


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


def seal_for(keyring: Keyring, agent_id: int, seal: TeamSeal | None) -> TeamSeal | None:
    """The seal to switch to when the roster in force delivers ``agent_id`` a team key that ``seal`` does not hold
    (it still opens the old key's payloads for ROTATION_GRACE_S); None: keep ``seal``."""
    if keyring.roster is None or seal is None:
        return None
    key = team_key_of(keyring.roster, agent_id, keyring.signing_key)
    return None if key is None or seal.holds(key) else seal.rotated(key, ROTATION_GRACE_S)


def decode_table(codec: Codec, payload: bytes, via: int, default: LinkPolicy) -> tuple[LinkTable, bool]:
    """The link table in ``payload`` and whether the operator signed it (else it is agent ``via``'s initial
    table, version 0, which informs udon-link and is never adopted). :class:`Rejected` for anything else: a table
    of a higher version signed by an agent is ``bad_signature``, a policy no link can have ``bad_body``."""
    try:
        env, operator = codec.decode_control(payload, sender=keys.OPERATOR_ID, kind="link_table"), True
    except Rejected as err:
        if err.reason_code != "bad_signature" or via == keys.OPERATOR_ID:
            raise
        env, operator = codec.decode_control(payload, sender=via, kind="link_table"), False
        if env.version != 0:
            raise Rejected(
                "bad_signature",
                f"agent {via} signed a link table of version {env.version}; only the operator's key may",
            ) from None
    try:
        return LinkTable.from_edges(env.body["edges"], default=default, version=env.version), operator
    except (UdonError, ValueError, TypeError) as err:  # a signed table with an impossible policy (success > 1)
        raise Rejected("bad_body", f"link table: {err}") from None
