"""Consensus agents (UDON and baselines) on a small quadratic LocalProblem: Eqs. (1), (2), (5)-(7)."""

from __future__ import annotations

import io
import math

import pytest
import torch
from quadratic_problem import QuadraticProblem

from transport.messages import MapMessage
from udon_mesh.consensus.base import ConsensusAgent, QuadraticTerm
from udon_mesh.consensus.config import ConsensusConfig
from udon_mesh.consensus.factory import METHODS, make_agent
from udon_mesh.consensus.fusion import fuse_maps
from udon_mesh.consensus.udon import edge_dual_balance
from udon_mesh.consensus.weights import uncertainty_weights
from udon_mesh.errors import CheckpointError, ConfigError, UdonError

BL, BU = 0.1, 1.0  # a readable weight range for the hand computations


def run_rounds(agents: dict[int, ConsensusAgent], rounds: int, link=lambda r, i, j: True) -> list[dict]:
    """Synchronous driver: all agents send (i -> j where link(round, i, j)), then all step."""
    history = []
    for _ in range(rounds):
        r = next(iter(agents.values())).round
        sent = [(i, j, agents[i].make_message(j)) for i in agents for j in agents if i != j and link(r, i, j)]
        for i, j, msg in sent:
            agents[j].receive(i, msg)
        history.append({i: a.local_step() for i, a in agents.items()})
    return history


def team(method: str, targets, masks, inits, cfg: ConsensusConfig) -> dict[int, ConsensusAgent]:
    return {
        i: make_agent(method, i, QuadraticProblem(t, m, init), cfg)
        for i, (t, m, init) in enumerate(zip(targets, masks, inits))
    }


def assert_same_state(a, b) -> None:
    """Nested dicts of tensors and numbers are equal (tensors bit-exactly)."""
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for key in a:
            assert_same_state(a[key], b[key])
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, b)
    else:
        assert a == b


def theta(agent: ConsensusAgent) -> torch.Tensor:
    return agent.problem.theta.detach()


# -- Eq. (5) weights ---------------------------------------------------------------------------------
def test_weights_regular_case_by_hand():
    u_i = torch.tensor([[0, 2], [4, 1]], dtype=torch.int32)
    u_j = torch.tensor([[0, 1], [2, 7]], dtype=torch.int32)  # u_sum = 0, 3, 6, 8
    w_ij, w_ji = uncertainty_weights(u_i, u_j, BL, BU)
    eps = (BU - BL) / 8.0  # zeta = BL since min(u_sum) = 0
    assert w_ij.dtype == torch.float32 and w_ij.shape == (2, 2)
    assert torch.allclose(w_ij, torch.tensor([[BL, BL + 2 * eps], [BL + 4 * eps, BL + eps]]))
    assert torch.allclose(w_ji, torch.tensor([[BL, BL + eps], [BL + 2 * eps, BL + 7 * eps]]))


def test_weights_never_below_beta_l_when_min_sum_positive():
    u_i = torch.tensor([5, 0, 3], dtype=torch.int32)
    u_j = torch.tensor([0, 10, 4], dtype=torch.int32)  # u_sum = 5, 10, 7: zeta = BL - 5 eps
    w_ij, w_ji = uncertainty_weights(u_i, u_j, BL, BU)
    eps = (BU - BL) / 5.0
    assert torch.allclose(w_ij, torch.tensor([BL, BL, BL]))  # raw: BL, BL - 5 eps, BL - 2 eps
    assert torch.allclose(w_ji, torch.tensor([BL, BU, BL]))  # raw: BL - 5 eps, BL + 5 eps, BL - eps
    assert eps > 0


def test_weights_equal_counters_are_equal():
    u = torch.tensor([[1, 3], [0, 2]], dtype=torch.int32)  # u_sum = 2, 6, 0, 4
    w_ij, w_ji = uncertainty_weights(u, u.clone(), BL, BU)
    assert torch.equal(w_ij, w_ji)
    assert torch.allclose(w_ij, BL + (BU - BL) / 6.0 * u.float())


def test_weights_constant_sum_and_all_zero_are_finite():
    w_ij, w_ji = uncertainty_weights(torch.tensor([2, 0, 1]), torch.tensor([0, 2, 1]), BL, BU)  # u_sum = 2
    assert torch.allclose(w_ij, torch.tensor([BU, BL, (BL + BU) / 2]))
    assert torch.allclose(w_ji, torch.tensor([BL, BU, (BL + BU) / 2]))
    zero = torch.zeros(3, 2, dtype=torch.int32)
    w_ij, w_ji = uncertainty_weights(zero, zero, BL, BU)
    assert torch.equal(w_ij, torch.full((3, 2), BL)) and torch.equal(w_ji, w_ij)


