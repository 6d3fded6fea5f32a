"""The I/O-free consensus agent: one round of Algorithm 1 around a :class:`LocalProblem`.

A driver (the simulator or the Zenoh daemon) runs every round as::

    msg = agent.make_message(peer)      # for each peer it can reach; one cached copy per round
    agent.receive(peer, msg)            # on the receiving side, for each message that got through
    stats = agent.local_step()          # dual updates (heard peers) -> B primal steps -> round += 1

Subclasses only say what a round does with the messages heard (``_begin_round``) and which extra state
they keep. Gradients: the problem differentiates L_obj once by autograd and adds the closed-form gradient of
the :class:`QuadraticTerm` we hand it. (The authors' code instead calls ``backward`` on L_obj and then again
on L_obj + consensus, so L_obj's gradient is counted twice and the consensus terms weigh half as much as
written in Eqs. (2) and (7); we do not reproduce that.)
"""

from __future__ import annotations

import functools
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import ClassVar

import torch

from transport.messages import MapMessage
from udon_mesh.consensus.config import ConsensusConfig
from udon_mesh.errors import CheckpointError, UdonError
from udon_mesh.optim.problem import ConsensusTerm, LocalProblem

Held = Callable[[int], MapMessage | None]  # peer -> the caller's copy of its map (ConsensusAgent.state_dict)


@dataclass(frozen=True)
class RoundStats:
    """What one ``local_step`` did. Loss values are means over its B primal steps."""

    round: int  # the round that ran (the agent's round before local_step)
    heard: tuple[int, ...]  # peers whose message was used this round, ascending
    reconstruction: float  # L_obj
    dual: float  # value of the <Theta, p> terms
    l2: float  # value of the quadratic penalty terms
    dual_norm: float  # ||p|| after the dual update (all per-edge duals together for UDON), 0 without duals
    steps: int  # B, primal steps taken
    losses: dict[str, float] = field(default_factory=dict)  # means of every value the problem reported


class QuadraticTerm:
    """Consensus term <Theta, p> + sum_k ||Theta - c_k||^2_{W_k} with diagonal W_k, closed form.

    Stored as <Theta, p> + ||Theta - m||^2_A + K with A = sum_k W_k, m = A^-1 sum_k W_k c_k and the constant
    K = sum_k ||c_k - m||^2_{W_k} (an exact rewrite), so a primal step costs about five passes over [P, F]
    however many peers were heard. Gradient: p + 2 A (Theta - m). Not thread-safe (one scratch buffer).
    """

    def __init__(
        self,
        linear: torch.Tensor | None,
        weight: torch.Tensor | float | None,
        center: torch.Tensor | None,
        offset: float = 0.0,
    ) -> None:
        if (weight is None) != (center is None):
            raise ValueError("weight and center come together (both or neither)")
        self.linear = linear  # p [P, F] or None
        self.weight = weight  # A: [P, F] diagonal or a scalar
        self.center = center  # m [P, F]
        self.offset = float(offset)  # K
        if center is not None:
            self._twice = weight * 2.0  # 2 A
            self._scratch = torch.empty_like(center)  # Theta - m

    @classmethod
    def from_targets(
        cls, linear: torch.Tensor | None, targets: Sequence[tuple[torch.Tensor | float, torch.Tensor]]
    ) -> QuadraticTerm:
        """Build from the linear part p [P, F] and pairs (W_k [P, F] or scalar, c_k [P, F])."""
        if not targets:
            return cls(linear, None, None)
        if len(targets) == 1:
            w, c = targets[0]
            return cls(linear, w, c)
        weight = sum_diagonals([w for w, _ in targets])
        center = torch.zeros_like(targets[0][1])  # sum_k W_k c_k, then / A
        for w, c in targets:
            if isinstance(w, torch.Tensor):
                center.addcmul_(c, w)
            else:
                center.add_(c, alpha=w)
        center.div_(weight)
        offset = 0.0
        scratch = torch.empty_like(center)
        for w, c in targets:
            d = torch.sub(c, center, out=scratch).square_()  # (c_k - m)^2
            if isinstance(w, torch.Tensor):
                offset += float(torch.dot(d.reshape(-1), w.reshape(-1)))
            else:
                offset += w * float(d.sum())
        return cls(linear, weight, center, offset)

    def value_and_grad(self, theta: torch.Tensor) -> tuple[dict[str, float], torch.Tensor]:
        """theta [P, F] -> ({"dual": <theta, p>, "l2": sum_k ||theta - c_k||^2_{W_k}}, gradient [P, F])."""
        dual, l2 = 0.0, 0.0
        if self.center is not None:
            d = torch.sub(theta, self.center, out=self._scratch)  # Theta - m
            tensor_weight = isinstance(self.weight, torch.Tensor)
            if self.linear is None:
                grad = d * self._twice
            elif tensor_weight:
                grad = torch.addcmul(self.linear, self._twice, d)  # p + 2 A (Theta - m)
            else:
                grad = torch.add(self.linear, d, alpha=self._twice)
            if tensor_weight:
                l2 = float(torch.dot(d.square_().reshape(-1), self.weight.reshape(-1))) + self.offset
            else:
                l2 = self.weight * float(torch.dot(d.reshape(-1), d.reshape(-1))) + self.offset
        elif self.linear is not None:
            grad = self.linear.clone()
        else:
            grad = torch.zeros_like(theta)
        if self.linear is not None:
            dual = float(torch.dot(theta.reshape(-1), self.linear.reshape(-1)))
        return {"dual": dual, "l2": l2}, grad


