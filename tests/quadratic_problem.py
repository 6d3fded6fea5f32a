"""A small :class:`LocalProblem` for consensus tests: L_obj = sum(mask * (theta - target)^2), Adam."""

from __future__ import annotations

import torch

from udon_mesh.optim.problem import ConsensusTerm


class QuadraticProblem:
    """Observes ``target`` where ``mask`` is non-zero; entries with mask 0 get no objective gradient.

    Follows the LocalProblem contract of ``udon_mesh/optim/problem.py`` exactly: autograd on L_obj, counters
    += (grad L_obj != 0), then the consensus gradient is added before the Adam step (lr 0.01, betas
    (0.9, 0.99), eps 1e-15 like the mapper). ``last_term`` keeps the last consensus term it was given.
    """

    def __init__(self, target: torch.Tensor, mask: torch.Tensor, init: torch.Tensor | None = None) -> None:
        self.target = target.to(torch.float32)  # [P, F]
        self.mask = mask.to(torch.float32)  # [P, F]
        start = torch.zeros_like(self.target) if init is None else init.to(torch.float32).clone()
        self.theta = torch.nn.Parameter(start)  # [P, F]
        self.counters = torch.zeros(self.target.shape, dtype=torch.int32)  # u_i, Eq. (4)
        self.optimizer = torch.optim.Adam([self.theta], lr=0.01, betas=(0.9, 0.99), eps=1e-15)
        self.last_term: ConsensusTerm | None = None

    def primal_step(self, consensus: ConsensusTerm | None) -> dict[str, float]:
        self.optimizer.zero_grad(set_to_none=False)
        loss = (self.mask * (self.theta - self.target) ** 2).sum()
        loss.backward()
        grad = self.theta.grad  # [P, F]
        self.counters += (grad != 0).to(torch.int32)
        stats = {"reconstruction": float(loss.detach()), "dual": 0.0, "l2": 0.0}
        self.last_term = consensus
        if consensus is not None:
            values, cgrad = consensus.value_and_grad(self.theta.detach())
            grad.add_(cgrad)
            stats.update(values)
        self.optimizer.step()
        return stats

    def state_dict(self) -> dict:
        return {
            "theta": self.theta.detach().clone(),
            "counters": self.counters.clone(),
            "optimizer": self.optimizer.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        with torch.no_grad():
            self.theta.copy_(state["theta"])
        self.counters.copy_(state["counters"])
        self.optimizer.load_state_dict(state["optimizer"])
