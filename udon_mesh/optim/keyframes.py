"""Keyframe ray buffer (Co-SLAM): every k-th frame keeps a random share of its pixels as rays.

Stored compactly and exactly: one origin per keyframe (all rays of a frame start at its camera centre) and the
colours as 8-bit codes while every colour is one (code / 255 in float32, which is how the datasets make them);
23 bytes per ray instead of the 40 of a float32 ``RayBatch``. ``sample`` returns the same float32 rays as the
full layout would.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from udon_mesh.optim.rays import RayBatch


@dataclass
class _Rays:
    """Keyframe rays: ``keyframe`` indexes ``origins``; ``rgb`` uint8 codes (value = code / 255) or float32."""

    origins: torch.Tensor  # [K, 3] float32, camera centre of each keyframe
    keyframe: torch.Tensor  # [M] int32, the keyframe of each ray
    dirs: torch.Tensor  # [M, 3] float32
    rgb: torch.Tensor  # [M, 3] uint8 or float32
    depth: torch.Tensor  # [M] float32, metres, 0 = missing

    def rays(self, idx: torch.Tensor) -> RayBatch:
        """Rays ``idx`` [n] as a float32 RayBatch."""
        rgb = self.rgb[idx]
        rgb = rgb.to(torch.float32) / 255.0 if rgb.dtype == torch.uint8 else rgb
        return RayBatch(self.origins[self.keyframe[idx].long()], self.dirs[idx], rgb, self.depth[idx])

    def state(self) -> dict:
        return {f: getattr(self, f).cpu() for f in ("origins", "keyframe", "dirs", "rgb", "depth")}


def _colour_codes(rgb: torch.Tensor) -> torch.Tensor | None:
    """rgb [M, 3] float32 as uint8 codes with codes / 255 == rgb exactly, or None when a colour is not one."""
    codes = torch.round(rgb * 255.0).clamp_(0.0, 255.0).to(torch.uint8)
    return codes if torch.equal(codes.to(torch.float32) / 255.0, rgb) else None


def _cat(parts: list[_Rays]) -> _Rays:
    """One _Rays of all ``parts`` (keyframe indices shifted; colours float32 unless every part has codes)."""
    if any(p.rgb.dtype != torch.uint8 for p in parts):
        parts = [_Rays(p.origins, p.keyframe, p.dirs, p.rays(torch.arange(len(p.depth))).rgb, p.depth) for p in parts]
    shift, keyframes = 0, []
    for p in parts:
        keyframes.append(p.keyframe + shift)
        shift += p.origins.shape[0]
    return _Rays(
        torch.cat([p.origins for p in parts]),
        torch.cat(keyframes),
        *(torch.cat([getattr(p, f) for p in parts]) for f in ("dirs", "rgb", "depth")),
    )


class KeyframeBuffer:
    """Rays kept from keyframes, sampled uniformly across all of them."""

    def __init__(self, pixel_fraction: float, device: torch.device | str = "cpu") -> None:
        self.pixel_fraction = pixel_fraction
        self.device = device
        self._parts: list[_Rays] = []  # merged into one on the next sample
        self.n_keyframes = 0

    def add(self, rays: RayBatch, generator: torch.Generator) -> None:
        """Keep a random ``pixel_fraction`` of ``rays`` (all pixels of one frame, so one origin)."""
        n_keep = max(1, int(round(len(rays) * self.pixel_fraction)))
        idx = torch.randperm(len(rays), generator=generator)[:n_keep].to(rays.origins.device)
        kept = rays.index(idx)
        origin = kept.origins[:1]  # [1, 3]
        if not torch.equal(kept.origins, origin.expand_as(kept.origins)):
            raise ValueError("KeyframeBuffer.add takes the rays of one frame: they must share one origin")
        codes = _colour_codes(kept.rgb)
        keyframe = torch.zeros(n_keep, dtype=torch.int32, device=idx.device)
        self._parts.append(_Rays(origin, keyframe, kept.dirs, kept.rgb if codes is None else codes, kept.depth))
        self.n_keyframes += 1

    def __len__(self) -> int:
        return sum(len(p.depth) for p in self._parts)

    def _merged(self) -> _Rays | None:
        if len(self._parts) > 1:
            self._parts = [_cat(self._parts)]
        return self._parts[0] if self._parts else None

    def sample(self, n: int, generator: torch.Generator) -> RayBatch | None:
        rays = self._merged()
        if rays is None or n <= 0:
            return None
        idx = torch.randint(len(rays.depth), (n,), generator=generator).to(rays.depth.device)
        return rays.rays(idx)

    def state_dict(self) -> dict:
        rays = self._merged()
        return {"rays": {} if rays is None else rays.state(), "n_keyframes": self.n_keyframes}

    def load_state_dict(self, state: dict) -> None:
        """Also reads the older layout ({"origins" per ray, "dirs", "rgb", "depth"} in float32)."""
        fields = {k: v.to(self.device) for k, v in state["rays"].items()}
        if fields and "keyframe" not in fields:  # older layout: one origin per ray, in runs of one keyframe each
            origins, keyframe = torch.unique_consecutive(fields["origins"], dim=0, return_inverse=True)
            codes = _colour_codes(fields["rgb"])
            fields.update(
                origins=origins, keyframe=keyframe.to(torch.int32), rgb=fields["rgb"] if codes is None else codes
            )
        self._parts = [_Rays(**fields)] if fields else []
        self.n_keyframes = int(state["n_keyframes"])
