"""The sending end of map messages: :class:`MapSender` (one per local agent, shared by all its peers).

It codes its newest map once per version and keeps, per peer, the shadow of what that peer holds (the initial
map, then every message the peer's acks list, applied in version order) and the messages still unacknowledged.
What a peer is owed is where the map's codes differ from its shadow; a message carries whole rows, and the caller
picks which rows holding owed entries go into the next one (a byte budget); whatever it leaves out stays owed
(error feedback). Peers owed the same rows of a version get the same payload, made once, each in an envelope of its
own. docs/wire-format.md.
"""

from __future__ import annotations

import secrets
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from transport.codec.config import PENDING_ENTRY_BYTES
from transport.codec.envelope import MAX_AGENT_ID, MAX_HELD, MAX_VERSION, Codec, Envelope
from transport.codec.errors import Rejected
from transport.codec.maps import (
    PAYLOAD_KEYS,
    MapEnd,
    entries_kernel,
    flat,
    gather_rows,
    pack,
    read_only,
    rows_of,
)
from transport.messages import MapMessage


@dataclass(frozen=True)
class Owed:
    """What one peer lacks of our map: the entries (sorted int64 [K]), the values its copy holds there (float32
    [K], as receivers rebuild them) and how far they are from ours (float32 [K], |theta - held|); None when not
    asked for."""

    idx: np.ndarray
    distance: np.ndarray | None
    held: np.ndarray | None = None


@dataclass(frozen=True)
class OwedState:
    """What decides which entries one peer is owed, for a caller that ranks them in one pass of its own (all
    [P * F], read-only): our value and counter codes now and the peer's shadow of them, the entries still unsure,
    the initial map, the lattice step (None unless values are "lat") and the counter step (counters are codes x
    it; 1 without a counter lattice)."""

    values: np.ndarray  # uint32
    counts: np.ndarray  # int32
    shadow_values: np.ndarray  # uint32
    shadow_counts: np.ndarray  # int32
    unsure: np.ndarray  # bool
    theta0: np.ndarray  # float32
    step: float | None
    counter_step: int


@dataclass(frozen=True)
class _Payload:
    """The last map payload made: its version, rows (int64 [R]), their entries (idx uint32, value codes, counter
    codes [R * F]) and payload fields; a peer sent the same rows of the same version gets the same bytes."""

    version: int
    rows: np.ndarray
    entry: tuple[np.ndarray, np.ndarray, np.ndarray]
    fields: dict


@dataclass
class _Shadow:
    """What one peer holds of our map as far as its acks say, and our messages to it it has not acked yet."""

    life: int  # the peer's receiver life the shadow counts from (0: none heard yet)
    values: np.ndarray  # uint32 [P * F] value codes
    counts: np.ndarray  # int32 [P * F] counter codes
    # version -> (idx uint32, value codes, counter codes) [K] each: PENDING_ENTRY_BYTES per entry
    pending: OrderedDict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]
    # bool [P * F]: entries of messages whose fate we no longer track: the peer may have applied one without our
    # knowing (forgotten while unacknowledged, or its copy reaches a new life of the peer), so they stay owed until
    # an acknowledged message carries them
    unsure: np.ndarray
    settled: np.ndarray  # bool [P * F]: entries of messages that left ``pending`` (acknowledged or forgotten)
    pending_bytes: int = 0
    acked: int = 0  # newest version its acks say it holds
    ack_seq: int = -1  # sequence number of the newest ack taken
    held: np.ndarray | None = None  # int32 [P * F]: ``counts`` decoded (held_counters); None until asked, or changed
    changes: int = 0  # acks that changed the shadow (shadow_changes; each drops ``held``)


