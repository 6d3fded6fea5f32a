"""The bad messages of benchmarks/bench_fuzz.py (a fuzzer of a live udon-agent), and what the agent does with each.

:class:`Forger` makes them from real valid messages of each channel the agent listens to (map/0/<k>, ack/0/<k>,
ctl/link/<a>/<b>): truncated, bit-flipped, extended, oversized, garbage, re-signed with a wrong
key, or changed and re-signed with the team key (forged sender, schema, team, kind, envelope fields, replays and
older seq of accepted control messages, map payload fields, shapes, dtypes, lattice steps, entry counts, zstd
frames and bombs, NaN / Inf, index order and range, lattice codes, link-table bodies), forged as
docs/wire-format.md says (tests/wire_doc.py). :class:`Shadow` drives the agent's own peer protocol
(udon_mesh.exchange) and Node's codec calls on a copy of the agent's receiving state, so each message carries the
reason the agent must count it under; a message the agent would accept is never handed out.
"""

from __future__ import annotations

import copy
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch
from wire_doc import resign, sign

from procs.fuzz_mutations import AGENT, OPERATOR, Mutations
from transport import keys
from transport.codec import Codec, MapReceiver, MapSender, Rejected
from transport.messages import MapMessage
from transport.operator import decode_table
from udon_mesh.agent.config import TeamConfig
from udon_mesh.exchange import PeerProtocol
from udon_mesh.exchange.bounds import Bounds

SENDERS = {"map": tuple(range(1, 33)), "ack": tuple(range(1, 9)), "ctl": (OPERATOR,)}
PER_BATCH = {"map": 32, "ack": 18, "ctl": 6}  # <= one map per key sender; 32 = ZenohBus map queue
OVERSIZE_EVERY = 250  # every 250th message is 4 MiB + 1..1024 bytes
SENDABLE_NOT = ("accepted", "adopted")  # outcomes that would change the agent's state
STATUS_COUNTS = {"malformed": "malformed_keys", "bad_part": "bad_parts"}  # outcome -> the status field counting it


@dataclass(frozen=True)
class Msg:
    """One bad message and what the shadow says the agent will do with it."""

    channel: str  # map | ack | ctl (counted) or badkey (outside the key layout)
    key: str  # Zenoh key
    peer: int  # who the agent books a rejection under (the key's sender; link tables: OPERATOR)
    payload: bytes
    label: str  # the mutation
    outcome: str  # a REASONS code (status "rejections"), "ignored:<reason>" (status "ignored"), or a field of
    # STATUS_COUNTS: "malformed" (status "malformed_keys") or "bad_part" (status "bad_parts")


def real_maps(team: TeamConfig, key: bytes, initial: MapMessage, rng: np.random.Generator) -> list[bytes]:
    """Agent 1's map as it would send it to agent 0: version 1 (what differs from the initial map), its snapshot,
    and version 2 (what changed since, after agent 0 acked 1). 5% of rows move by N(0, 0.5) per version (beyond
    the default lattice step, so that entries change) and their counters grow."""
    sender = MapSender(Codec(team.codec, key, 1), initial)
    theta, counters = initial.theta.clone(), initial.counters.clone()  # [P, F]
    out = []
    for version in (1, 2):
        rows = torch.from_numpy(rng.random(theta.shape[0]) < 0.05)  # [P]
        theta[rows] += torch.from_numpy(rng.normal(0, 0.5, (int(rows.sum()), theta.shape[1])).astype(np.float32))
        counters[rows] += 40 * version
        sender.advance(MapMessage(1, version, theta.clone(), counters.clone()))
        out.append(sender.encode(AGENT))
        if version == 1:
            out.append(sender.encode_snapshot())
            receiver = MapReceiver(Codec(team.codec, key, AGENT), initial)
            receiver.decode(out[0], sender=1)
            assert sender.on_ack(Codec(team.codec, key, 1).open(receiver.ack_for(1), sender=AGENT))
    return out


