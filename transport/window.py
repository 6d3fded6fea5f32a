"""One edge's send window: how many map bytes may be unconfirmed, from the round trips of its parts.

LEDBAT (RFC 6817) with a slow start: the window aims at ``target_delay_s`` of queueing delay (the round trip minus
the smallest one of the last minute), halves on a loss at most once per round trip, and restarts from its floor
after a retransmission timeout (RFC 6298's timer, doubled per timeout in a row). The tail-loss probe's timer (RFC
8985's two round trips, or srtt + 4 rttvar where the round trip varies) is here too. I/O-free: the caller passes
the clock (transport.parts.PartSender).
"""

from __future__ import annotations

import math
from collections import deque
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from transport.parts import PartConfig

BASE_BUCKET_S = 10.0  # the smallest RTT is kept per bucket of this many seconds ...
BASE_BUCKETS = 6  # ... for this many buckets: the base delay is the smallest RTT of the last minute (LEDBAT)


class DelayWindow:
    """The bytes one edge may have unacknowledged: LEDBAT's controller (RFC 6817) plus a slow start.

    Slow start doubles the window every round trip until the queueing delay (RTT minus the base delay, the smallest
    RTT of the last minute) passes the target, or the window reaches the slow-start threshold; then it moves by at
    most one part per round trip, up while the delay is below the target and down while it is above. Leaving slow
    start on delay halves the window once. A loss halves it (once per round trip); a timeout restarts from the
    minimum with half the window as the threshold.
    """

    def __init__(self, cfg: PartConfig):
        self.cfg = cfg
        self.bytes = float(self.floor)
        self.slow_start = True
        self.ssthresh = math.inf  # slow start ends here (half the window at the last timeout)
        self._loss_at = -math.inf  # when the window last halved for a loss
        self.srtt: float | None = None
        self.rttvar = 0.0
        self.backoff = 1
        self._base: deque[list[float]] = deque(maxlen=BASE_BUCKETS)  # [bucket start, smallest RTT in it]

    @property
    def floor(self) -> int:
        return self.cfg.min_window_parts * self.cfg.part_bytes

    @property
    def base_delay(self) -> float | None:
        return min(rtt for _, rtt in self._base) if self._base else None

    @property
    def probe_s(self) -> float | None:
        """Seconds without a receipt after which the last part is sent again (None before the first RTT sample):
        two round trips, longer where the round trip varies (a probe on a slow, busy link that is merely late
        costs a part of its capacity), never longer than the retransmission timeout."""
        if self.srtt is None:
            return None
        return min(self.rto, max(self.cfg.min_probe_s, 2 * self.srtt, self.srtt + 4 * self.rttvar))

    @property
    def rto(self) -> float:
        """Seconds without progress after which the unacknowledged parts are sent again (RFC 6298)."""
        rto = self.cfg.initial_rto_s if self.srtt is None else self.srtt + 4 * self.rttvar
        return min(self.cfg.max_rto_s, max(self.cfg.min_rto_s, rto) * self.backoff)

    def on_ack(self, newly: int, rtt: float | None, now: float) -> None:
        """``newly`` bytes were confirmed; ``rtt``: the round trip of the part that confirmed them (None when
        that part was a retransmission: Karn's rule)."""
        self.backoff = 1
        if rtt is None:
            return
        self._sample(rtt, now)
        delay = rtt - (self.base_delay or rtt)
        target = self.cfg.target_delay_s
        if self.slow_start and delay <= target and self.bytes < self.ssthresh:
            self.bytes = min(self.bytes + newly, self.ssthresh)
        elif self.slow_start and delay <= target:  # at the threshold: on with the delay rule, no halving
            self.slow_start = False
        else:
            if self.slow_start:
                self.slow_start = False
                self.bytes /= 2
            off_target = max(-1.0, min(1.0, (target - delay) / target))
            self.bytes += off_target * newly * self.cfg.part_bytes / self.bytes
        self.bytes = max(float(self.floor), min(float(self.cfg.max_window_bytes), self.bytes))

    def on_loss(self, now: float) -> None:
        """A part was lost (a gap, or the probe found the tail missing): halve the window, once per round trip."""
        if now - self._loss_at < (self.srtt or 0.0):
            return
        self._loss_at = now
        self.bytes = self.ssthresh = max(float(self.floor), self.bytes / 2)
        self.slow_start = False

    def on_timeout(self) -> None:
        self.ssthresh = max(float(self.floor), self.bytes / 2)
        self.bytes = float(self.floor)
        self.slow_start = True
        self.backoff = min(self.backoff * 2, 64)

    def _sample(self, rtt: float, now: float) -> None:
        if self.srtt is None:
            self.srtt, self.rttvar = rtt, rtt / 2
        else:
            self.rttvar = 0.75 * self.rttvar + 0.25 * abs(self.srtt - rtt)
            self.srtt = 0.875 * self.srtt + 0.125 * rtt
        if self._base and now - self._base[-1][0] < BASE_BUCKET_S:
            self._base[-1][1] = min(self._base[-1][1], rtt)
        else:
            self._base.append([now, rtt])
