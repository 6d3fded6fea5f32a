"""Adam (Kingma & Ba 2015) for the mapper, in torch's fused kernel, without ``torch.optim``.

Per parameter p with gradient g, at step t (Co-SLAM's hyper-parameters: ``MapperConfig.lr``, ``betas``, ``eps``):

    m = b1 m + (1 - b1) g,   v = b2 v + (1 - b2) g^2,   p -= lr (m / (1 - b1^t)) / (sqrt(v / (1 - b2^t)) + eps)

computed by ``torch._fused_adam_``, the kernel ``torch.optim.Adam(fused=True)`` calls: the same bits, one pass
over each parameter. Building any ``torch.optim`` optimiser imports ``torch._dynamo`` (hundreds of modules, tens of
MB resident in every agent process), which a mapper never uses. ``state_dict`` has ``torch.optim.Adam``'s layout,
so checkpoints load in either. Parameters without a gradient are skipped, as there.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch


class Adam:
    """Adam over ``params`` (each on a CPU or CUDA device) with torch's fused kernel and its state layout."""

    def __init__(self, params: Sequence[torch.Tensor], lr: float, betas: tuple[float, float], eps: float) -> None:
        if not lr > 0 or not 0 <= betas[0] < 1 or not 0 <= betas[1] < 1 or not eps >= 0:
            raise ValueError(f"Adam needs lr > 0, betas in [0, 1) and eps >= 0, got {lr}, {betas}, {eps}")
        self.params = list(params)
        self.lr, self.betas, self.eps = float(lr), (float(betas[0]), float(betas[1])), float(eps)
        # parameter index -> {"step": float32 scalar tensor, "exp_avg": m, "exp_avg_sq": v} (torch's names)
        self.state: dict[int, dict[str, torch.Tensor]] = {}

    def zero_grad(self) -> None:
        """Drop every parameter's gradient (the next backward hands its own over without a copy)."""
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        """One Adam step on every parameter that has a gradient."""
        live = [(i, p) for i, p in enumerate(self.params) if p.grad is not None]
        if not live:
            return
        for i, p in live:
            if i not in self.state:
                self.state[i] = {
                    "step": torch.zeros((), dtype=torch.float32, device=p.device),
                    "exp_avg": torch.zeros_like(p, memory_format=torch.preserve_format),
                    "exp_avg_sq": torch.zeros_like(p, memory_format=torch.preserve_format),
                }
        states = [self.state[i] for i, _ in live]
        steps = [s["step"] for s in states]
        torch._foreach_add_(steps, 1)
        torch._fused_adam_(
            [p for _, p in live],
            [p.grad for _, p in live],
            [s["exp_avg"] for s in states],
            [s["exp_avg_sq"] for s in states],
            [],
            steps,
            amsgrad=False,
            lr=self.lr,
            beta1=self.betas[0],
            beta2=self.betas[1],
            weight_decay=0.0,
            eps=self.eps,
            maximize=False,
        )

    def state_dict(self) -> dict:
        """``torch.optim.Adam(fused=True)``'s layout: per-parameter state and one parameter group (tensors are
        the live ones: copy them to keep a snapshot)."""
        group = {
            "lr": self.lr,
            "betas": self.betas,
            "eps": self.eps,
            "weight_decay": 0.0,
            "amsgrad": False,
            "maximize": False,
            "foreach": None,
            "capturable": False,
            "differentiable": False,
            "fused": True,
            "decoupled_weight_decay": False,
            "params": list(range(len(self.params))),
        }
        return {"state": {i: dict(s) for i, s in self.state.items()}, "param_groups": [group]}

    def load_state_dict(self, state: dict) -> None:
        """Moments and step counts from :meth:`state_dict` or ``torch.optim.Adam.state_dict()`` (same parameters,
        in one or more groups); ValueError when they do not fit the parameters."""
        indices = [i for g in state["param_groups"] for i in g["params"]]
        if len(indices) != len(self.params):
            raise ValueError(f"optimizer state for {len(indices)} parameters, this mapper has {len(self.params)}")
        loaded = {}
        for position, i in enumerate(indices):
            s = state["state"].get(i)
            if s is None:
                continue
            p = self.params[position]
            if s["exp_avg"].shape != p.shape or s["exp_avg_sq"].shape != p.shape:
                raise ValueError(f"optimizer moments of shape {list(s['exp_avg'].shape)} for a {list(p.shape)} map")
            loaded[position] = {
                "step": torch.as_tensor(s["step"], dtype=torch.float32).to(p.device).clone(),
                "exp_avg": s["exp_avg"].to(p.device, p.dtype).clone(),
                "exp_avg_sq": s["exp_avg_sq"].to(p.device, p.dtype).clone(),
            }
        self.state = loaded