# -- what the agent does with a message -----------------------------------------------------------------------------
class Shadow:
    """The agent's receiving state: its peer protocol (maps and acks, as AgentDaemon) and Node's codec (link
    tables). Only accepted messages change it; the fuzzer sends none but its primers."""

    def __init__(self, team: TeamConfig, key: bytes, initial: MapMessage):
        self._initial, self._codec_cfg, self._key = initial, team.codec, key
        self._bounds = Bounds.for_optimiser(team.bounds, team.map.mapper, team.consensus.primal_steps)  # as the daemon
        self.protocol = self._protocol(self._bounds)  # AgentDaemon's member.protocol
        self.node_codec = Codec(team.codec, key, AGENT)  # Node.codec
        self.table = team.links.copy()
        self.members = frozenset(range(team.team.n_agents)) - {AGENT}  # the bus's senders (shared mode)

    def _protocol(self, bounds: Bounds) -> PeerProtocol:
        return PeerProtocol(Codec(self._codec_cfg, self._key, AGENT), self._initial, bounds=bounds)

    def outcome(self, channel: str, peer: int, data: bytes, *, commit: bool = False) -> str:
        """A REASONS code (rejected, counted in status ``rejections``), "ignored:<reason>" (a link table seen before,
        status ``ignored``), "malformed" (a key outside the layout, status ``malformed_keys``), "bad_part" (an empty
        map message: no part carries it, status ``bad_parts``), "accepted" or
        "adopted" (a newer link table); the last two change nothing here unless ``commit``."""
        saved = self.protocol.state_dict(), self.node_codec.state_dict(), copy.deepcopy(self.protocol.bounds)
        out = self._outcome(channel, peer, data)
        if out in SENDABLE_NOT and not commit:
            self.protocol = self._protocol(saved[2])
            self.protocol.load_state_dict(saved[0])
            self.node_codec.load_state_dict(saved[1])
        return out

    def _outcome(self, channel: str, peer: int, data: bytes) -> str:
        if channel == "badkey":
            return "malformed"  # ZenohBus.malformed, status "malformed_keys"
        if channel == "map" and not data:  # a part carries at least one byte (transport/parts.py): Node.bad_parts
            return "bad_part"
        limit = self._codec_cfg.max_message_bytes if channel == "map" else self._codec_cfg.max_control_bytes
        if len(data) > limit:  # ZenohBus's gate, by the length (the fuzzer seals everything with the team key)
            return "oversize"
        if channel in ("map", "ack") and peer not in self.members:
            return "unknown_signer"
        if channel in ("map", "ack"):  # AgentDaemon: the member's protocol
            incoming = self.protocol.receive(peer, "map" if channel == "map" else "control", data, 0.0)
            if incoming.rejection is not None:
                return incoming.rejection.reason_code
            return "accepted"
        try:  # Node._on_table
            table, operator = decode_table(self.node_codec, data, OPERATOR, self.table.default)
        except Rejected as err:
            return err.reason_code
        if operator and table.newer_than(self.table):
            return "adopted"
        same = (table.version, table.digest()) == (self.table.version, self.table.digest())
        return "ignored:replay" if same else "ignored:stale"  # Node.ignored