def test_weights_stay_in_range_and_grow_with_counts():
    g = torch.Generator().manual_seed(0)
    u_i = torch.randint(0, 50, (400, 2), generator=g, dtype=torch.int32)
    u_j = torch.randint(3, 40, (400, 2), generator=g, dtype=torch.int32)
    lo, hi = ConsensusConfig().weight_bounds
    w_ij, w_ji = uncertainty_weights(u_i, u_j, lo, hi)
    for w in (w_ij, w_ji):
        assert float(w.min()) >= lo and float(w.max()) <= hi
    order = torch.argsort(u_i.flatten())
    assert bool((w_ij.flatten()[order].diff() >= 0).all())


def test_fuse_maps_is_the_eq7_target_and_the_mean_where_unobserved():
    g = torch.Generator().manual_seed(1)
    thetas = [torch.randn(6, 2, generator=g) for _ in range(3)]
    counters = [torch.randint(0, 9, (6, 2), generator=g, dtype=torch.int32) for _ in range(3)]
    w_ij, w_ji = uncertainty_weights(counters[0], counters[1], BL, BU)
    pair = fuse_maps(thetas[:2], counters[:2], BL, BU)
    assert torch.allclose(pair, (w_ij * thetas[0] + w_ji * thetas[1]) / (w_ij + w_ji))
    for u in counters:
        u[0] = 0  # row 0 observed by nobody
    fused = fuse_maps(thetas, counters, BL, BU)
    assert torch.allclose(fused[0], sum(thetas)[0] / 3)
    u_sum = sum(c.double() for c in counters)
    eps = (BU - BL) / float(u_sum.max() - u_sum.min())
    w = [(eps * c.double() + BL - eps * float(u_sum.min())).clamp(BL, BU) for c in counters]
    expect = sum(wk * t.double() for wk, t in zip(w, thetas)) / sum(w)
    assert torch.allclose(fused.double(), expect, atol=1e-6)


# -- Eq. (6) dual and Eq. (7) primal term ------------------------------------------------------------
def hand_edge(theta_i, u_i, theta_j, u_j):
    """Eqs. (5), (6), (7) for one edge, in float64 with Python arithmetic on small tensors."""
    u_sum = (u_i + u_j).double()
    eps = (BU - BL) / float(u_sum.max() - u_sum.min())
    zeta = BL - eps * float(u_sum.min())
    w_ij = (eps * u_i.double() + zeta).clamp(BL, BU)
    w_ji = (eps * u_j.double() + zeta).clamp(BL, BU)
    step = 2 * w_ij * w_ji / (w_ij + w_ji) * (theta_i.double() - theta_j.double())
    target = (w_ij * theta_i.double() + w_ji * theta_j.double()) / (w_ij + w_ji)
    return w_ij, step, target


def test_udon_dual_update_and_primal_terms_match_hand_computation():
    cfg = ConsensusConfig(rho=1.0, beta_l=BL, beta_u=BU, primal_steps=1)
    theta_0 = torch.tensor([[0.5, -1.0], [2.0, 0.0]])
    u_0 = torch.tensor([[3, 0], [1, 6]], dtype=torch.int32)
    problem = QuadraticProblem(torch.zeros(2, 2), torch.ones(2, 2), init=theta_0)
    problem.counters.copy_(u_0)
    agent = make_agent("udon", 0, problem, cfg)
    theta_1 = torch.tensor([[1.5, 1.0], [-2.0, 0.25]])
    u_1 = torch.tensor([[1, 4], [0, 2]], dtype=torch.int32)
    agent.receive(1, MapMessage(1, 0, theta_1, u_1))
    stats = agent.local_step()

    w, step, target = hand_edge(theta_0, u_0, theta_1, u_1)
    assert stats.heard == (1,) and stats.round == 0 and agent.round == 1
    assert torch.allclose(agent.duals[1].double(), step, rtol=1e-6)  # p starts at 0, Eq. (6)
    # the one primal step evaluates Eq. (7) at Theta_i^t
    assert stats.dual == pytest.approx(float((theta_0.double() * step).sum()), rel=1e-5)
    assert stats.l2 == pytest.approx(float((w * (theta_0.double() - target) ** 2).sum()), rel=1e-5)
    assert stats.dual_norm == pytest.approx(float(step.norm()), rel=1e-5)

    # second round: the dual accumulates, with the maps exchanged at the start of that round
    theta_0b, u_0b = theta(agent).clone(), problem.counters.clone()
    agent.receive(1, MapMessage(1, 1, theta_1 * 0.5, u_1 + 1))
    agent.local_step()
    _, step_b, _ = hand_edge(theta_0b, u_0b, theta_1 * 0.5, u_1 + 1)
    assert torch.allclose(agent.duals[1].double(), step + step_b, rtol=1e-5)


