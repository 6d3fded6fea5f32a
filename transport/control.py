"""The operator's end of the control protocol (what udon-link and ``udon keys push`` run): read and change the team's
link tables, push a new roster, read status messages, over an observer bus with a codec that signs as
``keys.OPERATOR_ID`` with the operator key.

A change reads the newest link table from the live agents (their policy queryables), edits it, publishes it with
a bumped version on ``udon/<team>/ctl/link/<from>/<to>`` and waits until every live agent serves the new version.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from collections.abc import Set as AbstractSet
from dataclasses import dataclass
from typing import Any

from transport import keys
from transport.bus import ZenohBus
from transport.codec import Codec, CodecConfig, Rejected, Roster, TeamSeal
from transport.config import TransportConfig
from transport.link import LinkPolicy, LinkTable
from transport.operator import decode_table
from udon_common.errors import UdonError

SETTLE_S = 0.3  # after the first agent appears, wait until no new one appeared for this long (gossip fills in)
ROSTER_RESEND_S = 1.0  # push_roster publishes the roster again this often until every live agent confirms


@dataclass(frozen=True)
class ControlConfig:
    """What the operator's end needs to reach a team."""

    transport: TransportConfig  # team, endpoints, key
    default: LinkPolicy  # the agents' default edge policy ([links] of the same agents.toml)
    timeout_s: float  # how long to wait for agents
    team_agents: frozenset[int] = frozenset()  # ids the agents.toml declares ([team] n_agents), alive or not


