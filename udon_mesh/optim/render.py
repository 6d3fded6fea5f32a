"""Volume rendering of an SDF field (Co-SLAM ``sdf2weights`` and ``raw2outputs``)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from udon_mesh.map.field import NeuralField
from udon_mesh.optim.rays import RayBatch


@dataclass
class Rendered:
    rgb: torch.Tensor  # [R, 3]
    depth: torch.Tensor  # [R]
    sdf: torch.Tensor  # [R, S] raw SDF in truncation units
    z: torch.Tensor  # [R, S] sample depths


def sdf_to_weights(sdf: torch.Tensor, z: torch.Tensor, truncation: float) -> torch.Tensor:
    """sdf [R, S] (truncation units), z [R, S] -> weights [R, S] summing to 1 per ray.

    w = sigmoid(s / tr) * sigmoid(-s / tr), cut after the first sign change + one truncation, normalised.
    """
    w = torch.sigmoid(sdf / truncation) * torch.sigmoid(-sdf / truncation)  # [R, S]
    sign_change = (sdf[:, 1:] * sdf[:, :-1] < 0).to(torch.uint8)  # [R, S-1]
    first = torch.argmax(sign_change, dim=1, keepdim=True)  # [R, 1] (0 when no change)
    z_first = torch.gather(z, 1, first)  # [R, 1]
    w = w * (z < z_first + truncation).to(w.dtype)
    return w / (w.sum(dim=1, keepdim=True) + 1e-8)


def sample_field(field: NeuralField, rays: RayBatch, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The field at every sample: z [R, S] -> (sdf [R, S] in truncation units, rgb [R, S, 3])."""
    n_rays, n_samples = z.shape
    pts = rays.origins[:, None, :] + rays.dirs[:, None, :] * z[..., None]  # [R, S, 3]
    sdf, rgb = field(pts.reshape(-1, 3))  # [R*S], [R*S, 3]
    return sdf.reshape(n_rays, n_samples), rgb.reshape(n_rays, n_samples, 3)


def integrate(sdf: torch.Tensor, rgb: torch.Tensor, z: torch.Tensor, truncation: float) -> Rendered:
    """Colour and depth of each ray from its samples: sdf [R, S], rgb [R, S, 3], z [R, S]."""
    w = sdf_to_weights(sdf, z, truncation)  # [R, S]
    return Rendered(rgb=(w[..., None] * rgb).sum(1), depth=(w * z).sum(1), sdf=sdf, z=z)


def render_rays(field: NeuralField, rays: RayBatch, z: torch.Tensor) -> Rendered:
    """Query the field at every sample and integrate colour and depth along each ray."""
    return integrate(*sample_field(field, rays, z), z, field.truncation)
