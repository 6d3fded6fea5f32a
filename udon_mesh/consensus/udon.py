"""UDON (paper Sec. IV-C, Algorithm 1): one dual per edge, uncertainty-weighted consensus; silent edges anchored.

Choices, checked against the authors' code (labicon/UDON ``main.py``, ``edge_based: True``, ``AUQ_CADMM``):

* Update order: the maps are exchanged first, then the dual update Eq. (6) uses Theta_i^t (the agent's map at
  the start of the round, the one it just sent) and the Theta_j^t just received, then B primal steps. This
  is Algorithm 1 and also what the code does (``theta_i_k`` is taken before the primal loop), so the
  "Theta^{t+1}" written in Eq. (6) means the exchanged maps.
* rho and the weights: the code scales the weights of Eq. (5) into [rho/1000, rho] and uses them *in place
  of* rho * W in Eqs. (6) and (7): the dual step is 2 W_ij (W_ij + W_ji)^-1 W_ji (Theta_i - Theta_j) and the
  penalty ||.||^2_{W_ij}, without a further factor rho. Read literally with weights of size rho, Eqs. (6), (7)
  would be O(rho^2) = 1e-8 and the consensus inert; we follow the code (``ConsensusConfig`` beta_l, beta_u are
  absolute weights, defaulting to rho/1000, rho).
* Weights are computed once per round from u_i^t and the u_j^t in the message, and held for the B steps
  (W^t in Eqs. 6, 7). The code recomputes W for every primal step from its live counters, which grow during
  the B steps, and its in-process driver hands u_j over by reference, so a peer that already stepped this
  round shows u_j^{t+1}; we do neither.
* The code adds 1e-8 to W_ij + W_ji; our weights are clamped to >= beta_l > 0, so no epsilon is needed.
* The two ends of an edge do not step on the same pair of maps, here as in the authors' sequential driver: in the
  simulator agent 0 runs round t before agent 1, so agent 0 pairs Theta_0^t with Theta_1^(t-1) and agent 1 pairs
  Theta_1^t with Theta_0^t (the daemons' rounds interleave the same way in time). The steps then do not cancel:
  p_(0,1) + p_(1,0) sums agent 1's own moves, 2 C (Theta_1 - Theta_1^0), and levels off (bench_recovery's team in
  the simulator, ``benchmarks/bench_sim_cut.py --end 400``: |p_(i,j) + p_(j,i)| = 0.0027-0.0028 against |p_(i,j)|
  = 0.0075-0.0099; ``edge_dual_balance`` below, in ``udon sim``'s metrics.json). At 90 % success the ends also
  step in different rounds and the sum outgrows the duals (0.0081-0.0083 against 0.0059-0.0069, the maps' norm 206
  against 80), which swells the surfaces; with ``udon sim --symmetric-links`` both ends of an edge hear each other
  in the same rounds and "drop" at 90 % is as good as at 100 % (README, "Between 1 % and 100 %"). Making the pairs
  cancel was tried and not kept: the lower id mirrored the higher id's pair one round later (its own map at the
  version the peer acked, from the sender's history) and the sums were 0 to 1e-9, but the duals grew twentyfold in
  400 rounds and the surfaces swelled (artifacts 3.2-4.8 cm, completion 75.9-77.8 %, against 2.7 cm and 78.5-78.9
  % as here): the follower's dual acts a round late. What the sum does as kept: the agent that runs first carries
  an extra 2 C (Theta_j - Theta_j^0) in its dual, near consensus a pull towards the initial map of weight ~C <=
  rho. ``udon sim --schedule synchronous`` makes both ends step on the same two maps (the sums then cancel); with
  it a cut costs our anchor 0.15 points instead of 0.6-1.1, and unmatched steps at 90 % (independent links) make
  both anchor and a frozen-dual rule run away (README, "Matched steps in the simulator").
* ``ConsensusConfig.matched_steps`` (off by default; the paper and the authors' driver have no such thing) makes
  each Eq. (6) step tentative: the agent remembers it by the pair (own version, peer version) and after every
  round tells each peer which pairs it stepped on (:class:`StepRecord`, a signed "steps" message); a tentative
  step the peer's record also names is kept, one whose peer version the record shows final and unnamed is
  subtracted again, and one no record resolves within STEP_WINDOW rounds too. Both ends keep exactly the steps
  both took, so p_(i,j) + p_(j,i) = 0 whatever the links lose (the steps of the last rounds aside, until their
  records arrive). It needs both ends to step on the same two maps, i.e. rounds on a common clock: the
  simulator's ``schedule = "synchronous"`` or the daemons' ``[daemon] schedule = "synchronous"``; on unaligned
  rounds nearly every step would be undone.

Silent edges (``ConsensusConfig.silent_edges``). ``"drop"`` is the paper: Eq. (7) sums over the peers heard
this round only (``udon bench`` runs it). ``"anchor"``, our default and not the paper's: an edge not heard this
round keeps its quadratic term, built as Eq. (7) writes it from Theta_i^t, u_i^t and the peer's *last received*
map and counters, and its dual stays frozen, as in the paper. In a round where some edge is silent the live
edges' duals are frozen and left out too, so that round's Eq. (7) is the weighted penalty towards the peers'
(fresh or last) maps alone: at a consensus point the duals balance the local gradient only as a set
(grad L_i + sum_j p_(i,j) = 0), so the live ones alone push the map off that point; and a live dual that kept
its Eq. (6) steps while out of the objective would sum up the disagreement with nothing pushing back, and hit
the map at once when the silent edge comes back. When every edge is heard every round "anchor" is "drop"
exactly.
Why: under "drop" an agent whose edge is silent for long (a partition, a crashed peer, or just 99 % loss)
trains on its own data alone where it knew the scene from that peer, and its map there degrades. Keeping
frozen duals in the objective was measured worse: the silent edges' with the live ones stepping (edge-based
asynchronous ADMM) runs away, a dual caught mid-oscillation pushing with constant force against a quadratic of
weight at most rho; all of them frozen inflates the surfaces (more artifacts). Figures: README, "UDON's silent
edges".
"""

