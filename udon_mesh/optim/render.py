"""Volume rendering of an SDF field (Co-SLAM ``sdf2weights`` and ``raw2outputs``).

A ray's samples beyond both its loss band (z > d + tr) and its weights' cut (z >= z_first + tr, z_first the first
sign change of the SDF) add nothing to any term of L_obj nor to its gradient. :func:`sample_field_needed` leaves
them out (about half of a step's samples): the field is first evaluated on each ray's prefix z <= d + 1.5 tr, then
on the rest of the rays whose cut the prefix does not settle; what it leaves out reads sdf 0, rgb 0, which changes
no term, no first sign change and no gradient.
"""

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
    cut, _ = weight_cut(sdf, z, truncation)  # [R, 1]
    w = w * (z < cut).to(w.dtype)
    return w / (w.sum(dim=1, keepdim=True) + 1e-8)


def weight_cut(sdf: torch.Tensor, z: torch.Tensor, truncation: float) -> tuple[torch.Tensor, torch.Tensor]:
    """sdf, z [R, S] -> (cut [R, 1]: only samples at z < cut are weighted, z of the first sign change + tr (of the
    first sample when there is none); found [R] bool: a sign change exists)."""
    change = sdf[:, 1:] * sdf[:, :-1] < 0  # [R, S-1]
    first = torch.argmax(change.to(torch.uint8), dim=1, keepdim=True)  # [R, 1] (0 when no change)
    return torch.gather(z, 1, first) + truncation, change.any(dim=1)


def sample_field(field: NeuralField, rays: RayBatch, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The field at every sample: z [R, S] -> (sdf [R, S] in truncation units, rgb [R, S, 3])."""
    n_rays, n_samples = z.shape
    pts = rays.origins[:, None, :] + rays.dirs[:, None, :] * z[..., None]  # [R, S, 3]
    sdf, rgb = field(pts.reshape(-1, 3))  # [R*S], [R*S, 3]
    return sdf.reshape(n_rays, n_samples), rgb.reshape(n_rays, n_samples, 3)


PREFIX_TRUNCATIONS = 1.5  # the first evaluation covers z <= d + 1.5 tr (measured: settles 96-99.9 % of the rays)


def sample_field_needed(
    field: NeuralField, rays: RayBatch, z: torch.Tensor, truncation: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """As :func:`sample_field`, but evaluated only where the rendering losses can use it (module docstring):
    z [R, S] -> (sdf [R, S], rgb [R, S, 3]), 0 at the samples left out."""
    n_rays, n_samples = z.shape
    d = rays.depth[:, None]  # [R, 1]
    first_pass = (z <= d + PREFIX_TRUNCATIONS * truncation) | (d <= 0)  # [R, S], a prefix of each ray
    flat = first_pass.reshape(-1).nonzero()[:, 0]  # [n1] flat sample indices, ray by ray
    sdf, rgb = _field_at(field, rays, z, flat)
    with torch.no_grad():
        seen = torch.zeros(n_rays * n_samples, dtype=z.dtype, device=z.device).index_copy_(0, flat, sdf)
        seen = seen.reshape(n_rays, n_samples)
        cut, found = weight_cut(seen, z, truncation)  # no sign change involves a sample left out (its sdf is 0)
        n_first = first_pass.sum(dim=1, keepdim=True)  # [R, 1]
        beyond = torch.gather(z, 1, n_first.clamp(max=n_samples - 1))  # [R, 1] first sample left out
        settled = found & ((n_first == n_samples) | (beyond >= cut))[:, 0]
        second_pass = (~settled[:, None] & ~first_pass).reshape(-1).nonzero()[:, 0]  # the unsettled rays' rest
    if second_pass.numel() > 0:
        more_sdf, more_rgb = _field_at(field, rays, z, second_pass)
        flat, sdf, rgb = torch.cat([flat, second_pass]), torch.cat([sdf, more_sdf]), torch.cat([rgb, more_rgb])
    sdf = torch.zeros(n_rays * n_samples, dtype=z.dtype, device=z.device).index_copy(0, flat, sdf)
    rgb = torch.zeros(n_rays * n_samples, 3, dtype=z.dtype, device=z.device).index_copy(0, flat, rgb)
    return sdf.reshape(n_rays, n_samples), rgb.reshape(n_rays, n_samples, 3)


def _field_at(field: NeuralField, rays: RayBatch, z: torch.Tensor, flat: torch.Tensor):
    """The field at the samples of flat indices ``flat`` [n] into z [R, S]: (sdf [n], rgb [n, 3])."""
    ray = torch.div(flat, z.shape[1], rounding_mode="floor")  # [n] the ray of each sample
    depth = z.reshape(-1).index_select(0, flat)[:, None]  # [n, 1]
    pts = rays.origins.index_select(0, ray) + rays.dirs.index_select(0, ray) * depth  # [n, 3]
    return field(pts)


def integrate(sdf: torch.Tensor, rgb: torch.Tensor, z: torch.Tensor, truncation: float) -> Rendered:
    """Colour and depth of each ray from its samples: sdf [R, S], rgb [R, S, 3], z [R, S]."""
    w = sdf_to_weights(sdf, z, truncation)  # [R, S]
    return Rendered(rgb=(w[..., None] * rgb).sum(1), depth=(w * z).sum(1), sdf=sdf, z=z)
