"""Keyframe ray buffer (Co-SLAM): every k-th frame keeps a random share of its pixels as rays."""

from __future__ import annotations

import torch

from udon_mesh.optim.rays import RayBatch


class KeyframeBuffer:
    """Rays kept from keyframes, sampled uniformly across all of them."""

    def __init__(self, pixel_fraction: float, device: torch.device | str = "cpu") -> None:
        self.pixel_fraction = pixel_fraction
        self.device = device
        self._chunks: list[RayBatch] = []
        self._all: RayBatch | None = None
        self.n_keyframes = 0

    def add(self, rays: RayBatch, generator: torch.Generator) -> None:
        """Keep a random ``pixel_fraction`` of ``rays`` (all pixels of one frame)."""
        n_keep = max(1, int(round(len(rays) * self.pixel_fraction)))
        idx = torch.randperm(len(rays), generator=generator)[:n_keep].to(rays.origins.device)
        self._chunks.append(rays.index(idx))
        self._all = None
        self.n_keyframes += 1

    def __len__(self) -> int:
        return sum(len(c) for c in self._chunks)

    def all_rays(self) -> RayBatch | None:
        if self._all is None and self._chunks:
            self._all = RayBatch.cat(self._chunks)
            self._chunks = [self._all]
        return self._all

    def sample(self, n: int, generator: torch.Generator) -> RayBatch | None:
        rays = self.all_rays()
        if rays is None or n <= 0:
            return None
        idx = torch.randint(len(rays), (n,), generator=generator).to(rays.origins.device)
        return rays.index(idx)

    def state_dict(self) -> dict:
        rays = self.all_rays()
        fields = {} if rays is None else {f: getattr(rays, f).cpu() for f in ("origins", "dirs", "rgb", "depth")}
        return {"rays": fields, "n_keyframes": self.n_keyframes}

    def load_state_dict(self, state: dict) -> None:
        fields = state["rays"]
        self._chunks = [RayBatch(**{k: v.to(self.device) for k, v in fields.items()})] if fields else []
        self._all = None
        self.n_keyframes = int(state["n_keyframes"])