# -- bad messages ---------------------------------------------------------------------------------------------------
class Forger(Mutations):
    """Bad messages for agent 0, each made from a real valid message of its channel (see the module docstring)."""

    def __init__(self, team: TeamConfig, key: bytes, initial: MapMessage, seed: int):
        self.team, self.key, self.cfg = team.name, key, team.codec
        self.rng = np.random.default_rng(seed)
        self.shape = tuple(initial.theta.shape)  # [P, F]
        self.shadow = Shadow(team, key, initial)
        self._codecs: dict[int, Codec] = {}
        self._maps = real_maps(team, key, initial, self.rng)
        self._as: dict[tuple[int, int], bytes] = {}  # (map index, sender) -> that map re-signed as the sender
        self.primers: dict[tuple[str, int], bytes] = {}  # (channel, peer) -> accepted control message
        self.made = 0  # bad messages made
        self._peer = 1  # the key's sender of the message being made
        self.probes = 0  # probes made
        self.filtered: Counter[str] = Counter()  # "channel:label->outcome" made but not sent
        generic = (
            "truncate_short",
            "truncate",
            "bitflip",
            "extend",
            "wrong_key",
            "garbage",
            "forged_sender",
            "schema",
            "team",
            "kind",
            "envelope",
            "junk",
            "wrong_kind",
        )
        body = {
            "map": (
                "body_keys",
                "body_types",
                "shape",
                "initial",
                "dtype",
                "lattice_step",
                "rows_bomb",
                "rows_over",
                "zstd_truncate",
                "zstd_flip",
                "zstd_bomb",
                "zstd_length",
                "non_finite",
                "index_range",
                "index_order",
                "lattice_code",
            ),
            "ack": ("control_body", "replay", "stale"),
            "ctl": ("table_body", "table_edge", "table_signer"),
        }
        self.labels = {ch: generic + extra for ch, extra in body.items()}

    def _resign(self, data: bytes, mutate, key: bytes, signer: int | None = None) -> bytes:
        return resign(data, mutate, key, signer, self.team)  # signed by a key of this team (shared mode)

    def _sign(self, packed: bytes, key: bytes, signer: int) -> bytes:
        return sign(packed, key, signer, self.team)

    def codec(self, agent: int) -> Codec:
        if agent not in self._codecs:
            self._codecs[agent] = Codec(self.cfg, self.key, agent)
        return self._codecs[agent]

    def pick(self, seq):
        return seq[int(self.rng.integers(len(seq)))]

    def key_of(self, channel: str, peer: int) -> str:
        if channel == "map":
            return keys.map_msg(self.team, AGENT, peer)
        if channel == "ack":
            return keys.ack(self.team, AGENT, peer)
        return keys.ctl_link(self.team, int(self.rng.integers(0, 3)), self.pick((None, 0, 1, 2)))

    # valid messages of each channel, from ``peer``
    def valid(self, channel: str, peer: int) -> bytes:
        if channel == "map":
            i = int(self.rng.integers(len(self._maps)))
            if (i, peer) not in self._as:
                self._as[(i, peer)] = self._resign(self._maps[i], lambda e: e.update(sender=peer), self.key)
            return self._as[(i, peer)]
        if channel == "ack":
            return self.codec(peer).encode_control("ack", self.held(), version=3, to=AGENT)
        edge = {"src": 1, "dst": AGENT, "success": 0.5, "rate_bytes_per_s": 1e6, "latency_s": 0.01, "up": True}
        version = int(self.rng.integers(1, 99))  # newer than the agent's table: never sent as it is
        return self.codec(OPERATOR).encode_control("link_table", {"edges": [edge]}, version=version)

    def held(self) -> dict:
        """An ack body for the agent's map (its sender's epoch is new to it: the ack only resets a shadow)."""
        return {
            "target": AGENT,
            "epoch": int(self.rng.integers(0, 2**62)),
            "life": int(self.rng.integers(1, 2**62)),
            "version": 3,
            "held": [1, 2, 3],
        }

    def make_primers(self) -> list[Msg]:
        """One accepted control message per control channel and sender, so that their replays exist. A link
        table of version 0 without edges is the agent's own table again: ignored (a replay), not adopted."""
        out = []
        for channel, kind in (("ack", "ack"), ("ctl", "link_table")):
            for peer in SENDERS[channel]:
                if channel == "ctl":
                    data = self.codec(OPERATOR).encode_control("link_table", {"edges": []}, version=0)
                else:
                    data = self.codec(peer).encode_control(kind, self.held(), version=3, to=AGENT)
                outcome = self.shadow.outcome(channel, peer, data, commit=True)
                assert outcome == ("accepted" if channel == "ack" else "ignored:replay"), (channel, outcome)
                self.primers[(channel, peer)] = data
                out.append(Msg(channel, self.key_of(channel, peer), peer, data, "primer", outcome))
        return out

    # one bad message
    def make(self, channel: str, peer: int) -> Msg:
        self.made += 1
        for _ in range(100):
            label = "oversize" if self.made % OVERSIZE_EVERY == 0 else self.pick(self.labels[channel])
            if label in ("replay", "stale") and (channel, peer) not in self.primers:
                continue
            self._peer = peer  # the signer of what _body re-signs
            data = getattr(self, f"_m_{label}")(self.valid(channel, peer), channel, peer)
            outcome = self.shadow.outcome(channel, peer, data)
            if outcome not in SENDABLE_NOT:
                return Msg(channel, self.key_of(channel, peer), peer, data, label, outcome)
            self.filtered[f"{channel}:{label}->{outcome}"] += 1
        raise RuntimeError(f"no bad {channel} message after 100 tries: {self.filtered}")

    def probe(self) -> Msg:
        """A message the agent rejects without booking it under ``rejections``: an old link table (``ignored``) or a
        key outside the layout (``malformed_keys``)."""
        what = ("ctl_replay", "badkey", "ctl_stale")[self.probes % 3]  # in turn: each kind shows in a short run
        self.probes += 1
        if what in ("ctl_replay", "ctl_stale"):
            primer = self.primers[("ctl", OPERATOR)]
            data = (
                primer
                if what == "ctl_replay"
                else self._resign(primer, lambda e: e.update(seq=e["seq"] - int(self.rng.integers(1, 10**6))), self.key)
            )
            return Msg(
                "ctl", self.key_of("ctl", OPERATOR), OPERATOR, data, what, self.shadow.outcome("ctl", OPERATOR, data)
            )
        data = self.valid("map", 1)[: int(self.rng.integers(1, 200))]
        bad_id, kind = self.pick(("x", "01", "-1", str(OPERATOR), str(10**9))), self.pick(("map", "ack"))  # ids
        return Msg("badkey", f"udon/{self.team}/{kind}/{AGENT}/{bad_id}", -1, data, what, "malformed")  # keys refuses

    def batches(self, total: int, probe_every: int) -> Iterator[list[Msg]]:
        """Batches of bad messages, ``total`` in all: PER_BATCH per channel (one map per key sender) in a random
        order, made in the order they are sent (a link table that only LinkTable refuses still moves the seq
        the agent's Node holds, so their order matters)."""
        made, b = 0, 0
        slots = [(ch, SENDERS[ch][i % len(SENDERS[ch])]) for ch, n in PER_BATCH.items() for i in range(n)]
        while made < total:
            batch = [self.make(*slots[i]) for i in self.rng.permutation(len(slots))[: total - made]]
            if probe_every and b % probe_every == probe_every - 1 and len(batch) < total - made:
                batch.append(self.probe())
            made, b = made + len(batch), b + 1
            yield batch