def sum_diagonals(items: Sequence[torch.Tensor | float]) -> torch.Tensor | float:
    """Sum of [P, F] tensors and/or scalars; a single item is returned as is (not copied)."""
    total = items[0]
    if len(items) == 1:
        return total
    total = total + items[1]  # a new tensor (or float): the items stay untouched
    for item in items[2:]:
        if isinstance(total, torch.Tensor):
            total.add_(item)
        else:
            total = total + item
    return total


class ConsensusAgent(ABC):
    """One agent's consensus state around its :class:`LocalProblem`; no I/O (see the module docstring)."""

    name: ClassVar[str]
    weighs_uncertainty: ClassVar[bool] = False  # its consensus terms use the Eq. (5) weights (UDON, RAMEN)

    def __init__(self, agent_id: int, problem: LocalProblem, cfg: ConsensusConfig) -> None:
        self.agent_id = int(agent_id)
        self.problem = problem
        self.cfg = cfg
        self._round = 0
        self._inbox: dict[int, MapMessage] = {}  # this round's messages, newest version per peer
        self._last_version: dict[int, int] = {}  # newest version accepted per peer (across rounds)
        self._message: MapMessage | None = None  # this round's outgoing copy, shared by all peers

    @property
    def round(self) -> int:
        """Rounds completed so far; also the version of the next outgoing message."""
        return self._round

    # -- messages ------------------------------------------------------------------------------------
    def receive(self, peer: int, msg: MapMessage) -> None:
        """Buffer ``msg`` from ``peer`` for this round; a version not newer than the last accepted is ignored."""
        peer = int(peer)
        self._check_message(peer, msg)
        if msg.version <= self._last_version.get(peer, -1):
            return
        theta = self.problem.theta
        if msg.theta.device != theta.device or msg.theta.dtype != theta.dtype:
            msg = MapMessage(
                sender=msg.sender,
                version=msg.version,
                theta=msg.theta.to(theta.device, theta.dtype),
                counters=msg.counters.to(theta.device),
            )
        elif msg.counters.device != theta.device:
            msg = MapMessage(msg.sender, msg.version, msg.theta, msg.counters.to(theta.device))
        self._inbox[peer] = msg
        self._last_version[peer] = msg.version

    def forget_versions(self, peer: int) -> None:
        """Take ``peer``'s next message whatever its version (it restarted: a new epoch counts from 1 again)."""
        self._last_version.pop(int(peer), None)

    def forget_peer(self, peer: int) -> None:
        """Drop everything held of ``peer`` (its key was revoked: nothing it sent may shape the map any more); an
        aggregate dual (C-ADMM's p_i) cannot shed one peer's share and keeps it."""
        self._inbox.pop(int(peer), None)
        self._last_version.pop(int(peer), None)

    def make_message(self, peer: int) -> MapMessage:
        """Theta_i and u_i at version = round: detached copies, made once per round and shared by all peers."""
        if int(peer) == self.agent_id:
            raise ValueError(f"agent {self.agent_id} cannot send a message to itself")
        if self._message is None or self._message.version != self._round:
            self._message = MapMessage(
                sender=self.agent_id,
                version=self._round,
                theta=self.problem.theta.detach().clone(),
                counters=self.problem.counters.clone(),
            )
        return self._message

    def _check_message(self, peer: int, msg: MapMessage) -> None:
        if peer == self.agent_id or msg.sender == self.agent_id:
            raise UdonError(
                f"agent {self.agent_id} received a map from agent id {msg.sender} (link peer {peer}); "
                "two agents share this id, give every agent a unique id in agents.toml"
            )
        if msg.sender != peer:
            raise UdonError(f"agent {self.agent_id}: message from peer {peer} claims sender {msg.sender}")
        shape = tuple(self.problem.theta.shape)
        if tuple(msg.theta.shape) != shape or tuple(msg.counters.shape) != shape:
            raise UdonError(
                f"agent {self.agent_id}: peer {peer} sent a map of shape {tuple(msg.theta.shape)} "
                f"(counters {tuple(msg.counters.shape)}) but this map is {shape}; "
                "all agents must use the same grid configuration"
            )

    # -- one round of Algorithm 1 --------------------------------------------------------------------
    def local_step(self, steps: int | None = None) -> RoundStats:
        """One round: dual updates for the peers heard (``_begin_round``), then ``steps`` primal steps (None: B),
        round += 1."""
        inbox = dict(sorted(self._inbox.items()))  # ascending peer id: a fixed summation order
        term = self._begin_round(inbox)
        sums: dict[str, float] = {"reconstruction": 0.0, "dual": 0.0, "l2": 0.0}
        steps = self.cfg.primal_steps if steps is None else steps
        for _ in range(steps):
            for key, value in self.problem.primal_step(term).items():
                sums[key] = sums.get(key, 0.0) + float(value)
        means = {key: value / steps for key, value in sums.items()}
        stats = RoundStats(
            round=self._round,
            heard=tuple(inbox),
            reconstruction=means["reconstruction"],
            dual=means["dual"],
            l2=means["l2"],
            dual_norm=self._dual_norm(),
            steps=steps,
            losses=means,
        )
        self._inbox.clear()
        self._round += 1
        self._message = None
        return stats

    @abstractmethod
    def _begin_round(self, inbox: dict[int, MapMessage]) -> ConsensusTerm | None:
        """Dual updates from this round's messages (Theta_i^t = the problem's map now); the B steps' term."""

    def _dual_norm(self) -> float:
        return 0.0

    # -- state ---------------------------------------------------------------------------------------
    def state_dict(self, held: Held | None = None) -> dict:
        """Everything needed to continue identically: round, versions, pending messages, duals/maps, problem.

        ``held``: the caller's own copy of a peer's map (the receiver's replica, which its checkpoint stores); a
        kept message equal to it is saved as a reference, {"version", "held": True}, not twice (asked once per peer)."""
        held = None if held is None else functools.cache(held)
        return {
            "method": self.name,
            "agent_id": self.agent_id,
            "round": self._round,
            "last_version": dict(self._last_version),
            "inbox": {peer: message_state(m, held) for peer, m in self._inbox.items()},
            "algorithm": self._algorithm_state(held),
            "problem": self.problem.state_dict(),
        }

    def load_state_dict(self, state: dict, held: Held | None = None) -> None:
        """Continue from ``state_dict(held)``; ``held`` must give back the same maps it gave then (asked once per
        peer)."""
        held = None if held is None else functools.cache(held)
        if state.get("method") != self.name:
            raise CheckpointError(
                f"checkpoint holds consensus method {state.get('method')!r}, this agent runs {self.name!r}; "
                "resume with the same method or start afresh"
            )
        if int(state["agent_id"]) != self.agent_id:
            raise CheckpointError(
                f"checkpoint belongs to agent {state['agent_id']}, not agent {self.agent_id}; load that agent's file"
            )
        self.problem.load_state_dict(state["problem"])
        self._round = int(state["round"])
        self._last_version = {int(p): int(v) for p, v in state["last_version"].items()}
        self._inbox = {int(peer): self._own_message(int(peer), m, held) for peer, m in state["inbox"].items()}
        self._message = None
        self._load_algorithm_state(state["algorithm"], held)

    def _algorithm_state(self, held: Held | None) -> dict:
        return {}

    def _load_algorithm_state(self, state: dict, held: Held | None) -> None:
        return None

    def _own(self, tensor: torch.Tensor) -> torch.Tensor:
        """A private float copy of a loaded [P, F] tensor on the map's device."""
        theta = self.problem.theta
        return tensor.to(device=theta.device, dtype=theta.dtype, copy=True)

    def _own_message(self, peer: int, state: dict, held: Held | None) -> MapMessage:
        """The message of ``peer`` saved by :func:`message_state`, as private copies on the map's device."""
        version = int(state["version"])
        if state.get("held"):
            msg = held(peer) if held is not None else None
            if msg is None or msg.version != version:
                raise CheckpointError(
                    f"the checkpoint refers to agent {peer}'s map version {version} as held "
                    f"beside it, and it holds {'none' if msg is None else msg.version}"
                )
            state = {"theta": msg.theta, "counters": msg.counters}
        counters = state["counters"].to(self.problem.theta.device, copy=True)
        return MapMessage(peer, version, self._own(state["theta"]), counters)


def message_state(msg: MapMessage, held: Held | None = None) -> dict:
    """A received message for a checkpoint: {"version", "theta", "counters"} (copies; the sender is the key), or
    {"version", "held": True} when ``held`` gives the same map."""
    same = held(msg.sender) if held is not None else None
    if (
        same is not None
        and same.version == msg.version
        and torch.equal(same.theta.cpu(), msg.theta.cpu())
        and torch.equal(same.counters.cpu(), msg.counters.cpu())
    ):
        return {"version": msg.version, "held": True}
    return {"version": msg.version, "theta": msg.theta.clone(), "counters": msg.counters.clone()}
