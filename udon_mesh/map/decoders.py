"""Frozen geometry and colour decoders F_tau, F_phi (Co-SLAM ``ColorSDFNet_v2``) and their file format.

Geometry: (gamma(x) [N, 3B], V_Theta(x) [N, L*F]) -> (s [N] SDF in truncation units, h [N, G] features).
Colour:   (gamma(x) [N, 3B], h [N, G]) -> rgb [N, 3] through a sigmoid.
Both are 2 layers with 32 hidden units, ReLU, no bias (Co-SLAM). They are pretrained by
``tools/pretrain_decoders.py`` and frozen during mapping; only the grid table Theta is learned.
gamma is the one-blob encoding of the normalised position (``OneBlob``), computed here.

Backends (``DecoderConfig.backend``), one class: ``"torch"`` is plain PyTorch on any device, the reference, and
the only one that trains the decoders; ``"cpp"`` is ``decoders_cpu.cpp``, one-blob and both decoders fused in one
OpenMP CPU kernel (forward and backward to the grid features; the same values up to float rounding), JIT-compiled
once per machine; ``"auto"`` picks ``"cpp"`` for frozen decoders on CPU tensors when the kernel builds (else
``"torch"`` with one warning) and ``"torch"`` otherwise.
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path
from types import ModuleType

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from udon_common.jit import JitExtension, kernel_threads
from udon_mesh.config import DecoderConfig
from udon_mesh.errors import ConfigError, DecoderFileError
from udon_mesh.map.oneblob import OneBlob

FILE_FORMAT = "udon-decoders"
FILE_VERSION = 1
BACKENDS = ("auto", "cpp", "torch")

_EXTENSION = JitExtension(
    "udon_decoders_cpu",
    Path(__file__).with_name("decoders_cpu.cpp"),
    ["-O3", "-fopenmp", "-ffp-contract=fast"],
    ["-fopenmp"],
    what="decoder CPU kernel",
    hint="check the compiler, or set decoder.backend = 'torch'",
    compile_seconds=90,  # CPU time of the build on the 2-core machine (19 min of wall time at load 13)
)


def load_cpu_kernel() -> ModuleType:
    """The compiled decoder kernel (built on first call per machine, cached per process); raises KernelBuildError."""
    return _EXTENSION.load()


class _CppDecode(torch.autograd.Function):
    """The fused kernel; backward gives the grid features their gradient (no gradient to xn or the weights)."""

    @staticmethod
    def forward(ctx, xn, feats, weights: tuple, bins: int, with_color: bool, kernel: ModuleType):
        sdf, rgb, masks = kernel.forward(
            xn.contiguous(), feats.contiguous(), *weights, bins, with_color, kernel_threads()
        )
        ctx.save_for_backward(rgb, masks)
        ctx.weights, ctx.bins, ctx.dim, ctx.kernel = weights, bins, feats.shape[1], kernel
        ctx.set_materialize_grads(False)  # an unused output's gradient stays None: the kernel skips its work
        return sdf, rgb  # [N], [N, 3] ([0, 3] without colour)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_sdf, grad_rgb):
        rgb, masks = ctx.saved_tensors
        empty = rgb.new_empty(0)
        grad_sdf = empty if grad_sdf is None else grad_sdf.contiguous()
        grad_rgb, rgb = (empty, empty) if grad_rgb is None or rgb.numel() == 0 else (grad_rgb.contiguous(), rgb)
        dfeats = ctx.kernel.backward(grad_sdf, grad_rgb, rgb, masks, *ctx.weights, ctx.bins, ctx.dim, kernel_threads())
        return None, dfeats, None, None, None, None


def _mlp(n_in: int, hidden: int, n_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(n_in, hidden, bias=False), nn.ReLU(inplace=True), nn.Linear(hidden, n_out, bias=False)
    )


class Decoders(nn.Module):
    """F_tau and F_phi together (their shapes are fixed by ``DecoderConfig`` and the grid's output size)."""

    def __init__(self, cfg: DecoderConfig, grid_dim: int) -> None:
        super().__init__()
        if cfg.backend not in BACKENDS:
            raise ConfigError(f"unknown decoder.backend {cfg.backend!r}; choose one of {', '.join(BACKENDS)}")
        self.cfg = cfg
        self.grid_dim = grid_dim
        self.backend = cfg.backend
        self.oneblob = OneBlob(cfg.oneblob_bins)
        blob_dim = 3 * cfg.oneblob_bins
        self.geometry = _mlp(blob_dim + grid_dim, cfg.hidden, 1 + cfg.geo_features)
        self.color = _mlp(blob_dim + cfg.geo_features, cfg.hidden, 3)
        if self.backend == "cpp":
            load_cpu_kernel()  # fail now, with the reason, rather than at the first step

    def backend_for(self, device: torch.device | str) -> str:
        """The backend that ``forward`` uses for tensors on ``device``: ``"cpp"`` or ``"torch"``."""
        device = torch.device(device)
        frozen = not any(p.requires_grad for p in self.parameters())
        if self.backend == "torch":
            return "torch"
        if self.backend == "cpp":
            if device.type != "cpu" or not frozen:
                raise ConfigError(
                    f"decoder.backend = 'cpp' needs frozen decoders on CPU tensors (got {device}, "
                    f"{'frozen' if frozen else 'trainable'}); set decoder.backend = 'auto'"
                )
            return "cpp"
        if device.type != "cpu" or not frozen:
            return "torch"
        kernel = _EXTENSION.load_or_none("decoders use the slower pure-PyTorch path")
        return "torch" if kernel is None else "cpp"

    def forward(self, xn: torch.Tensor, feats: torch.Tensor, with_color: bool = True):
        """xn [N, 3] positions normalised to [0, 1], feats [N, L*F] -> (s [N], rgb [N, 3] or None).

        Differentiable in ``feats`` (both backends) and, with the "torch" backend, in ``xn`` and the weights.
        """
        if self.backend_for(feats.device) == "cpp":
            weights = (self.geometry[0].weight, self.geometry[2].weight, self.color[0].weight, self.color[2].weight)
            sdf, rgb = _CppDecode.apply(xn, feats, weights, self.cfg.oneblob_bins, with_color, load_cpu_kernel())
            return sdf, (rgb if with_color else None)
        blob = self.oneblob(xn)  # [N, 3B]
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
