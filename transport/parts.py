"""Map messages in parts the receiver acknowledges: one send slot per peer, paced by a delay-based window.

Zenoh fragments a large put, and with congestion control BLOCK the caller waits while the link's transmit queue
is full: on a capped or dead link one put to one peer stalls the thread that sends to every peer, and Zenoh closes
a link that stays blocked for 5 s, losing what was half sent (issue 17). Here instead (docs/network.md):

* a map message goes to a peer as PARTs of at most ``part_bytes`` (one Zenoh message each, never fragmented),
  published with congestion control DROP, so a put never waits;
* the receiver answers with RECEIPTs saying how many bytes of the message it holds, in order (cumulative);
* the sender keeps at most ``window`` unacknowledged bytes per peer. The window grows while the round-trip time
  stays within ``target_delay_s`` of the smallest one seen lately and shrinks when a queue builds up (LEDBAT,
  RFC 6817), so what a link cannot carry waits in the sender's slot for that peer, not in a socket or Zenoh queue
  shared with the other peers, the acks and the status messages;
* one slot per peer: the newest map replaces a map still waiting there (counted as superseded). The transfer under
  way finishes, unless it makes no progress for two retransmission timeouts in a row while a newer map waits: then
  the newer one goes instead (a cut link resumes with the newest map, not the one it was cut in);
* a part that was lost (a full queue dropped it, the receiver restarted) is sent again at once when a receipt says
  the receiver is missing one, or after a timeout without progress (a stalled link, where the parts sent again are a
  window's floor, two parts). A lost last part shows no gap: two round trips without a receipt (more where the
  round trip varies: srtt + 4 rttvar) send the last part again, a probe the receiver answers (RFC 8985's tail-loss
  probe), so a burst the sender's Zenoh queue cut short costs a round trip, not a timeout. A loss halves the
  window, at most once per round trip (RFC 6817 reacts to loss as TCP does), and a timeout remembers half the
  window as the end of slow start.
* while a timeout backs off (1, 2, 4, 8 s), a nudge of ``NUDGE_BYTES`` from the first unconfirmed byte goes every
  ``min_rto_s``; the receipt that confirms it ends the backoff and the transfer goes on from what the receiver
  holds, so a link that was dead for a few seconds (Zenoh re-routing after a peer left) costs about a second more,
  not the rest of a doubled timeout.

I/O-free like transport.link: the caller passes the clock and publishes the bytes that come back.
"""

from __future__ import annotations

import math
import secrets
import struct
from collections import OrderedDict, deque
from dataclasses import dataclass

from transport.window import DelayWindow

PART = struct.Struct("<2sBBIIII")  # magic b"UP", version, flags (0), stream, message, offset, total; then the bytes
RECEIPT = struct.Struct("<2sBBIII")  # magic b"UR", version, flags (1: gap), stream, message, held
VERSION = 1
GAP = 1  # receipt flag: a part arrived beyond the bytes held (one was lost): send again from ``held``
NUDGE_BYTES = 64  # bytes of message in a nudge (a part sent while a retransmission timeout backs off)


class BadPart(ValueError):
    """A part or receipt that is not in the documented layout (docs/wire-format.md, "Map parts")."""


@dataclass(frozen=True)
class PartConfig:
    """How map messages are cut into parts and paced on each edge."""

    part_bytes: int = 8192  # bytes of message per part (+ 20 header bytes): well under one Zenoh batch (64 kB)
    target_delay_s: float = 0.1  # queueing delay the window aims at (LEDBAT's target, RFC 6817)
    min_window_parts: int = 2  # the window never shrinks below this many parts
    max_window_bytes: int = 2 * 2**20  # ... nor grows beyond this many bytes
    initial_rto_s: float = 2.0  # retransmission timeout before the first RTT sample
    min_rto_s: float = 1.0  # bounds of the retransmission timeout (RFC 6298: srtt + 4 rttvar, doubled per timeout)
    max_rto_s: float = 8.0
    min_probe_s: float = 0.01  # the tail-loss probe waits max(2 srtt, srtt + 4 rttvar), at least this

    def __post_init__(self) -> None:
        if not 256 <= self.part_bytes <= 60_000:
            raise ValueError(f"part_bytes must be in [256, 60000] (one Zenoh batch), got {self.part_bytes}")
        if not (math.isfinite(self.target_delay_s) and self.target_delay_s > 0):
            raise ValueError(f"target_delay_s must be > 0 seconds, got {self.target_delay_s}")
        if self.min_window_parts < 1 or self.max_window_bytes < self.min_window_parts * self.part_bytes:
            raise ValueError(
                "the window bounds must hold at least one part: min_window_parts >= 1 and "
                "max_window_bytes >= min_window_parts * part_bytes"
            )
        if not 0 < self.min_rto_s <= self.initial_rto_s <= self.max_rto_s:
            raise ValueError("retransmission timeouts must satisfy 0 < min_rto_s <= initial_rto_s <= max_rto_s")
        if not 0 < self.min_probe_s <= self.min_rto_s:
            raise ValueError(f"min_probe_s must be in (0, min_rto_s], got {self.min_probe_s}")


