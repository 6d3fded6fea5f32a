"""One agent's mapper: the training loop for the grid Theta and the uncertainty counters (Eq. 4).

:class:`Mapper` implements :class:`udon_mesh.optim.problem.LocalProblem`, so consensus agents drive it
without knowing about rays. Each primal step is one readable pass:
sample rays -> render -> L_obj -> backward -> counters -> consensus gradient -> Adam step.
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Sequence

import torch

from udon_common.jit import kernel_threads, kernels_only
from udon_mesh.config import MapConfig
from udon_mesh.data.frame import Frame, SceneBounds
from udon_mesh.map.decoders import Decoders, load_decoders
from udon_mesh.map.field import NeuralField
from udon_mesh.optim.adam import Adam
from udon_mesh.optim.kernel import kernel_for
from udon_mesh.optim.keyframes import KeyframeBuffer
from udon_mesh.optim.losses import rendering_losses, smoothness_loss
from udon_mesh.optim.problem import ConsensusTerm
from udon_mesh.optim.rays import RayBatch, frame_rays, sample_depths
from udon_mesh.optim.render import sample_field_needed


def _count_nonzero(counters: torch.Tensor, grad: torch.Tensor, backend: str) -> None:
    """counters [P, F] int32 += (grad [P, F] != 0), in place (Eq. 4), by the kernel where ``backend`` picks it."""
    kernel = kernel_for(backend, "counters")
    if kernel is not None and grad.device.type == "cpu":
        kernel.count_nonzero(counters, grad.contiguous(), kernel_threads())
    else:
        counters.add_(grad != 0)


class Mapper:
    """Trains one hash grid from posed RGB-D frames with frozen decoders.

    ``train_decoders=True`` also optimises the decoders (used only by ``tools/pretrain_decoders.py``).
    """

    def __init__(
        self,
        cfg: MapConfig,
        bounds: SceneBounds,
        decoders: Decoders | None = None,
        *,
        grid_seed: int = 0,
        train_decoders: bool = False,
    ) -> None:
        self.cfg = cfg
        self.device = torch.device(cfg.mapper.device)
        grid_dim = cfg.grid.n_levels * cfg.grid.n_features
        decoders = decoders if decoders is not None else load_decoders(cfg.decoder, grid_dim)
        self.field = NeuralField(cfg, bounds, decoders, seed=grid_seed).to(self.device)
        self.field.decoders.requires_grad_(train_decoders)
        self.theta = self.field.grid.table  # [P, F] the learned map
        self.counters = torch.zeros(self.theta.shape, dtype=torch.int32, device=self.device)  # u_i, Eq. (4)
        params = [self.theta, *(self.field.decoders.parameters() if train_decoders else ())]
        m = cfg.mapper
        self.optimizer = Adam(params, lr=m.lr, betas=m.betas, eps=m.eps)  # one fused pass over Theta per step
        self.generator = torch.Generator().manual_seed(m.seed)
        self.keyframes = KeyframeBuffer(m.keyframe_pixel_fraction, self.device)
        self.current: RayBatch | None = None
        self.frames_seen = 0
        self.steps = 0

    # -- data ---------------------------------------------------------------------------------------
    def add_frame(self, frame: Frame) -> None:
        """Make ``frame`` the current frame; every ``keyframe_every``-th frame also feeds the keyframe buffer."""
        self.add_frames([frame])

    def add_frames(self, frames: Sequence[Frame]) -> None:
        """Frames that arrived together (a live round slower than the camera), oldest first: each feeds the
        keyframe rule as :meth:`add_frame` does, and the current rays are drawn from all of them (as many as the
        newest frame has), so each frame of the burst is mapped in this round rather than only the newest."""
        burst = []
        for frame in frames:
            rays = frame_rays(frame, self.device)
            burst.append(rays)
            if self.frames_seen % self.cfg.mapper.keyframe_every == 0:
                self.keyframes.add(rays, self.generator)
            self.frames_seen += 1
        if len(burst) == 1:
            self.current = burst[0]
        elif burst:
            pool = RayBatch.cat(burst)
            keep = torch.randperm(len(pool), generator=self.generator)[: len(burst[-1])].to(self.device)
            self.current = pool.index(keep)

    def sample_batch(self) -> RayBatch:
        """Co-SLAM's mapping batch: ``rays_per_step`` rays from all keyframes' rays plus max(rays_per_step //
        keyframes, ``min_current_rays``) from the current frame (only ``rays_per_step`` of it before any keyframe)."""
        if self.current is None:
            raise RuntimeError("Mapper.primal_step called before any frame was added")
        m = self.cfg.mapper
        n_kf = self.keyframes.n_keyframes
        n_cur = m.rays_per_step if n_kf == 0 else max(m.rays_per_step // n_kf, m.min_current_rays)
        cur_idx = torch.randint(len(self.current), (n_cur,), generator=self.generator).to(self.device)
        parts = [self.keyframes.sample(m.rays_per_step, self.generator)] if n_kf else []
        return RayBatch.cat([*parts, self.current.index(cur_idx)])

    # -- the training loop ---------------------------------------------------------------------------
    def objective(self, rays: RayBatch) -> dict[str, torch.Tensor]:
        """L_obj terms on a batch: render and compare (plus the smoothness term)."""
        r, backend = self.cfg.render, self._step_backend()
        z = sample_depths(rays.depth, r, self.generator, backend)  # [R, S]
        sdf, rgb = sample_field_needed(self.field, rays, z, r.truncation)  # [R, S], [R, S, 3]; 0 where unused
        terms = rendering_losses(sdf, rgb, z, rays, self.cfg.loss, r.truncation, backend)
        if self.cfg.loss.smooth > 0 and self.steps % self.cfg.loss.smooth_every == 0:
            grid, bounds = self.field.grid, self.field.bounds
            terms["smooth"] = smoothness_loss(grid, bounds, self.cfg.loss, self.generator, backend)
        return terms

    def _step_backend(self) -> str:
        """The backend of the step's element-wise parts (udon_mesh.optim.kernel): the kernel where the field runs
        compiled kernels, else the PyTorch reference."""
        return "auto" if self.field.compiled(self.device) else "torch"

    def primal_step(self, consensus: ConsensusTerm | None = None) -> dict[str, float]:
        """One Adam step on L_obj + consensus (the contract of ``LocalProblem.primal_step``).

        The objective is differentiated once by autograd; the consensus term's gradient is closed-form and is
        added to it, so the step sees grad L_obj + grad consensus exactly once each.
        """
        self.optimizer.zero_grad()  # backward then hands its table gradient over without a copy
        # with the field in compiled kernels, torch's remaining (small) ops run on this thread: the kernels get the pool
        with kernels_only() if self.field.compiled(self.device) else contextlib.nullcontext():
            # 1. sample rays and evaluate the reconstruction objective
            rays = self.sample_batch()
            terms = self.objective(rays)
            loss = torch.stack(list(terms.values())).sum()
            # 2. gradient of L_obj alone
            loss.backward()
        grad = self.theta.grad  # [P, F]
        # 3. uncertainty counters, Eq. (4): +1 where the objective gradient is non-zero
        _count_nonzero(self.counters, grad, self._step_backend())
        # 4. consensus terms (closed form): add their gradient
        stats = {"reconstruction": float(loss.detach()), "dual": 0.0, "l2": 0.0}
        stats.update({k: float(v.detach()) for k, v in terms.items()})
        if consensus is not None:
            values, cgrad = consensus.value_and_grad(self.theta.detach())
            grad.add_(cgrad)
            stats.update(values)
        # 5. optimiser step
        self.optimizer.step()
        self.steps += 1
        return stats

    # -- state ---------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "theta": self.theta.detach().cpu().clone(),
            "counters": self.counters.cpu().clone(),
            "optimizer": copy.deepcopy(self.optimizer.state_dict()),  # detached from live Adam moments
            "generator": self.generator.get_state(),
            "keyframes": self.keyframes.state_dict(),
            "current": None
            if self.current is None
            else {f: getattr(self.current, f).cpu() for f in ("origins", "dirs", "rgb", "depth")},
            "frames_seen": self.frames_seen,
            "steps": self.steps,
        }

    def load_state_dict(self, state: dict) -> None:
        with torch.no_grad():
            self.theta.copy_(state["theta"].to(self.device))
        self.counters.copy_(state["counters"].to(self.device))
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
        self.keyframes.load_state_dict(state["keyframes"])
        cur = state["current"]
        self.current = None if cur is None else RayBatch(**{k: v.to(self.device) for k, v in cur.items()})
        self.frames_seen = int(state["frames_seen"])
        self.steps = int(state["steps"])
