"""One robot of a team in a round of Algorithm 1: its frames, mapper, consensus agent and peer protocol (no I/O).

Both drivers run every round of every member the same way; they supply only the clock and the transport::

    transport.send(member.send(peers))                          # 1. Theta_i^t, u_i^t to every reachable peer
    transport.send(member.receive(transport.arrived(), peers, now))  # 2. take what arrived; 3. acks
    stats = member.step(dataset)                                # 4. a new frame; 5. dual updates + B primal steps

``udon_mesh.sim.simulator`` (simulated clock, link model in process) and ``udon_mesh.agent.daemon`` (wall clock,
Zenoh) are those two drivers; the simulator's synchronous schedule lets every member of a time slot send before any
receives.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

from transport.codec import Rejected
from udon_mesh.consensus.base import ConsensusAgent, RoundStats
from udon_mesh.data.frame import Frame, RGBDDataset
from udon_mesh.exchange.protocol import Outgoing, PeerProtocol
from udon_mesh.optim.mapper import Mapper


@dataclass(frozen=True)
class Arrival:
    """A message the transport delivered: from ``peer`` on ``channel`` (protocol.MAP | protocol.CONTROL)."""

    peer: int
    channel: str
    data: bytes


@dataclass
class TeamMember:
    """Agent ``agent_id``: streams ``frames`` of a dataset into its mapper and exchanges maps with its peers."""

    agent_id: int
    frames: Sequence[int]  # dataset indices of this member's share of the trajectory, in order (live: none)
    mapper: Mapper
    agent: ConsensusAgent
    protocol: PeerProtocol
    communicates: bool = True  # False for methods that never exchange maps (none, centralized)
    cursor: int = 0  # frames streamed in so far (of ``frames``; live: every frame taken)
    # called for each refused message: (peer, the rejection, first of its peer and reason); the daemon logs them
    on_rejected: Callable[[int, Rejected, bool], None] | None = None

    # -- 1. send ---------------------------------------------------------------------------------------------
    def send(self, peers: Iterable[int]) -> list[Outgoing]:
        """Theta_i^t, u_i^t for every peer; nothing at round 0 (the map is still Theta_initial, which every peer
        holds) or for a member that does not communicate."""
        if not self.communicates or self.agent.round == 0:
            return []
        peers = list(peers)
        if not peers:
            return []
        return self.protocol.maps(self.agent.make_message(peers[0]), peers)

    # -- 2. receive, 3. acks ---------------------------------------------------------------------------------
    def receive(self, arrivals: Iterable[Arrival], peers: Iterable[int], now: float) -> list[Outgoing]:
        """Hand what arrived to the protocol (maps that apply go on to the agent), then tell each peer what we hold
        of its map. Returns the acks to send."""
        if not self.communicates:
            return []
        out: list[Outgoing] = []
        for item in arrivals:
            incoming = self.protocol.receive(item.peer, item.channel, item.data, now)
            if incoming.message is not None:
                if incoming.restarted:  # a new process of the peer: without a checkpoint its versions start over
                    self.agent.forget_versions(item.peer)
                self.agent.receive(item.peer, incoming.message)
            elif incoming.rejection is not None and self.on_rejected is not None:
                self.on_rejected(item.peer, incoming.rejection, incoming.first)
        out.extend(self.protocol.acks(peers))
        return out

    def forget(self, *peers: int) -> None:
        """Drop everything held of ``peers`` (a roster update revoked their keys): replicas, duals and last maps."""
        for peer in peers:
            self.protocol.receiver.forget(peer)
            self.agent.forget_peer(peer)

    # -- 4. a new frame, 5. the consensus round --------------------------------------------------------------
    def step(
        self, dataset: RGBDDataset, *, frame_due: bool = True, frames: int = 1, steps: int | None = None
    ) -> RoundStats:
        """Stream in the next ``frames`` frames (those left, if one is due), then dual updates for the peers heard
        (Eq. 6), ``steps`` primal steps (Eq. 7; None: B) and the counters (Eq. 4)."""
        for _ in range(frames if frame_due else 0):
            if self.cursor >= len(self.frames):
                break
            self._add(dataset[self.frames[self.cursor]])
        return self.agent.local_step(steps)

    def step_with(self, frames: Sequence[Frame], steps: int | None = None) -> RoundStats:
        """:meth:`step` with frames from elsewhere (a live stream's newest, oldest first; none this round: []):
        all of them are this round's current frame (Mapper.add_frames)."""
        if frames:
            self.mapper.add_frames(frames)
            self.cursor += len(frames)
        return self.agent.local_step(steps)

    def _add(self, frame: Frame) -> None:
        self.mapper.add_frame(frame)
        self.cursor += 1

    @property
    def streaming(self) -> bool:
        """True while frames of this member's share are left to stream in."""
        return self.cursor < len(self.frames)