from __future__ import annotations

import secrets
from collections.abc import Mapping
from types import MappingProxyType
from typing import NamedTuple

import torch

from udon_mesh.consensus.base import ConsensusAgent, QuadraticTerm, message_state, sum_diagonals
from udon_mesh.consensus.config import ConsensusConfig
from udon_mesh.consensus.messages import STEP_WINDOW, MapMessage, StepRecord
from udon_mesh.consensus.weights import uncertainty_weights
from udon_mesh.errors import UdonError
from udon_mesh.optim.problem import LocalProblem


class WeightedEdge(NamedTuple):
    """The per-edge quantities of Eqs. (6), (7) for edge (i, j) at the start of a round (all [P, F])."""

    weight: torch.Tensor  # W_ij, Eq. (5)
    coupling: torch.Tensor  # W_ij (W_ij + W_ji)^-1 W_ji
    diff: torch.Tensor  # Theta_i^t - Theta_j^t
    target: torch.Tensor  # (W_ij + W_ji)^-1 (W_ij Theta_i^t + W_ji Theta_j^t), the Eq. (7) target


def weighted_edge(
    theta_i: torch.Tensor, u_i: torch.Tensor, msg: MapMessage, beta_l: float, beta_u: float
) -> WeightedEdge:
    """Weights (Eq. 5) and the derived edge quantities from agent i's map/counters and j's message.

    The dual step of Eq. (6) is then ``2 * coupling * diff``.
    """
    w_ij, w_ji = uncertainty_weights(u_i, msg.counters, beta_l, beta_u)  # [P, F] each
    diff = theta_i - msg.theta  # [P, F]
    share_j = w_ji.div_(w_ij + w_ji)  # W_ji (W_ij + W_ji)^-1, in (0, 1); reuses w_ji's storage
    target = torch.addcmul(theta_i, share_j, diff, value=-1.0)  # Theta_i - share_j (Theta_i - Theta_j)
    coupling = share_j.mul_(w_ij)  # reuses the storage again
    return WeightedEdge(w_ij, coupling, diff, target)