class LinkController:
    """udon-link's end of the control protocol: an observer bus and a codec that signs as the operator."""

    def __init__(self, cfg: ControlConfig, *, statuses: bool = False, seal: TeamSeal | None = None):
        """``seal``: another seal than the team key's (``udon keys push`` after a rotation: one that also holds the
        key before, so the roster also goes out under it and the agents not yet switched are heard)."""
        self.cfg = cfg
        t = cfg.transport
        self.codec = Codec(CodecConfig(team=t.team), None, keys.OPERATOR_ID, keyring=t.keyring(keys.OPERATOR_ID))
        self.bus = ZenohBus(t, None, receive=("status",) if statuses else (), seal=seal or t.team_seal())
        self.tables: dict[int, LinkTable] = {}  # latest table decoded from each agent
        self.status: dict[int, dict[str, Any]] = {}  # latest status body of each agent
        self.rejected: dict[str, int] = {}  # reason code -> messages refused by our codec

    def __enter__(self) -> LinkController:
        self.bus.open()
        return self

    def __exit__(self, *exc) -> None:
        self.bus.close()

    def agents(self) -> set[int]:
        """Wait for the live agents (at least one, then until the set settles); UdonError if none shows up."""
        deadline = time.monotonic() + self.cfg.timeout_s
        if not self._wait_any(deadline):
            t = self.cfg.transport
            raise UdonError(
                f"no agent of team '{t.team}' reachable within {self.cfg.timeout_s:g}s "
                f"(connect={list(t.connect)}); pass --connect tcp/<host>:<port> with the listen endpoint "
                "of any running agent, and check --team / transport.team"
            )
        seen = self.bus.peers()
        while time.monotonic() < deadline:
            self.bus.wait(SETTLE_S)
            if self.bus.peers() == seen:
                break
            seen = self.bus.peers()
        return seen

    def _wait_any(self, deadline: float) -> bool:
        while not self.bus.peers():
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            self.bus.wait(left)
        return True

    def read_tables(self) -> dict[int, LinkTable]:
        """Every live agent's current table (an unchanged table comes back as a replay: the cached copy)."""
        for agent, payload in self.bus.query_policies(timeout=min(2.0, self.cfg.timeout_s)).items():
            try:
                self.tables[agent], _ = decode_table(self.codec, payload, agent, self.cfg.default)
            except Rejected as err:
                self._reject(err)
        return self.tables

    def read_all(self, agents: AbstractSet[int]) -> dict[int, LinkTable]:
        """:meth:`read_tables` again until each of ``agents`` has answered or the timeout passes (an agent that
        just (re)started may miss a query while its queryable reaches the others)."""
        deadline = time.monotonic() + self.cfg.timeout_s
        self.read_tables()
        while not agents <= self.tables.keys() and time.monotonic() < deadline:
            time.sleep(SETTLE_S)
            self.read_tables()
        return self.tables

    def newest(self, agents: AbstractSet[int] = frozenset()) -> LinkTable:
        """The newest table the live agents hold, once each of ``agents`` has answered (or the timeout passed)."""
        tables = self.read_all(agents)
        if not tables:
            raise UdonError("the agents are alive but none answered the policy query" + self._why())
        return max(tables.values(), key=lambda t: (t.version, t.digest()))

    def change(
        self, edit: Callable[[LinkTable, set[int]], None], src: int, dst: int | None
    ) -> tuple[LinkTable, set[int]]:
        """Apply ``edit(table, known_agents)`` to the newest table, publish it, wait until the live agents serve
        it; returns the new table and the agents that did not confirm."""
        alive = self.agents()
        base = self.newest()
        new = base.copy()
        edit(new, alive | base.agents() | self.cfg.team_agents)  # partition/heal: every agent known
        new.version = base.version + 1
        payload = self.codec.encode_control("link_table", {"edges": new.edges()}, version=new.version)
        deadline = time.monotonic() + self.cfg.timeout_s
        while True:
            self.bus.publish_ctl(src, dst, payload)  # re-sent until confirmed: agents ignore the replays
            tables = self.read_tables()
            missing = {a for a in self.bus.peers() if a not in tables or new.newer_than(tables[a])}
            if not missing or time.monotonic() > deadline:
                return new, missing
            self.bus.wait(0.2)

    def push_roster(self) -> tuple[Roster, dict[int, int | None]]:
        """Publish the roster of our key folder (udon keys add / revoke wrote it) to the team, again every
        ROSTER_RESEND_S, until every live agent it does not revoke reports its version in its status (needs
        ``statuses``); returns the roster and the agents that did not confirm, with the version each reported."""
        roster = self.codec.keyring.roster
        if roster is None:
            raise UdonError("a team without a key folder (shared mode) has no roster to push: set transport.keys")
        self.agents()
        payload = self.codec.encode_control("roster", roster.to_body(), version=roster.version)
        deadline, resend = time.monotonic() + self.cfg.timeout_s, 0.0
        while True:
            if time.monotonic() >= resend:
                self.bus.publish_roster(payload)  # agents ignore the replays; after a rotation also on the old key
                resend = time.monotonic() + ROSTER_RESEND_S
            self.poll_status()
            versions = {a: self.status.get(a, {}).get("roster_version") for a in self.bus.peers() - roster.revoked}
            missing = {a: v for a, v in versions.items() if v is None or v < roster.version}
            if not missing or time.monotonic() > deadline:
                return roster, missing
            self.bus.wait(0.2)

    def collect_status(self, wait_s: float, *, early: bool = True) -> dict[int, dict[str, Any]]:
        """Read status messages for ``wait_s`` seconds (with ``early``: until every live agent has reported)."""
        deadline = time.monotonic() + wait_s
        while True:
            self.poll_status()
            if early and self.status and self.bus.peers() <= set(self.status):
                return self.status
            left = deadline - time.monotonic()
            if left <= 0:
                return self.status
            self.bus.wait(min(left, 0.2))

    def poll_status(self) -> None:
        for item in self.bus.poll():
            try:
                env = self.codec.decode_control(item.payload, sender=item.sender, kind="status")
            except Rejected as err:
                self._reject(err)
                continue
            self.status[item.sender] = {**env.body, "_received": time.time()}

    def _reject(self, err: Rejected) -> None:
        self.rejected[err.reason_code] = self.rejected.get(err.reason_code, 0) + 1

    def _why(self) -> str:
        refused = dict(self.rejected)
        for reason in ("bad_tag", "truncated"):  # dropped at the bus's gate: another team key, or no seal
            if n := self.bus.gate_rejections().count(reason=reason):
                refused[reason] = refused.get(reason, 0) + n
        if not refused:
            return f" within {self.cfg.timeout_s:g}s; try a longer --timeout"
        reasons = ", ".join(f"{r} x{n}" for r, n in sorted(refused.items()))
        if "bad_tag" in refused or "truncated" in refused:
            hint = (
                ": udon-link's team key or encryption setting differs from the agents' (use the same "
                f"transport.keys / key_file / ${self.cfg.transport.key_env} and transport.encrypt)"
            )
        elif ("bad_signature" in refused or "unknown_signer" in refused) and self.cfg.transport.keys is None:
            hint = (
                ": udon-link's team key differs from the agents' signing keys (shared mode: set the same key, "
                f"transport.key_file or ${self.cfg.transport.key_env}, or use the team's folder: transport.keys)"
            )
        elif "bad_signature" in refused or "unknown_signer" in refused:
            hint = ": the agents' roster does not match udon-link's (use the same key folder: transport.keys)"
        else:
            hint = ""
        return f"; their answers were refused ({reasons}){hint}"


LIVE_FIELDS = ("source", "frames_received", "frames_dropped", "source_lag_s")  # of an agent mapping a live stream


def status_rows(status: dict[int, dict[str, Any]], alive: set[int]) -> dict[str, Any]:
    """Plain rows: agents and directed edges, merging the sender's and the receiver's view of each edge."""
    now = time.time()
    agents = [
        {
            "agent": a,
            "alive": a in alive,
            "round": st.get("round"),
            "frames": st.get("frames"),
            "policy_version": st.get("policy_version"),
            "roster_version": st.get("roster_version"),
            "peers": st.get("peers", []),
            "bytes_in": st.get("bytes_in"),
            "bytes_out": st.get("bytes_out"),
            "age_s": now - st["_received"] if st else None,
            **{k: st[k] for k in LIVE_FIELDS if k in st},
        }
        for a, st in sorted({**{a: {} for a in alive}, **status}.items())
    ]
    edges: dict[tuple[int, int], dict[str, Any]] = {}
    for a, st in status.items():
        for e in st.get("edges_out", []):
            edges.setdefault((a, e["dst"]), {}).update({k: v for k, v in e.items() if k != "dst"})
        for e in st.get("edges_in", []):
            row = edges.setdefault((e["src"], a), {})
            row.update({k: v for k, v in e.items() if k != "src"})
    rows = [{"src": s, "dst": d, **row} for (s, d), row in sorted(edges.items())]
    return {"agents": agents, "edges": rows}
