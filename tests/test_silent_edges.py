"""UDON's silent-edge rules (consensus/silent_edges.py) on the quadratic LocalProblem: anchor keeps a silent edge's
Eq. (7) term from its last message and freezes every dual in such a round; with every edge heard it is drop."""

from __future__ import annotations

import pytest
import torch
from quadratic_problem import QuadraticProblem
from test_consensus import BL, BU, hand_edge, run_rounds, team, theta

from transport.messages import MapMessage
from udon_mesh.consensus.config import ConsensusConfig
from udon_mesh.consensus.factory import make_agent


def test_anchor_keeps_a_silent_edges_quadratic_term_from_its_last_message():
    cfg = ConsensusConfig(rho=1.0, beta_l=BL, beta_u=BU, primal_steps=1, silent_edges="anchor")
    g = torch.Generator().manual_seed(13)
    problem = QuadraticProblem(torch.zeros(5, 2), torch.ones(5, 2), init=torch.randn(5, 2, generator=g))
    problem.counters.copy_(torch.randint(0, 9, (5, 2), generator=g, dtype=torch.int32))
    agent = make_agent("udon", 0, problem, cfg)
    msgs = {
        j: MapMessage(j, 0, torch.randn(5, 2, generator=g), torch.randint(0, 9, (5, 2), generator=g)) for j in (1, 2)
    }
    for j, m in msgs.items():
        agent.receive(j, m)
    agent.local_step()
    p02 = agent.duals[2].clone()
    # round 1: only 1 is heard; 2's quadratic term comes from its round-0 message; with an edge silent every dual
    # stays frozen (1's too) and out of Eq. (7)
    fresh = MapMessage(1, 1, torch.randn(5, 2, generator=g), torch.randint(0, 9, (5, 2), generator=g))
    theta_0, u_0 = theta(agent).clone(), problem.counters.clone()
    p01 = agent.duals[1].clone()
    agent.receive(1, fresh)
    stats = agent.local_step()
    assert stats.heard == (1,) and torch.equal(agent.duals[2], p02) and torch.equal(agent.duals[1], p01)
    w1, _, target1 = hand_edge(theta_0, u_0, fresh.theta, fresh.counters)
    w2, _, target2 = hand_edge(theta_0, u_0, msgs[2].theta, msgs[2].counters)
    x = torch.randn(5, 2, generator=g, dtype=torch.float64, requires_grad=True)
    value = (w1 * (x - target1) ** 2).sum() + (w2 * (x - target2) ** 2).sum()
    (auto,) = torch.autograd.grad(value, x)
    assert problem.last_term.linear is None
    values, grad = problem.last_term.value_and_grad(x.detach().float())
    assert values["l2"] == pytest.approx(float(value.detach()), rel=1e-5)
    assert torch.allclose(grad.double(), auto, rtol=1e-4, atol=1e-6)
    # nobody heard: both quadratic terms, no dual
    agent.local_step()
    assert problem.last_term is not None and problem.last_term.linear is None
    # both heard again: both duals take their Eq. (6) step and enter Eq. (7), as in the paper
    back = {
        j: MapMessage(j, 2, torch.randn(5, 2, generator=g), torch.randint(0, 9, (5, 2), generator=g)) for j in (1, 2)
    }
    for j, m in back.items():
        agent.receive(j, m)
    theta_2, u_2 = theta(agent).clone(), problem.counters.clone()
    before = {j: agent.duals[j].double().clone() for j in (1, 2)}
    agent.local_step()
    for j, m in back.items():
        _, step, _ = hand_edge(theta_2, u_2, m.theta, m.counters)
        assert torch.allclose(agent.duals[j].double(), before[j] + step, rtol=1e-5, atol=1e-7)
    assert torch.allclose(problem.last_term.linear, agent.duals[1] + agent.duals[2])


def test_anchor_is_drop_exactly_while_every_edge_is_heard():
    g = torch.Generator().manual_seed(14)
    targets = [torch.randn(8, 2, generator=g) for _ in range(3)]
    masks = [(torch.rand(8, 2, generator=g) > 0.3).float() for _ in range(3)]
    maps = {}
    for mode in ("drop", "anchor"):
        cfg = ConsensusConfig(rho=1.0, beta_l=BL, beta_u=BU, primal_steps=2, silent_edges=mode)
        agents = team("udon", targets, masks, [None] * 3, cfg)
        run_rounds(agents, 5)
        maps[mode] = [theta(a).clone() for a in agents.values()]
    assert all(torch.equal(a, b) for a, b in zip(maps["drop"], maps["anchor"]))


def test_anchor_keeps_what_a_silent_peer_taught():
    """Agent 0 sees the second half of the entries weakly and biased (+1, like hash collisions with its own
    scene); agent 1 sees everything. Consensus brings 0's second half to 1's values; then the edge goes silent
    for good. The paper's drop lets 0 slide to its own biased optimum; anchor keeps most of what 1 taught."""
    g = torch.Generator().manual_seed(12)
    truth = torch.randn(16, 2, generator=g)
    weak = torch.ones(16, 2)
    weak[8:] = 0.05
    biased = truth.clone()
    biased[8:] += 1.0
    errors = {}
    for mode in ("drop", "anchor"):
        cfg = ConsensusConfig(rho=1.0, beta_l=BL, beta_u=BU, primal_steps=10, silent_edges=mode)
        agents = team("udon", [biased, truth], [weak, torch.ones(16, 2)], [None] * 2, cfg)
        run_rounds(agents, 100)
        before = float((theta(agents[0]) - truth)[8:].abs().mean())
        run_rounds(agents, 100, link=lambda r, i, j: False)
        errors[mode] = (before, float((theta(agents[0]) - truth)[8:].abs().mean()))
    assert errors["drop"][0] < 0.1 and errors["anchor"][0] < 0.1  # taught (the same run so far)
    assert errors["drop"][1] > 0.8  # forgotten: at its own biased values
    assert errors["anchor"][1] < 0.4


# -- factory, messages, state ------------------------------------------------------------------------


@pytest.mark.parametrize("rule", ["anchor", "drop"])
def test_a_forgotten_peer_leaves_no_dual_anchor_or_version_behind(rule):
    cfg = ConsensusConfig(rho=1.0, beta_l=BL, beta_u=BU, primal_steps=1, silent_edges=rule)
    g = torch.Generator().manual_seed(5)
    problem = QuadraticProblem(torch.zeros(4, 2), torch.ones(4, 2), init=torch.randn(4, 2, generator=g))
    agent = make_agent("udon", 0, problem, cfg)
    for j in (1, 2):
        agent.receive(j, MapMessage(j, 3, torch.randn(4, 2, generator=g), torch.randint(1, 9, (4, 2), generator=g)))
    agent.local_step()
    assert sorted(agent.duals) == [1, 2]
    agent.forget_peer(2)  # a roster update revoked it
    assert sorted(agent.duals) == [1]
    agent.local_step()  # nobody heard: under "anchor" only peer 1's last map still pulls
    assert agent.state_dict()["algorithm"]["last"].keys() <= {1}
    agent.receive(2, MapMessage(2, 1, torch.randn(4, 2, generator=g), torch.randint(1, 9, (4, 2), generator=g)))
    assert agent.local_step().heard == (2,)  # its versions were forgotten too (were it ever listed again)
