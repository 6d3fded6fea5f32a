"""The Zenoh key layout of a team (who publishes what is in docs/keys.md). Build and parse keys here only.

Agent ids are integers >= 0; ``<to>`` comes before ``<from>`` in addressed keys so that an agent subscribes to
everything sent to it with one wildcard (``udon/<team>/map/<me>/*``) and Zenoh routes each message to its
recipient only.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from udon_common.errors import ConfigError

PREFIX = "udon"
ALL = "all"  # the <to> of a control key that concerns every edge of <from> (partition / heal)
OPERATOR_ID = 10**9 - 1  # the sender id udon-link signs control messages with (the codec's MAX_AGENT_ID)
MAX_AGENT_ID = OPERATOR_ID - 1  # agents use 0..MAX_AGENT_ID
_TEAM = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
_ID = re.compile(r"^(0|[1-9][0-9]{0,8})$")


class BadKey(ValueError):
    """A key that is not part of the layout (ignored by receivers, counted as malformed)."""


def check_team(team: str) -> str:
    """``team`` if it is usable inside a key (letters, digits, '-' and '_'), else :class:`ConfigError`."""
    if not isinstance(team, str) or not _TEAM.match(team):
        raise ConfigError(
            f"team name {team!r} must be 1-64 letters, digits, '-' or '_' (it becomes part of every "
            "Zenoh key); set transport.team in agents.toml or pass --team"
        )
    return team


def check_id(agent: int) -> int:
    """``agent`` if it is a valid agent id (an integer in [0, MAX_AGENT_ID]), else :class:`ConfigError`."""
    if isinstance(agent, bool) or not isinstance(agent, int) or not 0 <= agent <= MAX_AGENT_ID:
        raise ConfigError(f"agent id {agent!r} must be an integer in [0, {MAX_AGENT_ID}]")
    return agent


def _k(team: str, *parts: object) -> str:
    return "/".join((PREFIX, check_team(team), *map(str, parts)))


# -- concrete keys (what is published / declared) ----------------------------------------------------------------
def alive(team: str, agent: int) -> str:
    """Liveliness token of ``agent`` (declared while its session is open)."""
    return _k(team, "alive", check_id(agent))


def map_msg(team: str, to: int, frm: int) -> str:
    """A part of a map message (full or delta) from ``frm`` to ``to`` (transport.parts)."""
    return _k(team, "map", check_id(to), check_id(frm))


def receipt(team: str, to: int, frm: int) -> str:
    """Receipt from ``frm`` to ``to``: how much of ``to``'s current map message ``frm`` holds (transport.parts)."""
    return _k(team, "receipt", check_id(to), check_id(frm))


def ack(team: str, to: int, frm: int) -> str:
    """Acknowledgement from ``frm`` to ``to`` of the last map version ``frm`` received from ``to``."""
    return _k(team, "ack", check_id(to), check_id(frm))


def status(team: str, agent: int) -> str:
    """Periodic status of ``agent`` (round, frames, per-edge stats)."""
    return _k(team, "status", check_id(agent))


def snapshot(team: str, agent: int) -> str:
    """Queryable of ``agent`` answering with its latest full map snapshot."""
    return _k(team, "snapshot", check_id(agent))


def policy(team: str, agent: int) -> str:
    """Queryable of ``agent`` answering with the newest link table it has seen."""
    return _k(team, "policy", check_id(agent))


def ctl_link(team: str, src: int, dst: int | None) -> str:
    """Link-policy update concerning edge ``src -> dst`` (``dst=None``: every edge to and from ``src``)."""
    return _k(team, "ctl", "link", check_id(src), ALL if dst is None else check_id(dst))


def ctl_roster(team: str, frm: int) -> str:
    """A roster update (the operator's signed message) as ``frm`` publishes it: the operator, or an agent passing
    on the newest one it holds to a peer that joined."""
    return _k(team, "ctl", "roster", frm if frm == OPERATOR_ID else check_id(frm))


# -- wildcards (what is subscribed / queried) --------------------------------------------------------------------
def alive_all(team: str) -> str:
    return _k(team, "alive", "*")


def map_for(team: str, to: int) -> str:
    return _k(team, "map", check_id(to), "*")


def receipt_for(team: str, to: int) -> str:
    return _k(team, "receipt", check_id(to), "*")


def ack_for(team: str, to: int) -> str:
    return _k(team, "ack", check_id(to), "*")


def status_all(team: str) -> str:
    return _k(team, "status", "*")


def policy_all(team: str) -> str:
    return _k(team, "policy", "*")


def ctl_link_all(team: str) -> str:
    return _k(team, "ctl", "link", "*", "*")


def ctl_roster_all(team: str) -> str:
    return _k(team, "ctl", "roster", "*")


# -- parsing -----------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Key:
    """A parsed key. ``sender`` is the agent the key belongs to or comes from; ``recipient`` is set for
    addressed keys (map, ack) and control keys (the edge's destination, None for 'all edges of sender')."""

    team: str
    kind: str  # alive | map | receipt | ack | status | snapshot | policy | ctl_link | ctl_roster
    sender: int
    recipient: int | None = None


_SINGLE = ("alive", "status", "snapshot", "policy")
_ADDRESSED = ("map", "receipt", "ack")


def parse(key: str) -> Key:
    """Inverse of the builders above; :class:`BadKey` for anything else."""
    parts = str(key).split("/")
    if len(parts) < 4 or parts[0] != PREFIX or not _TEAM.match(parts[1]):
        raise BadKey(f"not a udon key: {key!r}")
    team, kind, rest = parts[1], parts[2], parts[3:]
    if kind in _SINGLE and len(rest) == 1:
        return Key(team, kind, _parse_id(rest[0], key))
    if kind in _ADDRESSED and len(rest) == 2:
        return Key(team, kind, sender=_parse_id(rest[1], key), recipient=_parse_id(rest[0], key))
    if kind == "ctl" and len(rest) == 3 and rest[0] == "link":
        dst = None if rest[2] == ALL else _parse_id(rest[2], key)
        return Key(team, "ctl_link", sender=_parse_id(rest[1], key), recipient=dst)
    if kind == "ctl" and len(rest) == 2 and rest[0] == "roster":
        return Key(team, "ctl_roster", sender=OPERATOR_ID if rest[1] == str(OPERATOR_ID) else _parse_id(rest[1], key))
    raise BadKey(f"unknown udon key layout: {key!r} (see docs/keys.md)")


def _parse_id(text: str, key: str) -> int:
    if not _ID.match(text) or int(text) > MAX_AGENT_ID:
        raise BadKey(f"bad agent id {text!r} in key {key!r}")
    return int(text)