def test_consensus_gradient_equals_autograd_of_its_value():
    g = torch.Generator().manual_seed(2)
    shape = (7, 2)

    def rand(offset: float = 0.0) -> torch.Tensor:
        return torch.rand(shape, generator=g, dtype=torch.float64) + offset

    p = rand(-0.5)
    targets = [(rand(0.1), rand(-0.5)), (rand(0.1), rand(-0.5)), (0.3, rand(-0.5))]  # 0.3: a scalar weight
    x = torch.randn(shape, generator=g, dtype=torch.float64, requires_grad=True)
    for k in (1, 3):  # one peer (stored as is) and several (rewritten as ||Theta - m||^2_A + K)
        term = QuadraticTerm.from_targets(p, targets[:k])
        value = (x * p).sum() + sum((w * (x - c) ** 2).sum() for w, c in targets[:k])  # as written in Eq. (7)
        (auto,) = torch.autograd.grad(value, x)
        values, grad = term.value_and_grad(x.detach())
        assert values["dual"] + values["l2"] == pytest.approx(float(value.detach()), rel=1e-12)
        assert values["dual"] == pytest.approx(float((x.detach() * p).sum()), rel=1e-12)
        assert torch.allclose(grad, auto, rtol=1e-12, atol=1e-12)
        for _ in range(3):  # gradcheck-style: central differences of the term's own value
            v = torch.randn(shape, generator=g, dtype=torch.float64)
            h = 1e-6
            plus = sum(term.value_and_grad(x.detach() + h * v)[0].values())
            minus = sum(term.value_and_grad(x.detach() - h * v)[0].values())
            assert (plus - minus) / (2 * h) == pytest.approx(float((grad * v).sum()), rel=1e-6)


def test_udon_term_built_by_the_agent_is_eq7_over_heard_peers():
    cfg = ConsensusConfig(rho=1.0, beta_l=BL, beta_u=BU, primal_steps=1)
    g = torch.Generator().manual_seed(3)
    problem = QuadraticProblem(torch.zeros(5, 2), torch.ones(5, 2), init=torch.randn(5, 2, generator=g))
    problem.counters.copy_(torch.randint(0, 9, (5, 2), generator=g, dtype=torch.int32))
    agent = make_agent("udon", 0, problem, cfg)
    msgs = {
        j: MapMessage(j, 0, torch.randn(5, 2, generator=g), torch.randint(0, 9, (5, 2), generator=g)) for j in (1, 2)
    }
    theta_0, u_0 = theta(agent).clone(), problem.counters.clone()
    for j, m in msgs.items():
        agent.receive(j, m)
    agent.local_step()
    x = torch.randn(5, 2, generator=g, dtype=torch.float64, requires_grad=True)
    value = 0.0
    for m in msgs.values():
        w, step, target = hand_edge(theta_0, u_0, m.theta, m.counters)
        value = value + (x * step).sum() + (w * (x - target) ** 2).sum()
    (auto,) = torch.autograd.grad(value, x)
    values, grad = problem.last_term.value_and_grad(x.detach().float())
    assert values["dual"] + values["l2"] == pytest.approx(float(value.detach()), rel=1e-5)
    assert torch.allclose(grad.double(), auto, rtol=1e-4, atol=1e-6)