class UdonAgent(ConsensusAgent):
    """UDON: dual p_(i,j) per edge keyed by peer id (Eq. 6), primal Eq. (7) over the peers heard this round.

    With ``silent_edges="anchor"`` (the default) Eq. (7) also holds the quadratic terms of the silent edges.

    A silent edge's dual is left untouched (bit-exactly) and out of the primal objective; a dual is created at
    zero on first contact (Algorithm 1 initialises all at 0). A silent edge's quadratic term is left out too with
    ``silent_edges="drop"`` (the paper), and built from the peer's last received message with ``"anchor"``,
    which then also freezes the live edges' duals and leaves them out of that round (see the module docstring).
    """

    name = "udon"

    def __init__(self, agent_id: int, problem: LocalProblem, cfg: ConsensusConfig) -> None:
        super().__init__(agent_id, problem, cfg)
        self._duals: dict[int, torch.Tensor] = {}  # p_(i,j) [P, F] per peer j
        self._last: dict[int, MapMessage] = {}  # "anchor": the last message received from each peer
        # matched_steps: peer -> (own version, peer version) -> the Eq. (6) step added to p_(i,j), until the peer's
        # StepRecord confirms it (it took the same step) or shows it did not (the step is subtracted again)
        self._tentative: dict[int, dict[tuple[int, int], torch.Tensor]] = {}
        self._taken: dict[int, list[tuple[int, int]]] = {}  # matched_steps: (own, peer version) of steps taken
        self._record_round: dict[int, int] = {}  # matched_steps: the newest StepRecord.round seen per peer
        self._resolved = {"kept": 0, "undone": 0}  # matched_steps: tentative steps resolved so far (this process)
        # matched_steps, the duals' "life": a random id drawn when this agent's duals start from zero (a new agent,
        # or a resume that lost steps). A peer that sees a new life zeroes its own dual for us too, and we step on
        # an edge only once the peer's record shows it adopted our current life (so both ends start together).
        self._life = new_life()
        self._peer_life: dict[int, int] = {}  # the life of each peer our dual for it counts from
        self._counted_from: dict[int, int] = {}  # per peer, the life of ours its dual for us counts from (its record)

    @property
    def duals(self) -> Mapping[int, torch.Tensor]:
        """Read-only view of the per-edge duals p_(i,j), keyed by peer id."""
        return MappingProxyType(self._duals)

    def _begin_round(self, inbox: dict[int, MapMessage]) -> QuadraticTerm | None:
        edges = inbox  # peer -> the message its edge's terms are built from, ascending peer id
        if self.cfg.silent_edges == "anchor":
            self._last.update(inbox)
            edges = dict(sorted(self._last.items()))
        if not edges:
            return None
        if self.cfg.matched_steps:
            self._expire()
        beta_l, beta_u = self.cfg.weight_bounds
        theta = self.problem.theta.detach()  # Theta_i^t; read before the primal steps change it
        counters = self.problem.counters  # u_i^t
        every_edge_heard = all(peer in inbox for peer in edges)  # always so under "drop"
        duals, targets = [], []
        for peer, msg in edges.items():
            edge = weighted_edge(theta, counters, msg, beta_l, beta_u)
            dual = self._duals.get(peer)
            if dual is None:
                dual = self._duals[peer] = torch.zeros_like(theta)
            if every_edge_heard:  # Eq. (6), and the dual enters Eq. (7); else every dual stays frozen and out
                if not self.cfg.matched_steps:
                    dual.addcmul_(edge.coupling, edge.diff, value=2.0)
                elif self._counted_from.get(peer) == self._life:  # else no step the peer would keep
                    step = edge.coupling.mul_(edge.diff).mul_(2.0)  # reuses the coupling's storage
                    dual.add_(step)
                    self._tentative.setdefault(peer, {})[(self._round, msg.version)] = step
                    self._taken.setdefault(peer, []).append((self._round, msg.version))
                duals.append(dual)
            targets.append((edge.weight, edge.target))
        return QuadraticTerm.from_targets(sum_diagonals(duals) if duals else None, targets)  # Eq. (7)

    # -- matched steps ----------------------------------------------------------------------------------------
    def step_record(self, peer: int) -> StepRecord | None:
        """With matched_steps: the steps taken on the edge to ``peer`` in the last STEP_WINDOW rounds."""
        if not self.cfg.matched_steps:
            return None
        since = self._round - STEP_WINDOW
        pairs = tuple(p for p in self._taken.get(int(peer), ()) if p[0] >= since)
        return StepRecord(self.agent_id, self._round, pairs, self._life, self._peer_life.get(int(peer), 0))

    def receive_steps(self, peer: int, record: StepRecord) -> None:
        """Keep each tentative step on the edge to ``peer`` that ``record`` shows the peer took too (same pair of
        versions); subtract each one for whose peer version the record is final and shows no such step."""
        peer = int(peer)
        if not self.cfg.matched_steps:
            return
        if record.sender != peer:
            raise UdonError(f"agent {self.agent_id}: step record from peer {peer} claims sender {record.sender}")
        if record.life != self._peer_life.get(peer):  # the peer's duals start afresh (or first contact): so do ours
            if peer in self._duals:
                self._duals[peer].zero_()
            self._tentative[peer], self._taken[peer] = {}, []
            self._peer_life[peer] = record.life
            self._record_round.pop(peer, None)
        self._counted_from[peer] = record.peer_life
        if record.round <= self._record_round.get(peer, -1):
            return  # not newer than one already taken
        self._record_round[peer] = record.round
        theirs = set(record.pairs)  # (peer version, own version)
        pending = self._tentative.get(peer, {})
        for (own, theirs_v), step in list(pending.items()):
            if (theirs_v, own) in theirs:
                del pending[(own, theirs_v)]  # both ends took it: final
                self._resolved["kept"] += 1
            elif theirs_v < record.round:  # the peer's round theirs_v is over and it did not take this step
                self._duals[peer].sub_(step)
                del pending[(own, theirs_v)]
                self._resolved["undone"] += 1

    def restart_duals(self) -> None:
        """Start every dual afresh under a new life (a resume from a checkpoint older than steps the peers may have
        confirmed: they zero their duals for us when our next record shows the new life, and we step again on an
        edge once that peer's record shows it did)."""
        if not self.cfg.matched_steps:
            return
        for dual in self._duals.values():
            dual.zero_()
        self._tentative, self._taken = {}, {}
        self._life = new_life()  # no peer counts from it yet

    def step_counts(self) -> dict[str, int] | None:
        """With matched_steps: tentative steps kept and undone so far (this process) and still pending."""
        if not self.cfg.matched_steps:
            return None
        return {**self._resolved, "pending": sum(len(p) for p in self._tentative.values())}

    def _expire(self) -> None:
        """Undo tentative steps older than STEP_WINDOW rounds (no record resolved them); forget old pairs."""
        since = self._round - STEP_WINDOW
        for peer, pending in self._tentative.items():
            for key in [k for k in pending if k[0] < since]:
                self._duals[peer].sub_(pending.pop(key))
                self._resolved["undone"] += 1
        for peer, taken in self._taken.items():
            self._taken[peer] = [p for p in taken if p[0] >= since]

    def _dual_norm(self) -> float:
        return float(sum(float(torch.linalg.vector_norm(p)) ** 2 for p in self._duals.values()) ** 0.5)

    def _algorithm_state(self) -> dict:
        return {"duals": {peer: p.clone() for peer, p in self._duals.items()},
                "last": {peer: message_state(m) for peer, m in self._last.items()},
                "tentative": {peer: [[own, theirs, step.clone()] for (own, theirs), step in pending.items()]
                              for peer, pending in self._tentative.items()},
                "taken": {peer: [list(p) for p in taken] for peer, taken in self._taken.items()},
                "record_round": dict(self._record_round), "life": self._life,
                "peer_life": dict(self._peer_life), "counted_from": dict(self._counted_from)}

    def _load_algorithm_state(self, state: dict) -> None:
        self._duals = {int(peer): self._own(p) for peer, p in state["duals"].items()}
        last = state.get("last", {}) if self.cfg.silent_edges == "anchor" else {}  # drop keeps none
        self._last = {int(peer): self._own_message(int(peer), m) for peer, m in last.items()}
        self._tentative = {int(peer): {(int(own), int(theirs)): self._own(step) for own, theirs, step in pending}
                           for peer, pending in state.get("tentative", {}).items()}
        self._taken = {int(peer): [(int(a), int(b)) for a, b in taken] for peer, taken in state.get("taken", {}).items()}
        self._record_round = {int(peer): int(r) for peer, r in state.get("record_round", {}).items()}
        self._life = int(state.get("life", self._life))
        self._peer_life = {int(peer): int(v) for peer, v in state.get("peer_life", {}).items()}
        self._counted_from = {int(peer): int(v) for peer, v in state.get("counted_from", {}).items()}


def new_life() -> int:
    """A random id in [1, 2^62) for a start of an agent's duals (matched steps; 0 means "none")."""
    return secrets.randbelow(2**62 - 1) + 1


def edge_dual_balance(duals: Mapping[int, Mapping[int, torch.Tensor]]) -> list[dict]:
    """How far each edge's two duals are from cancelling: ``duals`` is agent -> peer -> p_(agent, peer) [P, F].

    Returns one row per edge (i < j) whose two ends both hold a dual: {"edge": [i, j], "norm_ij", "norm_ji",
    "norm_sum"} with the L2 norms of p_(i,j), p_(j,i) and p_(i,j) + p_(j,i) (0 when the two steps always matched:
    see the module docstring).
    """
    rows = []
    for i in sorted(duals):
        for j in sorted(duals[i]):
            if i < j and i in duals.get(j, {}):
                p_ij, p_ji = duals[i][j], duals[j][i]
                rows.append({"edge": [i, j], "norm_ij": float(torch.linalg.vector_norm(p_ij)),
                             "norm_ji": float(torch.linalg.vector_norm(p_ji)),
                             "norm_sum": float(torch.linalg.vector_norm(p_ij + p_ji))})
    return rows