class MapSender(MapEnd):
    """Encodes one local agent's map for each of its peers.

    ``initial``: the common version-0 map (every agent builds the same one from the team seed); ``backend``:
    maps.BACKENDS. Not thread-safe: use it from the agent's thread."""

    def __init__(self, codec: Codec, initial: MapMessage, backend: str = "auto"):
        super().__init__(codec, initial, backend)
        self.epoch = secrets.randbits(63)  # names this sender's versions; a restarted sender gets a new one
        self._version = 0
        # the current version's value codes uint32 [P * F], counter codes int32 [P * F], and its theta float32
        # [P * F] as receivers rebuild it
        self._values, self._counts, self._theta = self._coding.code(self._t0, self._c0, backend)
        self._peers: dict[int, _Shadow] = {}
        self._made: _Payload | None = None
        self.last_entries = 0  # entries in the last message encoded

    @property
    def version(self) -> int:
        """The newest version coded so far (0: none)."""
        return self._version

    # -- the current version ---------------------------------------------------------------------------------
    def advance(self, msg: MapMessage) -> None:
        """Make ``msg`` the current version (coded once; a version already current is a no-op). Versions must
        increase; ValueError for NaN/Inf or a value the coding cannot hold (nothing changes then)."""
        if msg.sender != self._codec.agent_id:
            raise ValueError(f"message of agent {msg.sender} given to agent {self._codec.agent_id}'s MapSender")
        if msg.version == self._version and msg.version > 0:
            return
        if msg.version <= self._version:
            raise ValueError(f"map version {msg.version} after version {self._version}: versions must increase")
        t, c = flat(msg, f"map version {msg.version}", self._shape)
        try:
            self._values, self._counts, self._theta = self._coding.code(t, c, self._backend)
        except ValueError as err:
            raise ValueError(f"map version {msg.version}: {err}") from None
        self._version = msg.version

    @property
    def theta(self) -> np.ndarray:
        """float32 [P * F]: the current version as receivers rebuild it (read-only view)."""
        return read_only(self._theta)

    # -- per peer ---------------------------------------------------------------------------------------------
    def owed(self, peer: int, *, distance: bool = True) -> Owed:
        """The entries ``peer`` lacks of the current version, and (``distance``) the values its copy holds there
        and how far they are from ours."""
        s = self._shadow(peer)
        kernel = entries_kernel(self._backend)
        if kernel is not None and (self._coding.coding == "lat" or not distance):
            idx = np.empty(self.size, np.int64)
            dist, held = (np.empty(self.size if distance else 0, np.float32) for _ in range(2))
            step = float(self._coding.step or 0.0)
            args = (self._values, self._counts, s.values, s.counts, s.unsure, distance, self._theta, self._t0, step)
            k = kernel.owed(*args, idx, dist, held)
            return Owed(idx[:k], dist[:k], held[:k]) if distance else Owed(idx[:k], None)
        owed = self._values != s.values
        owed |= self._counts != s.counts
        owed |= s.unsure
        idx = np.flatnonzero(owed)
        if not distance:
            return Owed(idx, None)
        if 4 * idx.size > self.size:  # most of the map: whole-map passes beat gathering three arrays
            held = self._coding.values(s.values)[idx]
        else:
            held = self._coding.values(s.values[idx], idx)
        return Owed(idx, np.abs(self._theta[idx] - held), held)

    def owed_rows(self, peer: int) -> tuple[np.ndarray, int]:
        """The rows holding an entry ``peer`` is owed (sorted int64 [R]) and how many entries it is owed: what an
        unlimited message to it carries (one pass, without the entries' list)."""
        s = self._shadow(peer)
        kernel = entries_kernel(self._backend)
        if kernel is None:
            idx = self.owed(peer, distance=False).idx
            return rows_of(idx, self.features, backend=self._backend)[0], int(idx.size)
        rows = np.empty(self.size // self.features, np.int64)
        r, k = kernel.owed_rows(self._values, self._counts, s.values, s.counts, s.unsure, self.features, rows)
        return rows[:r], int(k)

    def owed_state(self, peer: int) -> OwedState:
        """The arrays ``owed(peer)`` compares, as read-only views (for a budget's one-pass ranking)."""
        s = self._shadow(peer)
        step = float(self._coding.step) if self._coding.coding == "lat" else None
        arrays = (self._values, self._counts, s.values, s.counts, s.unsure, self._t0)
        return OwedState(*(read_only(a) for a in arrays), step, self._coding.cstep)

    def held_counters(self, peer: int) -> np.ndarray:
        """int32 [P * F]: our counters as ``peer`` holds them, as far as its acks say (read-only; decoded once per
        ack, not per message)."""
        s = self._shadow(peer)
        if s.held is None:
            s.held = read_only(self._coding.counts(s.counts))
        return s.held

    def encode(self, peer: int, rows: np.ndarray | None = None) -> bytes:
        """Kind "map": every entry of the current version's ``rows`` (sorted int64; None: every row holding an
        owed entry) for ``peer``. They stay owed until the peer's ack lists this version. Send only the last
        message encoded for a peer at a version (a budget's tries re-encode it): the peer's ack of the version is
        taken to mean that one."""
        if self._version == 0:
            raise ValueError("no map version >= 1 was given yet (advance); there is nothing to send")
        n_rows, f = self._shape
        rows = self.owed_rows(peer)[0] if rows is None else np.asarray(rows, np.int64)
        if rows.ndim != 1 or (rows.size and (rows[0] < 0 or rows[-1] >= n_rows)):  # sorted: the caller's part
            raise ValueError(f"rows must be sorted, unique and in [0, {n_rows}): the rows of the map to send")
        s = self._shadow(peer)
        made = self._made
        if made is None or made.version != self._version or not np.array_equal(made.rows, rows):
            entry = gather_rows(rows, f, self._values, self._counts, self._backend)  # idx < 2**32 (``flat``)
            made = self._made = _Payload(self._version, rows.copy(), entry, self._payload(rows, entry[1], entry[2]))
        idx = made.entry[0]
        self.last_entries = int(idx.size)
        replaced = s.pending[self._version][0].size if self._version in s.pending else 0
        s.pending_bytes += PENDING_ENTRY_BYTES * (idx.size - replaced)
        s.pending[self._version] = made.entry  # shared with the other peers sent the same rows (read only)
        self._trim(s)
        return self._seal("map", made.fields, to=peer)

    def encode_snapshot(self, msg: MapMessage | None = None) -> bytes:
        """Kind "snapshot": every row of ``msg`` (default: the current version) that differs from the initial
        map; any receiver applies it to a fresh replica (udon-collect's queries)."""
        if msg is not None:
            self.advance(msg)
        if self._version == 0:
            raise ValueError("no map version >= 1 was encoded yet; there is nothing to snapshot")
        values, counts = self._initial_codes()
        differs = np.flatnonzero((self._values != values) | (self._counts != counts))
        rows = rows_of(differs, self.features, backend=self._backend)[0]
        _, vcodes, ccodes = gather_rows(rows, self.features, self._values, self._counts, self._backend)
        return self._seal("snapshot", self._payload(rows, vcodes, ccodes), to=None)

    def empty_message_bytes(self) -> int:
        """Length of a map message with no entries at the largest version: no budget can be smaller."""
        saved = self._version
        self._version = MAX_VERSION
        try:
            return len(
                self._seal(
                    "map",
                    self._payload(np.empty(0, np.int64), np.empty(0, np.uint32), np.empty(0, np.int32)),
                    to=MAX_AGENT_ID - 1,
                )
            )
        finally:
            self._version = saved

    def on_ack(self, env: Envelope) -> bool:
        """Learn what ``env.sender`` holds from an "ack" envelope; False if it is not about us or not newer.
        :class:`Rejected` (``implausible``) for an ack of our epoch naming a version we never coded."""
        if env.kind != "ack" or env.body["target"] != self._codec.agent_id:
            return False
        if env.body["epoch"] == self.epoch and max([env.body["version"], *env.body["held"]]) > self._version:
            raise Rejected(
                "implausible",
                f"an ack of version {env.body['version']} (held {env.body['held'][-3:]}); "
                f"our newest is {self._version}",
            )
        s = self._shadow(env.sender)
        if env.seq <= s.ack_seq:
            return False
        s.ack_seq = env.seq
        body = env.body
        if s.life == 0 and body["epoch"] == self.epoch:  # its first ack: the shadow (version 0 plus nothing acked,
            s.life = body["life"]  # forgotten entries unsure) is what its copy of this epoch started from
        if body["epoch"] != self.epoch or body["life"] != s.life:
            # it holds another life of ours (it will start afresh with our next message), or it restarted: its
            # copy is the initial map plus whichever of our pending messages its acks list from now on, plus maybe
            # a late copy of one that left ``pending`` (so those entries are owed until an acked message has them)
            s.life = body["life"]
            s.changes, s.held = s.changes + 1, None
            s.values, s.counts = self._initial_codes()
            s.unsure |= s.settled
            s.acked = 0
            if body["epoch"] != self.epoch:
                return True
        held = set(body["held"])
        taken = [v for v in s.pending if v <= body["version"]]
        if taken:  # its counter codes may change below
            s.changes, s.held = s.changes + 1, None
        kernel = entries_kernel(self._backend)
        for v in taken:  # ascending: the order the peer applied them
            idx, values, counts = s.pending.pop(v)
            s.pending_bytes -= PENDING_ENTRY_BYTES * idx.size
            if kernel is not None:
                kernel.settle(idx, values, counts, v in held, s.values, s.counts, s.unsure, s.settled)
                continue
            idx = idx.astype(np.intp)  # uint32 in ``pending``: numpy would convert it for every write below
            s.settled[idx] = True
            if v in held:
                s.values[idx], s.counts[idx] = values, counts
                s.unsure[idx] = False
        s.acked = max(s.acked, body["version"])
        return True

    def shadow_changes(self, peer: int) -> int:
        """How many of ``peer``'s acks changed what we take it to hold (a caller's key for work on the shadow)."""
        s = self._peers.get(peer)
        return s.changes if s else 0

    def acked_version(self, peer: int) -> int:
        """The newest of our versions ``peer``'s acks say it holds (0: none)."""
        s = self._peers.get(peer)
        return s.acked if s else 0

    # -- internals --------------------------------------------------------------------------------------------
    def _shadow(self, peer: int) -> _Shadow:
        s = self._peers.get(peer)
        if s is None:
            s = self._peers[peer] = self._fresh_shadow(0)
        return s

    def _fresh_shadow(self, life: int) -> _Shadow:
        none = np.zeros(self.size, bool)
        return _Shadow(life, *self._initial_codes(), OrderedDict(), none, none.copy())

    def _initial_codes(self) -> tuple[np.ndarray, np.ndarray]:
        """New arrays of version 0's value codes (uint32 [P * F]) and counter codes (int32 [P * F]): coded again
        when needed (a new shadow, a snapshot) rather than kept, two maps less per agent."""
        return self._coding.value_codes(self._t0), self._coding.counter_codes(self._c0)

    def _trim(self, s: _Shadow) -> None:
        """Forget the oldest unacked messages beyond the window; their entries stay owed (re-sent) until an acked
        message carries them, since the peer may have applied a forgotten one."""
        cfg = self._codec.cfg
        cap = cfg.pending_cap(self.size)
        kernel = entries_kernel(self._backend)
        while s.pending and (len(s.pending) > min(cfg.pending_versions, MAX_HELD - 1) or s.pending_bytes > cap):
            _, (idx, _, _) = s.pending.popitem(last=False)
            s.pending_bytes -= PENDING_ENTRY_BYTES * idx.size
            if kernel is not None:
                kernel.mark(idx, s.unsure, s.settled)
                continue
            idx = idx.astype(np.intp)  # uint32 in ``pending``: numpy would convert it for each write
            s.unsure[idx] = s.settled[idx] = True

    def _payload(self, rows: np.ndarray, values: np.ndarray, counts: np.ndarray) -> dict:
        """The payload fields of whole ``rows`` with their entries' codes: row count, section widths and frames."""
        widths, sections = pack(rows, values, counts, self._coding.coding, self.features, self._backend)
        frames = [self._zstd.compress(section) if section.size else b"" for section in sections]
        return {"rows": int(rows.size), "widths": widths, "zstd": frames}

    def _seal(self, kind: str, payload: dict, *, to: int | None) -> bytes:
        body = {
            "epoch": self.epoch,
            "init": self._init,
            "shape": list(self._shape),
            **self._coding.body_fields(),
            **payload,
        }
        assert PAYLOAD_KEYS <= set(body)
        return self._codec.seal(kind, body, version=self._version, to=to)
