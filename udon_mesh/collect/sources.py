"""Where the collector gets the team's maps: live snapshots over Zenoh, or agent checkpoints on disk.

Both sources hand out :class:`AgentMap` objects (one agent's Theta_i and counters u_i, plus its progress). The
live source is a read-only observer: its Zenoh session declares no liveliness token, publishes nothing, and its
snapshot queries carry no request payload, so an agent never learns about it (killing or restarting the
collector cannot change what the agents do). It also gathers the agents' status messages into a
:class:`StatusBook` (per-edge counters, loss history), which can be appended to a JSON-lines file so that a
restarted collector keeps the history of the one before it.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from transport.bus import ZenohBus
from transport.codec import Codec, CodecConfig, MapReceiver, Rejected, TeamSeal
from transport.config import TransportConfig
from transport.keys import OPERATOR_ID
from transport.link import LinkPolicy
from transport.messages import MapMessage
from udon_mesh.agent.checkpoint import CheckpointMap, read_checkpoint_map
from udon_mesh.errors import CheckpointError, UdonError
from udon_mesh.exchange.carried import status_link_notes

LOSS_KEYS = ("reconstruction", "dual", "l2")  # the loss components the report plots (plots.LOSS_PANELS)
SETTLE_S = 0.5  # after an agent appears, wait until no new one appeared for this long (gossip fills in)
CHECKPOINT_GLOB = "agent_*.ckpt"


class NoAgentsError(UdonError):
    """No agent of the team answered (live), or no checkpoint was found (disk)."""


@dataclass(frozen=True)
class AgentMap:
    """One agent's map as the collector received it."""

    agent_id: int
    version: int  # map version (live: the snapshot's version; checkpoint: the round it was written at)
    round: int | None  # consensus rounds completed (None: unknown, e.g. no status message seen yet)
    frames: int | None  # frames of the agent's share mapped so far (None: unknown)
    theta: torch.Tensor  # float32 [P, F] cpu, the hash-grid table Theta_i
    counters: torch.Tensor  # int32 [P, F] cpu, the uncertainty counters u_i (Eq. 4)
    source: str  # "live" or the checkpoint file
    time: float  # time.time() when it was fetched (live) or written (checkpoint)


# -- checkpoints on disk ---------------------------------------------------------------------------------------
class CheckpointSource:
    """The ``agent_<id>.ckpt`` files of one folder (``[checkpoint] dir`` of agents.toml, or --from-checkpoints)."""

    def __init__(self, folder: str | Path, team: str | None = None):
        self.folder = Path(folder)
        self.team = team  # when set, checkpoints of other teams are skipped (with a note)
        self.notes: list[str] = []  # what was skipped and why, for the report
        self.headers: dict[int, CheckpointMap] = {}  # agent -> the header last read (method, dataset, config)

    def fetch(self) -> list[AgentMap]:
        """Every readable checkpoint of the folder, by agent id; :class:`NoAgentsError` when there is none."""
        if not self.folder.is_dir():
            raise NoAgentsError(
                f"checkpoint folder {self.folder} does not exist; pass --from-checkpoints DIR with "
                "the agents' checkpoint_dir (default runs/<team>/checkpoints)"
            )
        self.notes = []
        maps = []
        for path in sorted(self.folder.glob(CHECKPOINT_GLOB)):
            try:
                ck = read_checkpoint_map(path)
            except FileNotFoundError:  # replaced between the listing and the read: the next refresh sees it
                continue
            except CheckpointError as err:
                self.notes.append(f"skipped {path.name}: {err}")
                continue
            if self.team is not None and ck.team != self.team:
                self.notes.append(f"skipped {path.name}: written by team {ck.team!r}, not {self.team!r}")
                continue
            self.headers[ck.agent_id] = ck
            maps.append(
                AgentMap(
                    ck.agent_id, ck.round, ck.round, ck.frames_mapped, ck.theta, ck.counters, str(path), ck.written_at
                )
            )
        if not maps:
            why = f" ({'; '.join(self.notes)})" if self.notes else ""
            raise NoAgentsError(
                f"no agent checkpoint ({CHECKPOINT_GLOB}) in {self.folder}{why}; agents write them "
                "every [checkpoint] interval, or collect live instead (drop --from-checkpoints)"
            )
        return sorted(maps, key=lambda m: m.agent_id)