def test_silent_edge_keeps_its_dual_exactly_and_by_peer_id():
    cfg = ConsensusConfig(rho=1.0, beta_l=BL, beta_u=BU, primal_steps=2, silent_edges="drop")  # the paper
    g = torch.Generator().manual_seed(4)
    targets = [torch.randn(8, 2, generator=g) for _ in range(3)]
    masks = [(torch.rand(8, 2, generator=g) > 0.3).float() for _ in range(3)]  # counters differ per entry
    agents = team("udon", targets, masks, [None] * 3, cfg)
    run_rounds(agents, 1)
    a0 = agents[0]
    p01, p02 = a0.duals[1].clone(), a0.duals[2].clone()
    history = run_rounds(agents, 3, link=lambda r, i, j: not (i == 2 and j == 0))  # 2 -> 0 silent
    assert [h[0].heard for h in history] == [(1,), (1,), (1,)]
    assert sorted(a0.duals) == [1, 2]
    assert torch.equal(a0.duals[2], p02)
    assert not torch.equal(a0.duals[1], p01)
    # primal terms use the heard edge only: with B = 2 the first step's <Theta, p> is <Theta_0^t, p_01>
    t0 = theta(a0).clone()
    run_rounds(agents, 1, link=lambda r, i, j: i == 1 and j == 0)
    dual_value = float((t0 * a0.duals[1]).sum())
    last = a0.problem.last_term
    assert last.value_and_grad(t0)[0]["dual"] == pytest.approx(dual_value, rel=1e-6)
    # when 2 is heard again, its own dual (under key 2) takes the Eq. (6) step
    p02_before = a0.duals[2].double()
    msg = agents[2].make_message(0)
    t0, u0 = theta(a0).clone(), a0.problem.counters.clone()
    a0.receive(2, msg)
    a0.local_step()
    _, step, _ = hand_edge(t0, u0, msg.theta, msg.counters)
    assert torch.allclose(a0.duals[2].double(), p02_before + step, rtol=1e-5, atol=1e-7)


def test_aggregate_dual_acts_when_nobody_is_heard():
    for method in ("cadmm", "ramen"):
        cfg = ConsensusConfig(rho=0.5, beta_l=BL, beta_u=BU, primal_steps=1)
        agents = team(method, [torch.ones(4, 2), -torch.ones(4, 2)], [torch.ones(4, 2)] * 2, [None] * 2, cfg)
        run_rounds(agents, 2)
        dual = agents[0].dual.clone()
        stats = run_rounds(agents, 1, link=lambda r, i, j: False)[0][0]
        assert stats.heard == () and stats.l2 == 0.0
        assert stats.dual != 0.0 and torch.equal(agents[0].dual, dual)


def test_cadmm_dual_is_eq1():
    cfg = ConsensusConfig(rho=0.5, primal_steps=1)
    problem = QuadraticProblem(torch.zeros(3, 2), torch.ones(3, 2), init=torch.full((3, 2), 2.0))
    agent = make_agent("cadmm", 0, problem, cfg)
    zeros = torch.zeros(3, 2, dtype=torch.int32)
    agent.receive(1, MapMessage(1, 0, torch.full((3, 2), 1.0), zeros))
    agent.receive(2, MapMessage(2, 0, torch.full((3, 2), -1.0), zeros))
    stats = agent.local_step()
    assert torch.allclose(agent.dual, torch.full((3, 2), 0.5 * ((2 - 1) + (2 + 1))))
    # rho sum_j ||Theta_i^t - (Theta_i^t + Theta_j^t)/2||^2 at the first step
    assert stats.l2 == pytest.approx(0.5 * 6 * (0.5**2 + 1.5**2))


# -- convergence on the quadratic problem ------------------------------------------------------------
# Adam (lr 0.01) on entries that only the consensus terms move keeps jittering by about lr around the
# consensus value, so "converged" below means a few lr, against gaps of 0.1 - 3 without consensus.
def test_identical_data_converge_to_identical_maps():
    g = torch.Generator().manual_seed(5)
    target = torch.randn(16, 2, generator=g)
    mask = torch.ones(16, 2)
    mask[12:] = 0  # the same quarter unobserved by both
    inits = [0.1 * torch.randn(16, 2, generator=g) for _ in range(2)]  # small random grid inits
    gaps = {}
    for method in ("udon", "none"):
        agents = team(method, [target, target], [mask, mask], inits, ConsensusConfig())
        run_rounds(agents, 60)
        gaps[method] = (theta(agents[0]) - theta(agents[1]))[12:].abs()
    assert float(gaps["udon"].max()) < 0.06 and float(gaps["udon"].mean()) < 0.03
    assert float(gaps["none"].max()) > 0.12  # without consensus the unobserved entries keep their inits