# -- the two frames --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Part:
    stream: int  # the sender's random id for its messages to this receiver (a new one per process)
    message: int  # the message's number in the stream (increasing)
    offset: int  # where ``data`` starts in the message
    total: int  # the message's length in bytes
    data: bytes


@dataclass(frozen=True)
class Receipt:
    stream: int
    message: int
    held: int  # bytes of the message the receiver holds from its start, in order (== total: complete)
    gap: bool = False  # a part arrived beyond ``held``: one before it was lost


def encode_part(part: Part) -> bytes:
    return PART.pack(b"UP", VERSION, 0, part.stream, part.message, part.offset, part.total) + part.data


def decode_part(frame: bytes) -> Part:
    if len(frame) <= PART.size:
        raise BadPart(f"a part needs more than its {PART.size}-byte header, got {len(frame)} bytes")
    magic, version, _flags, stream, message, offset, total = PART.unpack_from(frame)
    if magic != b"UP" or version != VERSION:
        raise BadPart(f"not a version-{VERSION} part (magic {magic!r}, version {version})")
    data = frame[PART.size :]
    if offset + len(data) > total:
        raise BadPart(f"part bytes {offset}..{offset + len(data)} lie beyond the message's {total} bytes")
    return Part(stream, message, offset, total, data)


def encode_receipt(receipt: Receipt) -> bytes:
    return RECEIPT.pack(b"UR", VERSION, GAP if receipt.gap else 0, receipt.stream, receipt.message, receipt.held)


def decode_receipt(frame: bytes) -> Receipt:
    if len(frame) != RECEIPT.size:
        raise BadPart(f"a receipt is {RECEIPT.size} bytes, got {len(frame)}")
    magic, version, flags, stream, message, held = RECEIPT.unpack(frame)
    if magic != b"UR" or version != VERSION:
        raise BadPart(f"not a version-{VERSION} receipt (magic {magic!r}, version {version})")
    return Receipt(stream, message, held, bool(flags & GAP))


# -- sending ---------------------------------------------------------------------------------------------------
class _Transfer:
    """The message being sent: how far it is sent and confirmed, and when each part left."""

    __slots__ = (
        "message",
        "payload",
        "offered_at",
        "started_at",
        "sent",
        "acked",
        "high",
        "left",
        "progress_at",
        "back_at",
        "probed",
        "nudged_at",
    )

    def __init__(self, message: int, payload: bytes, offered_at: float, now: float):
        self.message, self.payload, self.offered_at, self.started_at = message, payload, offered_at, now
        self.sent = self.acked = 0  # next offset to send; bytes confirmed
        self.high = 0  # the furthest offset ever sent (parts below it are retransmissions)
        self.left: deque[tuple[int, float, bool]] = deque()  # (end offset, time sent, retransmission) per part
        self.progress_at = now  # when the receiver last confirmed new bytes (or the transfer began / went back)
        self.back_at = -math.inf  # when it last went back to the bytes confirmed
        self.probed = False  # the last part went again since the last progress (one probe per stall)
        self.nudged_at = -math.inf  # when the last nudge went (a few bytes while a timeout backs off)


@dataclass
class SendStats:
    """Counters of one edge's map transfers (clock times are the caller's)."""

    offered: int = 0  # maps handed to the slot
    delivered: int = 0  # maps the receiver confirmed whole
    superseded: int = 0  # maps replaced in the slot, or given up mid-transfer, by a newer one
    dropped: int = 0  # maps given up because the peer left
    bytes_sent: int = 0  # part frames published (headers and retransmissions included)
    bytes_acked: int = 0  # message bytes the receiver confirmed
    retransmitted: int = 0  # message bytes sent again
    timeouts: int = 0  # retransmission timeouts
    probes: int = 0  # tail-loss probes (the last part again) and nudges (a few bytes while a timeout backs off)
    wire_s: float = 0.0  # sum over delivered maps of first part sent -> whole message confirmed
    delivery_s: float | None = None  # offered -> confirmed, of the newest map delivered
    newest_offered_at: float | None = None  # when the newest map delivered was offered