# -- status messages -------------------------------------------------------------------------------------------
@dataclass
class StatusEntry:
    """The newest status message of one agent."""

    body: dict[str, Any]  # the codec "status" body (Node.status_body: round, frames, losses, edges_out, ...)
    received: float  # time.time() when the collector decoded it


@dataclass
class StatusBook:
    """Status messages of the team: the newest per agent, and each agent's loss history (one entry per round).

    ``history_file``: JSON lines ``{"team", "agent", "time", "round", "frames", "losses"}`` appended as statuses
    arrive; the lines of ``team`` are read back on start, so a collector restarted on the same folder keeps the
    earlier curves (and a folder reused by another team does not mix them in).
    """

    history_file: Path | None = None
    team: str | None = None
    latest: dict[int, StatusEntry] = field(default_factory=dict)
    history: dict[int, dict[int, dict[str, float]]] = field(default_factory=dict)  # agent -> round -> losses

    def __post_init__(self) -> None:
        if self.history_file is not None and self.history_file.is_file():
            for line in self.history_file.read_text().splitlines():
                try:
                    row = json.loads(line)
                    if row.get("team") == self.team:
                        self._remember(int(row["agent"]), int(row["round"]), row.get("losses") or {})
                except (ValueError, KeyError, TypeError, AttributeError):
                    continue  # a torn last line of a killed collector

    def add(self, agent: int, body: dict[str, Any], received: float | None = None) -> None:
        """Record a decoded status body of ``agent``."""
        received = time.time() if received is None else received
        self.latest[agent] = StatusEntry(body, received)
        losses = {k: float(v) for k, v in (body.get("losses") or {}).items() if k in LOSS_KEYS}
        if self._remember(agent, int(body["round"]), losses) and self.history_file is not None:
            self.history_file.parent.mkdir(parents=True, exist_ok=True)
            row = {
                "team": self.team,
                "agent": agent,
                "time": round(received, 3),
                "round": int(body["round"]),
                "frames": int(body.get("frames", 0)),
                "losses": losses,
            }
            with open(self.history_file, "a") as f:
                f.write(json.dumps(row) + "\n")

    def _remember(self, agent: int, round_no: int, losses: dict[str, float]) -> bool:
        rounds = self.history.setdefault(agent, {})
        if round_no in rounds or not losses:
            return False
        rounds[round_no] = losses
        return True

    def common_value(self, name: str) -> Any:
        """The value of status field ``name`` that most agents report (e.g. "dataset"); None when none does."""
        values = [e.body[name] for e in self.latest.values() if name in e.body]
        return max(values, key=values.count) if values else None

    def progress(self) -> dict[int, tuple[int, int]]:
        """Agent -> (round, frames) of its newest status."""
        return {a: (int(e.body["round"]), int(e.body.get("frames", 0))) for a, e in sorted(self.latest.items())}

    def losses(self) -> dict[str, dict[str, list[float]]] | None:
        """Loss curves for ``plots.plot_losses``: ``{"agent <i>": {component: values by round}}``; None if empty."""
        series = {}
        for agent, rounds in sorted(self.history.items()):
            ordered = [rounds[r] for r in sorted(rounds)]
            comps = {k: [row[k] for row in ordered if k in row] for k in LOSS_KEYS}
            comps = {k: v for k, v in comps.items() if v}
            if comps:
                series[f"agent {agent}"] = comps
        return series or None

    def edges(self, now: float | None = None) -> list[dict[str, Any]]:
        """Per directed edge src -> dst, as ``tables.edges_markdown`` wants them.

        offered, dropped and bytes come from the sender's status (what its shaped link did; bytes = delivered
        bytes); delivered, rejected and the last contact from the receiver's status when it has one (what really
        arrived and what its codec refused; "N (quarantined)" while the receiver holds the sender in quarantine,
        docs/security.md), else from the sender's.
        """
        now = time.time() if now is None else now
        inbound: dict[tuple[int, int], tuple[dict, float]] = {}
        quarantined = set()  # (src, dst): dst holds src in quarantine
        for dst, entry in self.latest.items():
            for e in entry.body.get("edges_in", []):
                inbound[(int(e["src"]), dst)] = (e, now - entry.received)
            quarantined |= {(p, dst) for p in entry.body.get("quarantined", []) if isinstance(p, int)}
        rows = []
        for src, entry in sorted(self.latest.items()):
            for out in sorted(entry.body.get("edges_out", []), key=lambda e: e["dst"]):
                dst = int(out["dst"])
                got, age = inbound.get((src, dst), (None, 0.0))
                last = None
                if got is not None and got.get("last_contact_age_s") is not None and got.get("received", 0) > 0:
                    last = float(got["last_contact_age_s"]) + age
                elif got is None and out.get("last_sent_age_s") is not None:
                    last = float(out["last_sent_age_s"]) + (now - entry.received)
                rows.append(
                    {
                        "src": src,
                        "dst": dst,
                        "policy": _policy_text(out.get("policy")),
                        "offered": out.get("offered"),
                        "delivered": got["received"] if got is not None else out.get("delivered"),
                        "dropped": out.get("dropped"),
                        "replaced": _replaced(out),
                        "rejected": (
                            got.get("rejected")
                            if (src, dst) not in quarantined
                            else f"{got.get('rejected')} (quarantined)"
                        )
                        if got is not None
                        else None,
                        "bytes": out.get("bytes_delivered"),
                        "last_contact_s": last,
                    }
                )
        return rows

    def link_notes(self) -> list[str]:
        """A note per edge whose link did not carry its maps (udon_mesh/exchange/carried.py), from the senders'
        newest statuses: for reports and ``udon-link status``."""
        return status_link_notes({agent: e.body for agent, e in self.latest.items()})