def test_udon_fills_each_agents_unobserved_half_from_the_other():
    g = torch.Generator().manual_seed(6)
    target = torch.randn(16, 2, generator=g)
    first = torch.zeros(16, 2)
    first[:8] = 1
    masks = [first, 1 - first]  # agent 0 observes the first half of the parameters, agent 1 the second
    errors = {}
    for method in ("udon", "none"):
        agents = team(method, [target, target], masks, [None, None], ConsensusConfig())
        run_rounds(agents, 60)
        unobserved = torch.cat([theta(agents[0])[8:] - target[8:], theta(agents[1])[:8] - target[:8]])
        observed = torch.cat([theta(agents[0])[:8] - target[:8], theta(agents[1])[8:] - target[8:]])
        errors[method] = (unobserved.abs(), observed.abs())
    assert float(errors["udon"][0].max()) < 0.12 and float(errors["udon"][0].mean()) < 0.05
    assert float(errors["udon"][1].max()) < 0.01  # the well observed halves are not diluted
    assert float(errors["none"][0].mean()) > 0.5


# -- silent_edges = "anchor" ---------------------------------------------------------------------------
def test_every_method_runs_through_the_factory():
    g = torch.Generator().manual_seed(7)
    targets = [torch.randn(6, 2, generator=g) for _ in range(3)]
    for method in METHODS:
        agents = team(method, targets, [torch.ones(6, 2)] * 3, [None] * 3, ConsensusConfig(primal_steps=3))
        history = run_rounds(agents, 3)
        assert all(a.name == method and a.round == 3 for a in agents.values())
        last = history[-1][0]
        assert last.steps == 3 and math.isfinite(last.reconstruction)
        if method in ("none", "centralized"):
            assert last.heard == () and last.l2 == 0.0 and last.dual == 0.0
        else:
            assert last.heard == (1, 2) and last.l2 > 0.0
    assert METHODS == ("udon", "ramen", "cadmm", "macim", "none", "centralized")


def test_unknown_method_names_the_valid_ones():
    problem = QuadraticProblem(torch.zeros(2, 2), torch.ones(2, 2))
    with pytest.raises(UdonError) as err:
        make_agent("udonn", 0, problem, ConsensusConfig())
    for name in METHODS:
        assert name in str(err.value)


def test_config_validation_and_defaults():
    assert ConsensusConfig().weight_bounds == pytest.approx((1e-7, 1e-4))
    assert ConsensusConfig(rho=1e-2, beta_l=1e-3).weight_bounds == pytest.approx((1e-3, 1e-2))
    assert ConsensusConfig().silent_edges == "anchor"  # ours; "drop" is the paper's
    for bad in (
        dict(rho=0.0),
        dict(rho=float("nan")),
        dict(beta_l=2e-4),
        dict(primal_steps=0),
        dict(beta_u=-1.0),
        dict(silent_edges="hold"),
    ):
        with pytest.raises(ConfigError):
            ConsensusConfig(**bad)


def test_receive_keeps_the_newest_version_and_messages_are_cached_copies():
    cfg = ConsensusConfig(rho=1.0, beta_l=BL, beta_u=BU, primal_steps=1)
    problem = QuadraticProblem(torch.zeros(2, 2), torch.ones(2, 2))
    agent = make_agent("udon", 0, problem, cfg)
    u = torch.zeros(2, 2, dtype=torch.int32)
    agent.receive(1, MapMessage(1, 3, torch.ones(2, 2), u))
    agent.receive(1, MapMessage(1, 2, torch.full((2, 2), 9.0), u))  # older: ignored
    agent.receive(1, MapMessage(1, 3, torch.full((2, 2), 9.0), u))  # equal: ignored
    agent.local_step()
    assert torch.allclose(agent.duals[1], torch.full((2, 2), -BL))  # 2 W W / 2W (0 - 1), W = BL
    agent.receive(1, MapMessage(1, 3, torch.full((2, 2), 9.0), u))  # replay in a later round: ignored
    assert agent.local_step().heard == ()
    msg = agent.make_message(1)
    assert agent.make_message(2) is msg and msg.version == agent.round == 2
    with torch.no_grad():
        problem.theta.add_(1.0)
    assert not torch.equal(msg.theta, problem.theta.detach())
    with pytest.raises(UdonError):
        agent.receive(0, MapMessage(0, 5, torch.ones(2, 2), u))  # own id
    with pytest.raises(UdonError):
        agent.receive(1, MapMessage(1, 5, torch.ones(3, 2), torch.zeros(3, 2, dtype=torch.int32)))