class PartSender:
    """One directed edge's map transfers: a one-map slot, the transfer under way and its window."""

    def __init__(self, cfg: PartConfig | None = None, *, stream: int | None = None, rate_window_s: float = 10.0):
        self.cfg = cfg or PartConfig()
        self.stream = secrets.randbits(32) if stream is None else stream
        self.window = DelayWindow(self.cfg)
        self.stats = SendStats()
        self._next = 1  # the next message number
        self._slot: tuple[bytes, float] | None = None  # (payload, offered at): the newest map, waiting
        self._cur: _Transfer | None = None
        self._acks: deque[tuple[float, int]] = deque()  # (time, bytes confirmed) of the last rate_window_s
        self._rate_window_s = rate_window_s

    # -- driving ---------------------------------------------------------------------------------------------
    def offer(self, payload: bytes, now: float) -> None:
        """A new map for the peer: it replaces a map still waiting in the slot."""
        if not payload:
            raise ValueError("a map message has at least one byte")
        self.stats.offered += 1
        self.stats.superseded += self._slot is not None
        self._slot = (bytes(payload), now)
        if self._cur is None:
            self._start(now)

    def on_receipt(self, receipt: Receipt, now: float) -> None:
        """What the receiver holds of our message (receipts of other streams or messages are ignored)."""
        cur = self._cur
        if cur is None or receipt.stream != self.stream or receipt.message != cur.message:
            return
        held = min(receipt.held, len(cur.payload))
        if held > cur.acked:
            recovering = self.window.backoff > 1  # progress after a timeout: the link is back
            self._confirm(cur, held, now)
            if recovering and self._cur is cur and cur.acked < cur.sent:
                self._go_back(cur, now)  # what went into the dead link since is lost: from what it holds, at once
        if self._cur is cur and receipt.gap and cur.acked < cur.sent and now - cur.back_at > (self.window.srtt or 0):
            self.window.on_loss(now)
            self._go_back(cur, now)  # the receiver is missing a part: send from what it holds (once per round trip)
            cur.probed = False  # it answers: a tail lost again may be probed again

    def poll(self, now: float) -> list[bytes]:
        """The part frames to publish now (what the window allows; again what timed out)."""
        cur = self._cur
        if cur is not None and cur.sent > cur.acked and now - cur.progress_at >= self.window.rto:
            self.stats.timeouts += 1
            again = self.window.backoff > 1  # the second timeout in a row: a cut link more likely than a slow one
            self.window.on_timeout()
            if again and self._slot is not None:  # the newer map waiting goes instead
                self.stats.superseded += 1
                self._cur = None
                self._start(now)
            else:  # the first: send the first part not confirmed again (the window is back at its floor)
                self._go_back(cur, now)
        elif cur is not None and (probe_at := self._probe_at(cur)) is not None and now >= probe_at:
            return [*self._send(now), self._probe(cur, now)]
        elif cur is not None and (nudge_at := self._nudge_at(cur)) is not None and now >= nudge_at:
            return [*self._send(now), self._nudge(cur, now)]
        return self._send(now)

    def drop(self) -> None:
        """The peer left: forget the map waiting and the transfer under way."""
        self.stats.dropped += (self._slot is not None) + (self._cur is not None)
        self._slot = self._cur = None

    def next_event_time(self) -> float | None:
        """When poll() may have something to do without a receipt coming first (the retransmission timeout)."""
        cur = self._cur
        if cur is None or cur.sent <= cur.acked:
            return None
        times = [cur.progress_at + self.window.rto, self._probe_at(cur), self._nudge_at(cur)]
        return min(t for t in times if t is not None)

    # -- inspection ------------------------------------------------------------------------------------------
    @property
    def queued_bytes(self) -> int:
        """Map bytes handed to this edge and not sent yet: the slot's map and the rest of the transfer."""
        slot = len(self._slot[0]) if self._slot else 0
        return slot + (len(self._cur.payload) - self._cur.sent if self._cur else 0)

    @property
    def in_flight_bytes(self) -> int:
        return self._cur.sent - self._cur.acked if self._cur else 0

    def rate(self, now: float) -> float:
        """Bytes per second the receiver confirmed over the last ``rate_window_s`` seconds."""
        self._prune(now)
        return sum(n for _, n in self._acks) / self._rate_window_s

    def to_dict(self, now: float) -> dict:
        """The edge's transfer figures for a status message."""
        st = self.stats
        return {
            "queued_bytes": self.queued_bytes,
            "in_flight_bytes": self.in_flight_bytes,
            "window_bytes": int(self.window.bytes),
            "rate_bytes_per_s": round(self.rate(now), 1),
            "maps_delivered": st.delivered,
            "maps_superseded": st.superseded,
            "maps_dropped": st.dropped,
            "newest_map_age_s": None if st.newest_offered_at is None else round(now - st.newest_offered_at, 3),
            "delivery_s": None if st.delivery_s is None else round(st.delivery_s, 3),
            "wire_s_mean": round(st.wire_s / st.delivered, 3) if st.delivered else None,
            "rtt_s": None if self.window.srtt is None else round(self.window.srtt, 4),
            "bytes_sent": st.bytes_sent,
            "retransmitted_bytes": st.retransmitted,
            "timeouts": st.timeouts,
            "probes": st.probes,
        }

    # -- internals -------------------------------------------------------------------------------------------
    def _start(self, now: float) -> None:
        if self._slot is None:
            return
        payload, offered_at = self._slot
        self._slot = None
        self._cur = _Transfer(self._next, payload, offered_at, now)
        self._next += 1

    def _send(self, now: float) -> list[bytes]:
        out: list[bytes] = []
        cur, part = self._cur, self.cfg.part_bytes
        while cur is not None and cur.sent < len(cur.payload):
            size = min(part, len(cur.payload) - cur.sent)
            if cur.sent > cur.acked and cur.sent - cur.acked + size > self.window.bytes:
                break  # the window is full (one part may always be in flight)
            end = cur.sent + size
            out.append(
                encode_part(Part(self.stream, cur.message, cur.sent, len(cur.payload), cur.payload[cur.sent : end]))
            )
            retransmission = end <= cur.high
            if retransmission:
                self.stats.retransmitted += size
            cur.left.append((end, now, retransmission))
            cur.sent, cur.high = end, max(cur.high, end)
            self.stats.bytes_sent += size + PART.size
        return out

    def _confirm(self, cur: _Transfer, held: int, now: float) -> None:
        newly = held - cur.acked
        rtt: float | None = None
        while cur.left and cur.left[0][0] <= held:
            _, sent_at, retransmission = cur.left.popleft()
            rtt = None if retransmission else now - sent_at
        cur.acked, cur.progress_at, cur.probed = held, now, False
        cur.sent = max(cur.sent, held)
        self.window.on_ack(newly, rtt, now)
        self.stats.bytes_acked += newly
        self._acks.append((now, newly))
        if held == len(cur.payload):
            st = self.stats
            st.delivered += 1
            st.wire_s += now - cur.started_at
            st.delivery_s, st.newest_offered_at = now - cur.offered_at, cur.offered_at
            self._cur = None
            self._start(now)

    def _probe_at(self, cur: _Transfer) -> float | None:
        """When the tail-loss probe goes (None: sent already in this stall, or no RTT sample yet)."""
        probe_s = self.window.probe_s
        if cur.probed or probe_s is None or cur.sent <= cur.acked or not cur.left:
            return None
        return max(cur.progress_at, cur.left[-1][1]) + probe_s

    def _probe(self, cur: _Transfer, now: float) -> bytes:
        """The last part sent, again: its receipt confirms the tail, or shows the gap before it."""
        cur.probed = True
        cur.left.append((cur.sent, now, True))
        return self._resend(cur, max(cur.acked, cur.sent - self.cfg.part_bytes), cur.sent)

    def _nudge_at(self, cur: _Transfer) -> float | None:
        """While a timeout backs off (no progress since): when the next nudge goes, ``min_rto_s`` after the last
        progress, retransmission or nudge (None: no timeout pending)."""
        if self.window.backoff <= 1 or cur.sent <= cur.acked:
            return None
        return max(cur.progress_at, cur.nudged_at) + self.cfg.min_rto_s

    def _nudge(self, cur: _Transfer, now: float) -> bytes:
        """A few bytes from the first unconfirmed one: a receipt that confirms them ends the backoff at once, for
        ``NUDGE_BYTES`` + a header per ``min_rto_s`` on a link that stays dead."""
        cur.nudged_at = now
        return self._resend(cur, cur.acked, min(cur.acked + NUDGE_BYTES, len(cur.payload)))

    def _resend(self, cur: _Transfer, start: int, end: int) -> bytes:
        """Message bytes ``start:end`` again, as one part outside the window (a probe or a nudge), counted."""
        self.stats.probes += 1
        self.stats.retransmitted += end - start
        self.stats.bytes_sent += end - start + PART.size
        return encode_part(Part(self.stream, cur.message, start, len(cur.payload), cur.payload[start:end]))

    def _go_back(self, cur: _Transfer, now: float) -> None:
        cur.sent = cur.acked
        cur.left.clear()
        cur.progress_at = cur.back_at = now

    def _prune(self, now: float) -> None:
        while self._acks and now - self._acks[0][0] > self._rate_window_s:
            self._acks.popleft()


