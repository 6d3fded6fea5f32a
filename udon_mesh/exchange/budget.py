"""Which owed entries fill a map message's byte budget: the most useful to the receiver first (no I/O).

A peer is owed every entry where our map differs from what it holds (``MapSender.owed``). With a budget, whole
rows of the [P, F] map go (their F entries share an index gap and a counter in the payload), in order of the sum
of their owed entries' priorities, until the encoded message would exceed it; the rest stay owed and go later
(error feedback), so on a link that delivers, the peer's copy reaches our map. Priority of entry e:

    |c_new,e - c_old,e| * v_e,   c = s theta_ours + (1 - s) theta_j,   s = W_ij / (W_ij + W_ji)   (Eqs. 5, 7)

i.e. how far the peer's Eq. (7) target for our edge moves when it takes the entry, integrated over the scene:
c_old from the value ``held`` and counter the peer holds of ours (its acks), c_new from our map and counters now,
theta_j the peer's own map as we hold it (the initial map before we heard it), W_ji from its counters u_j. Large
where we are certain and it is not, where its copy is far from ours, where our counters moved its weighting
(an entry owed for its counter only), and where one entry shapes much of the field. v_e is the share of the scene
entry e covers, 1 / (rows of its level), scaled to 1 at the coarsest: a dense level's row is one grid vertex of a
cell, a hashed level's row is shared by the vertices of V / T. Methods without uncertainty weights (C-ADMM,
MACIM) have s = 1: the priority is |theta_e - held_e| * v_e.

A ranking of a peer's rows (:class:`Ranking`, the best rows of :func:`row_priorities`) serves its next messages
while neither side heard the other (no ack changed what the peer holds, no new map of it arrived) for up to
RANKED_MESSAGES messages (the caller's choice, ``PeerProtocol``): only our own map moved meanwhile, and the rows
ranked highest are still owed. :func:`fill` sizes each message from the last one's bytes per entry.

The whole-map passes (:func:`row_priorities`, :func:`priority`, :func:`top`, :func:`kth_largest`) have a
``backend`` (BACKENDS): numpy and torch are the reference, ``"cpp"`` the same float32 arithmetic in one pass each
(budget_cpu.cpp, compiled on first use; ``row_priorities`` finds the owed entries, their priorities and the rows'
sums in a single pass over the map), ``"auto"`` the kernel where it builds. Both pick the same entries.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

import numpy as np
import torch

from transport.codec import MapSender, Owed
from transport.codec.maps import rows_of
from udon_common.jit import PYBIND_KERNEL_HEADER, JitExtension
from udon_mesh.consensus.weights import scale_of_range, uncertainty_weights

BACKENDS = ("auto", "cpp", "numpy")  # of priority / top / kth_largest: "cpp" = budget_cpu.cpp (same bits)
_KERNEL = JitExtension(
    "udon_budget_cpu",
    Path(__file__).with_name("budget_cpu.cpp"),
    ["-O3", "-ffp-contract=off", "-fno-trapping-math"],  # float32 rounding as torch's; no FP traps assumed
    [],
    what="budget kernel",
    hint="check the compiler; budgets are filled with numpy meanwhile (slower, the same entries)",
    compile_seconds=10,
    headers=(PYBIND_KERNEL_HEADER,),
)
_EMPTY_I32, _EMPTY_F32 = np.empty(0, np.int32), np.empty(0, np.float32)  # "none given" for the kernel

SAMPLES = 1 << 12  # priorities kth_largest's guess is taken from (a partition of 2^16 took 0.8 ms)
MAX_TRIES = 6  # encodes per message to land under the budget (the first guess usually does)
FILL_AIM = 0.98  # of the budget: the size each try of ``fill`` aims at ...
FILL_ENOUGH = 0.95  # ... and a message that fits and is at least this full is taken
RANKED_MESSAGES = 4  # messages one ranking of a peer's rows serves while neither side's copy of the other changed
CANDIDATES = 2.0  # rows a kept ranking holds: this many times what the peer's budget took at the last message
RATE_SHARE = 0.8  # of a link's rate x round time: the budget derived from a link's rate leaves room for acks
BEHIND_CUT = 0.7  # a measured budget that still falls behind shrinks at least by this factor
GROWTH = 1.25  # ... and grows by this per message while its edge keeps up (so it finds a faster link again)


@dataclass(frozen=True)
class Weights:
    """The Eq. (5) weight range of a method that weighs by uncertainty (ConsensusConfig.weight_bounds)."""

    beta_l: float
    beta_u: float


def edge_budget(explicit: int | None, rate_bytes_per_s: float | None, round_s: float) -> int | None:
    """An edge's bytes per map message: the configured one, else what its declared rate carries in a round
    (``RATE_SHARE`` of rate x ``round_s``), else None (unlimited)."""
    if explicit is not None:
        return int(explicit)
    if rate_bytes_per_s is not None and round_s > 0:
        return int(RATE_SHARE * rate_bytes_per_s * round_s)
    return None


@dataclass
class MeasuredBudget:
    """The budget of one edge without a declared budget or rate, from what the edge carries (the daemons' links).

    None (unlimited) while the edge keeps up with our maps. Once a newer map had to replace one still waiting for
    the link (``superseded`` went up), RATE_SHARE of the rate the receiver confirmed times the round time (at
    most BEHIND_CUT of the budget that fell behind); then GROWTH per message while the edge keeps up, unlimited
    again beyond ``ceiling``. Never below ``floor`` (the smallest map message). One call of :meth:`next` per
    message made for the edge; no I/O."""

    floor: int
    ceiling: int
    bytes: int | None = None  # the current budget (None: unlimited)
    superseded: int = 0  # the edge's count of replaced maps at the last call

    def next(self, superseded: int, rate_bytes_per_s: float, round_s: float) -> int | None:
        """The budget of the next message, given the edge's replaced maps so far and its confirmed rate."""
        behind, self.superseded = superseded > self.superseded, superseded
        if behind and rate_bytes_per_s > 0:
            fits = int(RATE_SHARE * rate_bytes_per_s * round_s)
            self.bytes = max(self.floor, fits if self.bytes is None else min(fits, int(BEHIND_CUT * self.bytes)))
        elif self.bytes is not None and not behind:
            grown = int(self.bytes * GROWTH) + 1
            self.bytes = None if grown > self.ceiling else grown
        return self.bytes


def entry_volumes(level_rows: Sequence[int], features: int) -> np.ndarray:
    """v_e of every entry (float32 [P * F]): 1 / (rows of its level), 1 at the level with the fewest rows."""
    rows = np.asarray(level_rows, np.int64)
    if rows.ndim != 1 or rows.size == 0 or (rows < 1).any() or features < 1:
        raise ValueError(f"level rows must be positive counts and features >= 1, got {list(rows)} and {features}")
    return np.repeat((rows.min() / rows).astype(np.float32), rows * features)


@dataclass(frozen=True)
class PeerView:
    """What the sender knows of one peer, for the Eq. (7) target it builds from our map (all [P * F])."""

    ours: np.ndarray  # int32: our counters u_i now
    theta: np.ndarray  # float32: our map now (as receivers rebuild it)
    held: np.ndarray  # int32: our counters as the peer holds them (its acks)
    theirs: np.ndarray | None  # int32: the peer's counters u_j as we hold them; None: not heard (it observed nothing)
    peer_theta: np.ndarray  # float32: the peer's map as we hold it (the initial map before we heard it)
    # (lowest, highest) of held + theirs (Eq. 5's extremes as the peer holds our counters; counter_span), when the
    # caller keeps it between an ack and a map of the peer; None: computed here
    held_span: tuple[float, float] | None = None


def priority(
    owed: Owed,
    weights: Weights | None,
    view: PeerView | None = None,
    volume: np.ndarray | None = None,
    backend: str = "auto",
) -> np.ndarray:
    """float32 [K] priority of the owed entries (module docstring): ``|c_new - c_old| * v_e``, how far the peer's
    Eq. (7) target for our edge moves when it takes the entry; without ``weights`` (share 1) that is the distance.
    ``view``: needed with ``weights``; ``volume``: v_e [P * F] (:func:`entry_volumes`; None: 1 everywhere);
    ``backend``: BACKENDS."""
    if owed.distance is None or owed.held is None:
        raise ValueError("a priority needs the owed entries' distances: owed(peer, distance=True)")
    if weights is not None and view is None:
        raise ValueError("a priority with uncertainty weights needs the PeerView of the peer")
    kernel = budget_kernel(backend)
    if kernel is not None and owed.idx.size:
        return _kernel_priority(kernel, owed, weights, view, volume)
    if weights is None:
        return owed.distance if volume is None else owed.distance * volume[owed.idx]
    assert view is not None
    u_j = (
        torch.zeros(view.ours.size, dtype=torch.int32)
        if view.theirs is None
        else torch.from_numpy(np.array(view.theirs))
    )
    idx = owed.idx
    s_new, s_old = (_share(u, u_j, weights)[idx] for u in (view.ours, view.held))  # [K] each
    t_j = view.peer_theta[idx]  # [K]
    prio = np.abs(s_new * (view.theta[idx] - t_j) - s_old * (owed.held - t_j))
    return prio if volume is None else prio * volume[idx]


def _share(u_i: np.ndarray, u_j: torch.Tensor, weights: Weights) -> np.ndarray:
    """float32 [P * F]: W_ij / (W_ij + W_ji) of Eq. (5) (whole-map passes, then the caller's one gather)."""
    w_ij, w_ji = uncertainty_weights(torch.from_numpy(np.array(u_i)), u_j, weights.beta_l, weights.beta_u)
    return (w_ij / (w_ij + w_ji)).numpy()


def _kernel_priority(
    kernel: ModuleType, owed: Owed, weights: Weights | None, view: PeerView | None, volume: np.ndarray | None
) -> np.ndarray:
    """:func:`priority` in budget_cpu.cpp: the scales of Eq. (5) from two spans, then one pass over the owed."""
    prio = np.empty(owed.idx.size, np.float32)
    if weights is None or view is None:
        none = (_EMPTY_I32, _EMPTY_F32, _EMPTY_I32, _EMPTY_I32, _EMPTY_F32, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        kernel.priority_of(
            owed.idx, owed.distance, owed.held, _EMPTY_F32 if volume is None else volume, False, *none, prio
        )
        return prio
    theirs, scales = _eq5_scales(kernel, weights, view)
    kernel.priority_of(
        owed.idx,
        owed.distance,
        owed.held,
        _EMPTY_F32 if volume is None else volume,
        True,
        view.ours,
        view.theta,
        view.held,
        theirs,
        view.peer_theta,
        *scales,
        prio,
    )
    return prio


def _eq5_scales(kernel: ModuleType, weights: Weights, view: PeerView) -> tuple[np.ndarray, tuple[float, ...]]:
    """The peer's counters for the kernel (empty: not heard) and Eq. (5)'s scales of our counters now and as the
    peer holds them, from the two spans: (eps_new, zeta_new, eps_old, zeta_old, beta_l, beta_u)."""
    theirs = _EMPTY_I32 if view.theirs is None else view.theirs
    spans = kernel.span(view.ours, theirs), view.held_span or kernel.span(view.held, theirs)
    new, old = (scale_of_range(*span, weights.beta_l, weights.beta_u) for span in spans)
    return theirs, (*new, *old, weights.beta_l, weights.beta_u)


def counter_span(ours: np.ndarray, theirs: np.ndarray | None, backend: str = "auto") -> tuple[float, float] | None:
    """(lowest, highest) of ``ours + theirs`` (int32 [P * F] each; None: not heard, 0) as budget_cpu.cpp's span,
    for a caller to keep in ``PeerView.held_span``; None where the kernel is not built (the numpy path computes its
    own)."""
    kernel = budget_kernel(backend)
    return None if kernel is None else kernel.span(ours, _EMPTY_I32 if theirs is None else theirs)


def row_priorities(
    sender: MapSender,
    peer: int,
    weights: Weights | None,
    view: PeerView | None = None,
    volume: np.ndarray | None = None,
    backend: str = "auto",
) -> tuple[np.ndarray, np.ndarray, int]:
    """The rows holding an entry ``peer`` is owed (sorted int64 [R]), each row's priority (float32 [R]: the sum of
    its owed entries' :func:`priority`, in index order, as ``rows_of``) and how many entries it is owed. One pass
    over the map in budget_cpu.cpp for lattice values, else ``owed`` -> ``priority`` -> ``rows_of`` (the reference,
    same bits)."""
    if weights is not None and view is None:
        raise ValueError("a priority with uncertainty weights needs the PeerView of the peer")
    kernel = budget_kernel(backend)
    state = sender.owed_state(peer)
    if kernel is None or state.step is None:
        owed = sender.owed(peer)
        rows, rprio = rows_of(owed.idx, sender.features, priority(owed, weights, view, volume, backend), backend)
        assert rprio is not None
        return rows, rprio, int(owed.idx.size)
    n = sender.size // sender.features
    rows, sums = np.empty(n, np.int64), np.empty(n, np.float32)
    if weights is not None and view is not None:
        theirs, scales = _eq5_scales(kernel, weights, view)
        counters = (view.ours, theirs, view.peer_theta, *scales)
    else:
        counters = (_EMPTY_I32, _EMPTY_I32, _EMPTY_F32, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    arrays = (state.values, state.counts, state.shadow_values, state.shadow_counts, state.unsure, state.theta0)
    r, k = kernel.row_priorities(
        *arrays, state.step, state.counter_step, sender.features, _EMPTY_F32 if volume is None else volume,
        weights is not None, *counters, rows, sums,
    )  # fmt: skip
    return rows[:r], sums[:r], int(k)


@dataclass(frozen=True)
class Ranking:
    """The best of the rows a peer is owed (sorted int64 [C]) and their priorities (float32 [C]), from
    :func:`row_priorities`: every row whose priority reaches the ``keep``-th largest (:func:`best_rows`), so the top
    k of them, k <= keep, are the top k of all. ``owed``: entries the peer was owed when it was ranked; ``ranked``:
    the rows ranked (C of them kept)."""

    rows: np.ndarray
    prio: np.ndarray
    owed: int
    ranked: int


def best_rows(rows: np.ndarray, prio: np.ndarray, owed: int, keep: int, backend: str = "auto") -> Ranking:
    """The :class:`Ranking` of ``rows`` (sorted) with priorities ``prio`` that keeps at least ``keep`` of them:
    all those at or above the ``keep``-th largest priority (ties included)."""
    if keep >= rows.size:
        return Ranking(rows, prio, owed, rows.size)
    cut = kth_largest(prio, max(keep, 1), backend=backend)
    kernel = budget_kernel(backend)
    if kernel is None:
        chosen = prio >= cut
        return Ranking(rows[chosen], prio[chosen], owed, rows.size)
    out_rows, out_prio = np.empty_like(rows), np.empty_like(prio)
    m = kernel.at_least(rows, prio, cut, out_rows, out_prio)
    return Ranking(out_rows[:m].copy(), out_prio[:m].copy(), owed, rows.size)


def fill(sender: MapSender, peer: int, rows: np.ndarray, rprio: np.ndarray, budget: int, guess: float) -> bytes:
    """The map message for ``peer`` from the ``rows`` holding an entry it is owed (sorted) and their priorities
    (:func:`row_priorities`): the highest-priority rows whose message fits ``budget`` bytes, as many as a few
    encodes find (a message without a budget is ``sender.encode(peer)``: every owed row). ``guess``: bytes per
    entry of the peer's last message (the first size tried aims at FILL_AIM of the budget with it); each further
    try aims there along the line through the last two sizes (through the first size and zero before)."""
    features = sender.features
    n = rows.size
    if n == 0:
        return sender.encode(peer, rows)
    aim = FILL_AIM * budget
    fits, over, best = 0, n + 1, None  # most rows known to fit, fewest known not to
    k = max(1, min(n, int(aim / (features * max(guess, 1e-3)))))
    tried: list[tuple[int, int]] = []  # (rows, bytes) of each encode
    for attempt in range(MAX_TRIES + 64):
        data = sender.encode(peer, top(rows, rprio, k))
        tried.append((k, len(data)))
        if len(data) <= budget:
            fits, best = k, data
            if k == n or len(data) > FILL_ENOUGH * budget or attempt >= MAX_TRIES:
                break
        else:
            over = k
        k = _next_rows(tried, aim) if attempt < MAX_TRIES else (fits + over) // 2  # then bisect
        k = min(max(k, fits + 1), over - 1, n)
        if k <= fits:  # no row count left between one that fits and one that does not
            break
    if best is None or sender.last_entries != features * fits:  # the last encode was not the one kept: again
        best = sender.encode(peer, top(rows, rprio, fits))
    return best


def _next_rows(tried: list[tuple[int, int]], aim: float) -> int:
    """The row count whose message would be ``aim`` bytes, on the line through the last two (rows, bytes) tried
    (through the origin and the one tried so far)."""
    k2, b2 = tried[-1]
    k1, b1 = tried[-2] if len(tried) > 1 and tried[-2][0] != k2 else (0, 0)
    slope = (b2 - b1) / (k2 - k1)
    return int(k2 + (aim - b2) / slope) if slope > 0 else k2 // 2


def top(idx: np.ndarray, prio: np.ndarray | None, k: int, backend: str = "auto") -> np.ndarray:
    """The ``k`` entries of ``idx`` (sorted) with the highest priority, ties broken by the lower index, sorted by
    index: everything above the k-th largest priority, then the first of the entries equal to it."""
    n = idx.size
    if k >= n:
        return idx
    if prio is None:
        return idx[:k]
    if k <= 0:
        return idx[:0]
    kernel = budget_kernel(backend)
    if kernel is not None:  # the same, in one call
        out = np.empty(k, np.int64)
        kernel.top(idx.astype(np.int64, copy=False), prio, k, SAMPLES, out)
        return out
    kth, above = _kth_and_above(prio, k, SAMPLES, "numpy")
    chosen = prio > kth  # fewer than k entries
    ties = np.flatnonzero(prio == kth)[: k - int(np.count_nonzero(chosen))]
    chosen[ties] = True
    return idx[chosen]


def kth_largest(prio: np.ndarray, k: int, samples: int = SAMPLES, backend: str = "auto") -> np.float32:
    """The k-th largest of ``prio`` (float32 [K], 1 <= k <= K), exactly. A guess from every K // ``samples``-th
    entry, a little below the true value, is checked with two comparisons: priorities take few distinct values
    (lattice steps times level volumes), so it is usually the answer; else the answer is among the few entries
    above it (one small partition), and only a guess above the answer costs a partition of them all. The kernel
    also guesses a little above the answer and counts both in one pass, so the partition it may need is of the few
    entries between the two."""
    return _kth_and_above(prio, k, samples, backend)[0]


def _kth_and_above(prio: np.ndarray, k: int, samples: int, backend: str) -> tuple[np.float32, int]:
    """:func:`kth_largest`, and how many priorities lie above it (known already when the guess is the answer)."""
    kernel = budget_kernel(backend)
    if kernel is not None:
        kth, above = kernel.kth_largest(prio, k, samples)
        return np.float32(kth), int(above)
    n = prio.size
    stride = max(1, n // samples)
    sample = prio[::stride]
    rank = min(sample.size - 1, int(1.05 * k / stride + 3 * np.sqrt(k / stride)))  # 0: the largest
    guess = np.partition(sample, sample.size - 1 - rank)[sample.size - 1 - rank]
    above, equal = int(np.count_nonzero(prio > guess)), int(np.count_nonzero(prio == guess))
    if above < k <= above + equal:
        return guess, above
    if above >= k:  # the guess is below the k-th largest: it is among the entries above the guess
        kth = np.partition(prio[prio > guess], above - k)[above - k]
    else:
        kth = np.partition(prio, n - k)[n - k]
    return kth, int(np.count_nonzero(prio > kth))


def budget_kernel(backend: str) -> ModuleType | None:
    """The compiled kernel for ``backend`` (BACKENDS), None for the numpy path; "cpp" raises KernelBuildError
    where it cannot be built, "auto" warns once and gives None."""
    return _KERNEL.for_backend(backend, BACKENDS, "budgets are filled with numpy")


def load_cpu_kernel() -> ModuleType:
    """The compiled budget kernel (built on first call per machine); raises KernelBuildError."""
    return _KERNEL.load()