def _replaced(out: Mapping[str, Any]) -> int | None:
    """Maps of an outgoing edge replaced by a newer one before its link took them: in the link model's bucket and
    in the send slot (None when the status has neither count)."""
    counts = [out[k] for k in ("replaced", "maps_superseded") if isinstance(out.get(k), int)]
    return sum(counts) if counts else None


def _policy_text(policy: dict | None) -> str:
    if not policy:
        return "—"
    try:
        return LinkPolicy(**policy).describe()
    except (TypeError, ValueError):
        return "?"


# -- live snapshots over Zenoh ---------------------------------------------------------------------------------
class LiveSource:
    """A read-only observer of a running team: liveliness, status messages, snapshot queries.

    ``initial``: the team's common initial map (version 0, built from the team seed); snapshots are deltas
    against it. It may be set later (before :meth:`fetch`), e.g. once the status messages named the dataset.
    Use in a ``with`` block (the Zenoh session is closed on exit).
    """

    def __init__(
        self,
        transport: TransportConfig,
        codec_cfg: CodecConfig,
        key: bytes,
        initial: MapMessage | None = None,
        book: StatusBook | None = None,
    ):
        self.transport = transport
        keyring = transport.keyring(OPERATOR_ID, sign=False) if transport.keys else None  # None: shared mode
        self.codec = Codec(codec_cfg, key, OPERATOR_ID, keyring=keyring)  # signs nothing; decodes statuses, snapshots
        self.initial = initial
        self.book = book if book is not None else StatusBook()
        self.bus = ZenohBus(transport, None, receive=("status",), seal=TeamSeal(key, encrypt=transport.encrypt))
        self.rejected: dict[str, int] = {}  # reason code -> messages our codec refused
        self.notes: list[str] = []  # per fetch: agents that did not answer, refused snapshots
        self._receivers: dict[int, MapReceiver] = {}
        self._last: dict[int, AgentMap] = {}

    def __enter__(self) -> LiveSource:
        self.bus.open()
        return self

    def __exit__(self, *exc) -> None:
        self.bus.close()

    def agents(self) -> set[int]:
        """Agents whose liveliness token is visible now."""
        return self.bus.peers()

    def wait_for_agents(self, timeout: float, expected: set[int] | None = None) -> set[int]:
        """Wait for ``expected`` agents (None: at least one, then until no new one appears for SETTLE_S).

        Raises :class:`NoAgentsError` (with the --connect hint) when none appears within ``timeout``; returns the
        agents seen, which may lack some of ``expected`` when the timeout passes first.
        """
        deadline = time.monotonic() + timeout
        while not self.agents() or (expected is not None and not expected <= self.agents()):
            left = deadline - time.monotonic()
            if left <= 0:
                break
            self.pump(min(left, 0.5))
        if not self.agents():
            t = self.transport
            raise NoAgentsError(
                f"no agent of team {t.team!r} found within {timeout:g} s (connect={list(t.connect)}); pass "
                "--connect tcp/<host>:<port> with the listen endpoint of any running agent (or list the agents' "
                "endpoints in agents.toml), check the team name and key, or raise --timeout"
            )
        if expected is None:
            seen = self.agents()
            while time.monotonic() < deadline:
                self.pump(SETTLE_S)
                if self.agents() == seen:
                    break
                seen = self.agents()
        return self.agents()

    def wait_for_status(self, timeout: float, agents: set[int] | None = None) -> set[int]:
        """Wait until every agent of ``agents`` (None: the live ones) sent a status message since this source
        opened, or ``timeout`` passes; returns the agents heard from."""
        deadline = time.monotonic() + timeout
        while True:
            want = self.agents() if agents is None else agents
            heard = set(self.book.latest)
            left = deadline - time.monotonic()
            if want <= heard or left <= 0:
                return heard & want
            self.pump(min(left, 0.5))

    def pump(self, timeout: float) -> int:
        """Wait up to ``timeout`` for traffic, then decode every queued status message; returns how many."""
        self.bus.wait(timeout)
        n = 0
        for item in self.bus.poll():
            if item.kind != "status":
                continue
            try:
                env = self.codec.decode_control(item.payload, sender=item.sender, kind="status")
            except Rejected as err:
                if err.reason_code not in ("replay", "stale"):
                    self.rejected[err.reason_code] = self.rejected.get(err.reason_code, 0) + 1
                continue
            self.book.add(item.sender, env.body)
            n += 1
        return n

    def fetch(self, timeout: float, agents: set[int] | None = None) -> list[AgentMap]:
        """The snapshot of every live agent (or of ``agents``), each query waiting up to ``timeout`` seconds.

        Agents that do not answer (still starting, or gone) are left out and named in :attr:`notes`. An agent
        whose map has not changed since the last fetch costs no decoding (its snapshot is a replay).
        """
        if self.initial is None:
            raise ValueError("LiveSource.initial (the team's initial map) must be set before fetch()")
        self.notes = []
        self.pump(0.0)
        maps = []
        for agent in sorted(self.agents() if agents is None else agents):
            data = self.bus.get_snapshot(agent, timeout)
            if data is None:
                self.notes.append(f"agent {agent} did not answer the snapshot query within {timeout:g} s")
                continue
            try:
                maps.append(self._decode(agent, data))
            except Rejected as err:
                if err.reason_code == "wrong_initial":
                    raise UdonError(
                        f"agent {agent}'s map starts from another initial map than the one built from this config; "
                        "collect with the agents.toml the agents run with (same [team] seed, [map.grid] and "
                        "dataset)"
                    ) from None
                self.notes.append(f"agent {agent}'s snapshot was refused ({err})")
        return maps

    def _decode(self, agent: int, data: bytes) -> AgentMap:
        for attempt in range(2):
            receiver = self._receivers.get(agent)
            if receiver is None:
                receiver = self._receivers[agent] = MapReceiver(self.codec, self.initial)
            try:
                msg = receiver.decode(data, sender=agent)
            except Rejected as err:
                if err.reason_code == "replay" and agent in self._last:
                    return self._last[agent]  # nothing new since the last fetch
                if err.reason_code not in ("replay", "stale") or attempt:
                    raise
                del self._receivers[agent]  # the agent restarted with lower versions: start over
                continue
            entry = self.book.latest.get(agent)
            rnd = None if entry is None else int(entry.body["round"])
            frames = None if entry is None else int(entry.body.get("frames", 0))
            out = AgentMap(agent, msg.version, rnd, frames, msg.theta, msg.counters, "live", time.time())
            self._last[agent] = out
            return out
        raise Rejected("stale", f"agent {agent}'s snapshot could not be applied")