# -- receiving -------------------------------------------------------------------------------------------------
class _Assembly:
    __slots__ = ("stream", "message", "total", "buf")

    def __init__(self, stream: int, message: int, total: int, buf: bytearray | None):
        self.stream, self.message, self.total, self.buf = stream, message, total, buf  # buf None: complete


class PartReceiver:
    """Puts each sender's newest message back together and says what it holds.

    Per sender one message at a time: a part of a newer message (or of a new stream: the sender restarted) drops
    the older one's parts. At most ``max_partial`` senders hold a partial message (the least recently active one
    is dropped first) and at most ``max_senders`` are remembered, so made-up sender ids cannot grow memory.
    """

    def __init__(self, max_message_bytes: int, *, max_partial: int = 16, max_senders: int = 256):
        self.max_message_bytes = max_message_bytes
        self.max_partial, self.max_senders = max_partial, max_senders
        self._asm: OrderedDict[int, _Assembly] = OrderedDict()  # least recently active first

    def on_part(self, sender: int, frame: bytes) -> tuple[bytes | None, Receipt | None]:
        """(the whole message if this part completed it, the receipt to send back); BadPart if malformed."""
        p = decode_part(frame)
        asm = self._asm.get(sender)
        if asm is not None and asm.stream == p.stream and p.message < asm.message:
            return None, None  # a part of a message the sender has given up: nothing to say
        if asm is None or asm.stream != p.stream or p.message > asm.message:
            return self._begin(sender, p)
        self._asm.move_to_end(sender)
        if p.total != asm.total:
            raise BadPart(f"message {p.message}'s length changed from {asm.total} to {p.total} bytes")
        if asm.buf is None:
            return None, Receipt(p.stream, p.message, asm.total)  # a duplicate after it was complete
        held = len(asm.buf)
        if p.offset > held:
            return None, Receipt(p.stream, p.message, held, gap=True)
        asm.buf += p.data[held - p.offset :]
        return self._held(asm)

    def _begin(self, sender: int, p: Part) -> tuple[bytes | None, Receipt | None]:
        if p.offset != 0:  # we missed its first part: the sender goes back to 0
            return None, Receipt(p.stream, p.message, 0, gap=True)
        if len(p.data) < p.total and p.total > self.max_message_bytes:
            raise BadPart(f"a message of {p.total} bytes exceeds max_message_bytes ({self.max_message_bytes})")
        asm = _Assembly(p.stream, p.message, p.total, bytearray(p.data) if len(p.data) < p.total else None)
        self._asm[sender] = asm
        self._asm.move_to_end(sender)
        self._bound()
        if asm.buf is None:  # a message of one part
            return p.data, Receipt(p.stream, p.message, p.total)
        return None, Receipt(p.stream, p.message, len(asm.buf))

    def _held(self, asm: _Assembly) -> tuple[bytes | None, Receipt]:
        assert asm.buf is not None
        if len(asm.buf) < asm.total:
            return None, Receipt(asm.stream, asm.message, len(asm.buf))
        payload, asm.buf = bytes(asm.buf), None
        return payload, Receipt(asm.stream, asm.message, asm.total)

    def _bound(self) -> None:
        partial = [s for s, a in self._asm.items() if a.buf is not None]
        for sender in partial[: max(0, len(partial) - self.max_partial)]:
            del self._asm[sender]
        while len(self._asm) > self.max_senders:
            self._asm.popitem(last=False)
