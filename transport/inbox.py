"""The bus's receive queues: bounded in items and in bytes, per sender, so that no sender pushes out another's.

A Zenoh callback puts what passed the gate (size, team seal) into the :class:`Inbox` of its kind; the owner's
thread drains them. A sender over its own share loses its own oldest messages; when the kind's total is reached,
the sender holding the most bytes loses its oldest. A flood on one key therefore never evicts the genuine map of
another sender (docs/security.md). Not thread-safe: the bus holds its lock around every call.
"""

from __future__ import annotations

from collections import deque
from typing import Any


class Inbox:
    """The queue of one message kind: at most ``items_per_sender`` and ``bytes_per_sender`` per sender key and
    ``bytes_total`` over all of them."""

    def __init__(self, items_per_sender: int, bytes_per_sender: int, bytes_total: int):
        if not 1 <= items_per_sender or not 1 <= bytes_per_sender <= bytes_total:
            raise ValueError("an Inbox needs items_per_sender >= 1 and 1 <= bytes_per_sender <= bytes_total")
        self.items_per_sender, self.bytes_per_sender, self.bytes_total = items_per_sender, bytes_per_sender, bytes_total
        self._queues: dict[int, deque[tuple[int, int, Any]]] = {}  # sender -> (order, bytes, item), oldest first
        self._bytes: dict[int, int] = {}
        self.total = 0  # bytes queued

    def push(self, sender: int, order: int, item: Any, nbytes: int) -> int:
        """Queue ``item`` (``nbytes`` long; the caller refused longer ones) of ``sender``; returns how many queued
        items were dropped to make room."""
        if nbytes > self.bytes_per_sender:
            raise ValueError(f"an item of {nbytes} bytes exceeds the {self.bytes_per_sender} bytes of a sender")
        q = self._queues.setdefault(sender, deque())
        dropped = 0
        while q and (len(q) >= self.items_per_sender or self._bytes.get(sender, 0) + nbytes > self.bytes_per_sender):
            self._pop(sender)
            dropped += 1
        while self.total + nbytes > self.bytes_total:
            self._pop(max(self._bytes, key=self._bytes.__getitem__))
            dropped += 1
        self._queues.setdefault(sender, q).append((order, nbytes, item))
        self._bytes[sender] = self._bytes.get(sender, 0) + nbytes
        self.total += nbytes
        return dropped

    def drain(self) -> list[tuple[int, Any]]:
        """Every queued (order, item), emptied."""
        out = [(order, item) for q in self._queues.values() for order, _, item in q]
        self._queues.clear()
        self._bytes.clear()
        self.total = 0
        return out

    def __bool__(self) -> bool:
        return bool(self._queues)

    def _pop(self, sender: int) -> None:
        q = self._queues[sender]
        _, nbytes, _ = q.popleft()
        self._bytes[sender] -= nbytes
        self.total -= nbytes
        if not q:
            del self._queues[sender], self._bytes[sender]