@pytest.mark.parametrize(
    "method,silent", [("udon", "drop"), ("udon", "anchor"), ("ramen", "drop"), ("cadmm", "drop"), ("macim", "drop")]
)
def test_state_dict_round_trip_continues_identically(method, silent):
    cfg = ConsensusConfig(rho=0.5, beta_l=BL, beta_u=BU, primal_steps=2, silent_edges=silent)
    g = torch.Generator().manual_seed(8)
    targets = [torch.randn(6, 2, generator=g) for _ in range(3)]
    masks = [(torch.rand(6, 2, generator=g) > 0.4).float() for _ in range(3)]

    def link(r: int, i: int, j: int) -> bool:  # some edges silent each round
        return (r + i + 2 * j) % 3 != 0

    agents = team(method, targets, masks, [None] * 3, cfg)
    run_rounds(agents, 3, link)
    replicas: dict[int, dict[int, MapMessage]] = {i: {} for i in agents}  # what a receiver beside each agent holds
    for i in agents:  # deliver round 3's messages, then checkpoint mid-round (pending inbox included)
        for j in agents:
            if i != j and link(3, i, j):
                agents[j].receive(i, agents[i].make_message(j))
                replicas[j][i] = agents[i].make_message(j)
    buffers = {}
    for i, a in agents.items():
        buffers[i] = io.BytesIO()
        saved = a.state_dict(held=replicas[i].get)  # a message equal to the held replica is saved as a reference
        assert all(m.get("held") and "theta" not in m for m in saved["inbox"].values()) and saved["inbox"]
        torch.save(saved, buffers[i])
    with pytest.raises(CheckpointError):  # a reference and nothing held beside it
        buffers[0].seek(0)
        team(method, targets, masks, [None] * 3, cfg)[0].load_state_dict(torch.load(buffers[0], weights_only=False))
    clones = team(method, targets, masks, [None] * 3, cfg)
    for i, a in clones.items():
        buffers[i].seek(0)
        a.load_state_dict(torch.load(buffers[i], weights_only=False), held=replicas[i].get)
    for system in (agents, clones):
        for a in system.values():
            a.local_step()
        run_rounds(system, 2, link)
    for i in agents:
        assert agents[i].round == clones[i].round == 6
        assert torch.equal(theta(agents[i]), theta(clones[i]))
        sa, sc = agents[i].state_dict()["algorithm"], clones[i].state_dict()["algorithm"]
        assert sa.keys() == sc.keys()
        assert_same_state(sa, sc)
    with pytest.raises(CheckpointError):
        make_agent("none", 0, QuadraticProblem(targets[0], masks[0]), cfg).load_state_dict(agents[0].state_dict())


def test_edge_dual_balance_measures_how_far_an_edges_two_duals_are_from_cancelling():
    a = torch.tensor([[3.0, 0.0], [0.0, 4.0]])  # |a| = 5
    duals = {0: {1: a, 2: a}, 1: {0: -a}, 2: {0: a}, 3: {}}  # edge 0-1 cancels, 0-2 adds up, 1-2 has no duals
    rows = edge_dual_balance(duals)
    assert [r["edge"] for r in rows] == [[0, 1], [0, 2]]
    assert rows[0] == {"edge": [0, 1], "norm_ij": 5.0, "norm_ji": 5.0, "norm_sum": 0.0}
    assert rows[1]["norm_sum"] == pytest.approx(10.0)


def edge_sums(agents) -> list[float]:
    """|p_(i,j) + p_(j,i)| / |p_(i,j)| for every edge."""
    rows = edge_dual_balance({i: a.duals for i, a in agents.items()})
    return [r["norm_sum"] / r["norm_ij"] for r in rows if r["norm_ij"] > 0]


def test_macim_pulls_only_towards_the_peers_heard_this_round():
    """The authors' MACIM_cc_loss: rho ||Theta - Theta_j||^2 for the peers heard this round; nothing in a round that
    heard nobody (no memory of earlier maps)."""
    z = torch.zeros(8, 2)
    agent = make_agent("macim", 0, QuadraticProblem(z, torch.ones_like(z), z), ConsensusConfig(rho=0.5))
    peer_map = MapMessage(1, 1, torch.ones(8, 2), torch.zeros(8, 2, dtype=torch.int32))
    term = agent._begin_round({1: peer_map})
    _, grad = term.value_and_grad(torch.zeros_like(peer_map.theta))
    assert torch.allclose(grad, torch.full_like(grad, -1.0))  # 2 rho (0 - 1)
    assert agent._begin_round({}) is None  # the next round heard nobody: L_obj alone
