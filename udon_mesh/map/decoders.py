"""Frozen geometry and colour decoders F_tau, F_phi (Co-SLAM ``ColorSDFNet_v2``) and their file format.

Geometry: (gamma(x) [N, 3B], V_Theta(x) [N, L*F]) -> (s [N] SDF in truncation units, h [N, G] features).
Colour:   (gamma(x) [N, 3B], h [N, G]) -> rgb [N, 3] through a sigmoid.
Both are 2 layers with 32 hidden units, ReLU, no bias (Co-SLAM). They are pretrained by
``tools/pretrain_decoders.py`` and frozen during mapping; only the grid table Theta is learned.
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import torch
from torch import nn

from udon_mesh.config import DecoderConfig
from udon_mesh.errors import DecoderFileError

FILE_FORMAT = "udon-decoders"
FILE_VERSION = 1


def _mlp(n_in: int, hidden: int, n_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(n_in, hidden, bias=False), nn.ReLU(inplace=True), nn.Linear(hidden, n_out, bias=False))


class Decoders(nn.Module):
    """F_tau and F_phi together (their shapes are fixed by ``DecoderConfig`` and the grid's output size)."""

    def __init__(self, cfg: DecoderConfig, grid_dim: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.grid_dim = grid_dim
        blob_dim = 3 * cfg.oneblob_bins
        self.geometry = _mlp(blob_dim + grid_dim, cfg.hidden, 1 + cfg.geo_features)
        self.color = _mlp(blob_dim + cfg.geo_features, cfg.hidden, 3)

    def forward(self, blob: torch.Tensor, feats: torch.Tensor, with_color: bool = True):
        """blob [N, 3B], feats [N, L*F] -> (s [N], rgb [N, 3] or None)."""
        out = self.geometry(torch.cat([blob, feats], dim=-1))  # [N, 1 + G]
        sdf, h = out[:, 0], out[:, 1:]
        if not with_color:
            return sdf, None
        rgb = torch.sigmoid(self.color(torch.cat([blob, h], dim=-1)))  # [N, 3]
        return sdf, rgb

    def shape_signature(self) -> dict[str, int]:
        return {
            "oneblob_bins": self.cfg.oneblob_bins,
            "hidden": self.cfg.hidden,
            "geo_features": self.cfg.geo_features,
            "grid_dim": self.grid_dim,
        }


def default_decoder_path() -> Path:
    """The packaged pretrained decoders (``udon_mesh/assets/decoders.pt``)."""
    return Path(str(resources.files("udon_mesh") / "assets" / "decoders.pt"))


def save_decoders(decoders: Decoders, path: str | Path, meta: dict | None = None) -> None:
    """Write decoders with their shape signature and provenance ``meta`` (plain JSON-able values)."""
    payload = {
        "format": FILE_FORMAT,
        "version": FILE_VERSION,
        "shapes": decoders.shape_signature(),
        "geometry": {k: v.detach().cpu() for k, v in decoders.geometry.state_dict().items()},
        "color": {k: v.detach().cpu() for k, v in decoders.color.state_dict().items()},
        "meta": json.loads(json.dumps(meta or {}, default=str)),  # plain JSON values only (weights_only loads)
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)


def load_decoders(cfg: DecoderConfig, grid_dim: int, path: str | Path | None = None) -> Decoders:
    """Load frozen decoders; refuse a file whose shapes do not match the config, saying why."""
    path = Path(path) if path is not None else (Path(cfg.path) if cfg.path else default_decoder_path())
    if not path.is_file():
        raise DecoderFileError(
            f"decoder file {path} not found; run `python tools/pretrain_decoders.py --out {path}` "
            "or set decoder.path to an existing decoders.pt"
        )
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for a damaged file
        raise DecoderFileError(f"decoder file {path} is unreadable ({type(err).__name__}: {err})") from None
    if not isinstance(payload, dict) or payload.get("format") != FILE_FORMAT:
        raise DecoderFileError(f"{path} is not a udon-mesh decoder file (missing format tag '{FILE_FORMAT}')")
    decoders = Decoders(cfg, grid_dim)
    want, have = decoders.shape_signature(), payload.get("shapes", {})
    diff = {k: (have.get(k), v) for k, v in want.items() if have.get(k) != v}
    if diff:
        detail = ", ".join(f"{k}: file has {a}, config needs {b}" for k, (a, b) in diff.items())
        raise DecoderFileError(
            f"decoder file {path} does not match the map config ({detail}); "
            "pretrain decoders for this config with tools/pretrain_decoders.py or change the config"
        )
    try:
        decoders.geometry.load_state_dict(payload["geometry"])
        decoders.color.load_state_dict(payload["color"])
    except (KeyError, RuntimeError) as err:
        raise DecoderFileError(f"decoder file {path} has wrong tensors: {err}") from None
    decoders.requires_grad_(False)
    decoders.meta = payload.get("meta", {})
    return decoders
