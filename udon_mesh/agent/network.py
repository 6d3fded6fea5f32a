"""The agent's network thread: owns the :class:`transport.node.Node` and only moves bytes.

The agent thread (AgentDaemon) hands it map and control bytes through a queue and reads what arrived through
another, so link shaping, udon-link policy changes and status messages keep their timing however long a mapping
round takes.
"""

from __future__ import annotations

import queue
import threading
from typing import Any

from transport.bus import PeerEvent, Received
from transport.node import Node
from transport.operator import RosterChange

STOP_TIMEOUT_S = 2.0  # Network.stop waits this long for the thread (it never waits on the network itself)


class Network(threading.Thread):
    """The network thread: owns the Node; the agent thread hands it bytes and reads what arrived."""

    def __init__(self, node: Node, *, poll_s: float = 0.05) -> None:
        super().__init__(name=f"udon-agent-{node.me}-network", daemon=True)
        self.node = node
        self.error: BaseException | None = None
        self.bytes_in = self.bytes_out = 0  # Node's totals, refreshed with every status message
        self._poll_s = poll_s
        self._out: queue.SimpleQueue = queue.SimpleQueue()  # (action, peer, payload) from the agent thread
        self._in: queue.SimpleQueue = queue.SimpleQueue()  # control messages, PeerEvents, RosterChanges
        self._maps: dict[int, Received] = {}  # the newest map of each peer not taken yet (older ones are useless)
        self._maps_lock = threading.Lock()
        self.superseded = 0  # maps replaced by a newer one of the same peer before the agent took them
        self.map_edges: dict[int, tuple[int, float]] = {}  # Node.map_edges as of the last poll (replaced whole)
        self._status: tuple[int, int, dict, dict] | None = None  # (round, frames, losses, extra), newest only
        self._halt = threading.Event()

    # -- agent-thread side -------------------------------------------------------------------------------------
    def send_map(self, peer: int, data: bytes) -> None:
        self._out.put(("map", peer, data))

    def send_ack(self, peer: int, data: bytes) -> None:
        self._out.put(("ack", peer, data))

    def note_rejected(self, peer: int, reason: str) -> None:
        self._out.put(("rejected", peer, reason))

    def set_status(self, round_no: int, frames: int, losses: dict[str, float], extra: dict[str, Any]) -> None:
        """The fields of the next status message (published every status period by this thread)."""
        self._status = (round_no, frames, losses, extra)

    def peers(self) -> set[int]:
        return self.node.peers()  # the bus guards its peer set with a lock

    def take(self) -> list[Received | PeerEvent | RosterChange]:
        """What arrived since the last call, in arrival order, then the newest map of each peer.

        Only a peer's newest map matters (the agent keeps the newest per peer, and the sender deltas against
        versions we acked, i.e. ones we decoded), so older maps of the same peer are never decoded."""
        out = []
        while True:
            try:
                out.append(self._in.get_nowait())
            except queue.Empty:
                break
        with self._maps_lock:
            out.extend(self._maps.values())
            self._maps.clear()
        return out

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> bool:
        """Hand what is queued to the edges' send slots, publish a last status and end the thread (none of it waits
        for the network; maps still on their way are not waited for). True when the thread ended in ``timeout_s``."""
        self._halt.set()
        if self.is_alive():
            self.join(timeout=timeout_s)
        return not self.is_alive()

    # -- network thread ------------------------------------------------------------------------------------------
    def run(self) -> None:
        try:
            while not self._halt.is_set():
                self._send_queued()
                for item in self.node.poll(timeout=self._poll_s):
                    if item.kind == "map":
                        with self._maps_lock:
                            self.superseded += item.sender in self._maps
                            self._maps[item.sender] = item
                    else:
                        self._in.put(item)
                for event in (*self.node.roster_changes(), *self.node.events()):  # a revoked peer leaves after
                    self._in.put(event)
                self.map_edges = self.node.map_edges()
                self._publish_status(force=False)
            self._send_queued()
            self._publish_status(force=True)
        except BaseException as err:  # reported to the agent thread, which stops the daemon
            self.error = err

    def _send_queued(self) -> None:
        while True:
            try:
                action, peer, payload = self._out.get_nowait()
            except queue.Empty:
                return
            if action == "map":
                self.node.send_map(peer, payload)
            elif action == "ack":
                self.node.send_ack(peer, payload)
            else:
                self.node.note_rejected(peer, payload)

    def _publish_status(self, *, force: bool) -> None:
        if self._status is None:
            return
        round_no, frames, losses, extra = self._status
        if self.node.publish_status(round_no, frames, losses=losses, extra=extra, force=force):
            body = self.node.status_body(round_no, frames)
            self.bytes_in, self.bytes_out = body["bytes_in"], body["bytes_out"]
