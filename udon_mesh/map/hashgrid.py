"""Multi-resolution hash-grid encoding V_Theta (Instant-NGP, Mueller et al. 2022, as used by Co-SLAM).

Layout (all levels in one table ``HashGrid.table`` [P, F], level l in rows ``level_offsets[l]:level_offsets[l+1]``):

- L = ``n_levels`` levels, resolution ``res_l = floor(base * b**l)`` with growth ``b = (finest / base)**(1/(L-1))``
  and ``finest = max(bounds.extent) / voxel_size`` (b is clamped to >= 1, so levels never get coarser).
- A level whose dense grid of corners fits into the table size T, ``(res_l + 1)**3 <= T``, is stored densely
  (``(res_l + 1)**3`` rows rounded up to a multiple of 8): corner (x, y, z) -> row ``x + y*s + z*s*s``, s = res_l + 1.
  Finer levels are hashed into T rows: ``(x*1 ^ y*2654435761 ^ z*805459861) mod T`` (uint32 arithmetic).

Lookup convention (shared with ``benchmarks/reference_hashgrid.py`` and ``hashgrid_cpu.cpp``):

- ``xn = clamp((x - lo) / extent, 0, 1)`` in float32 (points outside the bounds read the boundary cells);
- in level l: ``p = xn * res_l``, cell corner ``c = min(floor(p), res_l - 1)``, fraction ``f = p - c`` in [0, 1];
  corners of the cell are ``c + (i, j, k)`` for i, j, k in {0, 1}, so every corner lies in [0, res_l];
- trilinear interpolation of the 8 corner features; the output is level-major ``[N, L*F]``;
- a NaN coordinate gives NaN features (both backends), never an out-of-range read.

Backends (``GridConfig.backend``), one class: ``"torch"`` is vectorised PyTorch over all levels at once and runs on
any device; ``"cpp"`` is the OpenMP CPU kernel in ``hashgrid_cpu.cpp``, JIT-compiled once per machine; ``"auto"``
picks ``"cpp"`` for CPU tensors when the kernel builds (else ``"torch"`` with one warning) and ``"torch"`` for
CUDA tensors. Both backends give the table gradient exactly zero in every row no point touched.
"""

from __future__ import annotations

import math
from pathlib import Path
from types import ModuleType

import numpy as np
import torch
from torch import nn
from torch.autograd.function import once_differentiable

from udon_common.jit import JitExtension, KernelBuildError, kernel_threads
from udon_mesh.config import GridConfig
from udon_mesh.data.frame import SceneBounds
from udon_mesh.errors import ConfigError

__all__ = ["BACKENDS", "HASH_PRIMES", "HashGrid", "KernelBuildError", "load_cpu_kernel"]  # KernelBuildError: jit.py

HASH_PRIMES = (1, 2654435761, 805459861)  # Instant-NGP spatial hash, one prime per axis
BACKENDS = ("auto", "cpp", "torch")
_INIT_RANGE = 1e-4  # Instant-NGP / tcnn: table initialised uniform(-1e-4, 1e-4)

_KERNEL_SOURCE = Path(__file__).with_name("hashgrid_cpu.cpp")
_KERNEL_CFLAGS = ["-O3", "-fopenmp", "-ffp-contract=off"]  # no FMA contraction: same float rounding as torch
_KERNEL_LDFLAGS = ["-fopenmp"]
_COMPILE_SECONDS = 30  # measured: ~30 s on a 2-core machine; only shown in the "compiling" message


# --------------------------------------------------------------------------------------------------- layout


def _grid_resolutions(cfg: GridConfig, bounds: SceneBounds) -> list[int]:
    """Per-level resolutions ``floor(base * b**l)``, l = 0..L-1 (see module docstring), non-decreasing."""
    finest = float(max(bounds.extent)) / cfg.voxel_size
    levels = cfg.n_levels
    growth = math.exp(math.log(finest / cfg.base_resolution) / (levels - 1)) if levels > 1 else 1.0
    growth = max(growth, 1.0)
    # the 1e-9 guard keeps floor() from turning an exact finest resolution (300.0) into 299 by rounding error
    return [int(math.floor(cfg.base_resolution * growth**level * (1.0 + 1e-9))) for level in range(levels)]


def _level_sizes(resolutions: list[int], table_size: int) -> list[int]:
    """Rows per level: ``(res+1)**3`` rounded up to a multiple of 8 for dense levels, ``table_size`` if hashed."""
    return [-(-((r + 1) ** 3) // 8) * 8 if (r + 1) ** 3 <= table_size else table_size for r in resolutions]


def _check_config(cfg: GridConfig) -> None:
    if cfg.n_levels < 1 or cfg.n_features < 1 or cfg.base_resolution < 1 or cfg.voxel_size <= 0:
        raise ConfigError(
            f"grid config needs n_levels, n_features, base_resolution >= 1 and voxel_size > 0, got {cfg}; "
            "fix the [grid] section"
        )
    if not 3 <= cfg.log2_table_size <= 30:
        raise ConfigError(f"grid.log2_table_size = {cfg.log2_table_size} is outside [3, 30]; Co-SLAM uses 16")
    if cfg.backend not in BACKENDS:
        raise ConfigError(f"unknown grid.backend {cfg.backend!r}; choose one of {', '.join(BACKENDS)}")


# ------------------------------------------------------------------------------------------- compiled kernel

_EXTENSION = JitExtension(
    "udon_hashgrid_cpu",
    _KERNEL_SOURCE,
    _KERNEL_CFLAGS,
    _KERNEL_LDFLAGS,
    what="hash-grid CPU kernel",
    hint="check the compiler, or set grid.backend = 'torch'",
    compile_seconds=_COMPILE_SECONDS,
)


def load_cpu_kernel() -> ModuleType:
    """The compiled CPU kernel (built on first call per machine, cached per process); raises KernelBuildError."""
    return _EXTENSION.load()


def _kernel_or_none() -> ModuleType | None:
    """The kernel for backend "auto", or None after one warning that says why it is not used."""
    return _EXTENSION.load_or_none("hash grid uses the slower pure-PyTorch path on CPU")


# ---------------------------------------------------------------------------------------- torch backend


def _torch_cells(xn: torch.Tensor, levels: torch.Tensor, n_dense: int, hash_mask: int):
    """Corner rows and weights of every point in every level, all levels at once.

    xn [N, 3] float32 in [0, 1]; levels [L, 3] int64 (res, offset, stride) ->
    rows [N, L, 8] int64, weights [N, L, 8] float32 (corner k: bit 0 -> x+1, bit 1 -> y+1, bit 2 -> z+1).
    """
    n = xn.shape[0]
    res = levels[:, 0].to(xn.dtype)  # [L]
    pos = xn[:, None, :] * res[None, :, None]  # [N, L, 3]
    corner = torch.minimum(pos.floor(), (res - 1)[None, :, None]).nan_to_num_(0.0)  # [N, L, 3]; NaN reads 0
    frac = pos - corner  # [N, L, 3]
    c = corner.long()
    cc = torch.stack((c, c + 1), dim=-1)  # [N, L, 3, 2] corner coordinate per axis
    cx, cy, cz = cc.unbind(2)  # each [N, L, 2]
    s = levels[:n_dense, 2][None, :, None]  # [1, Ld, 1] dense strides
    dense = (
        cz[:, :n_dense, :, None, None] * (s * s)[..., None, None]
        + (cy[:, :n_dense] * s)[:, :, None, :, None]
        + cx[:, :n_dense, None, None, :]
    )  # [N, Ld, 2(z), 2(y), 2(x)]
    hashed = (
        (cz[:, n_dense:, :, None, None] * HASH_PRIMES[2])
        ^ (cy[:, n_dense:, None, :, None] * HASH_PRIMES[1])
        ^ cx[:, n_dense:, None, None, :]
    ) & hash_mask  # [N, Lh, 2, 2, 2]
    rows = torch.cat((dense, hashed), dim=1).reshape(n, -1, 8) + levels[:, 1][None, :, None]  # [N, L, 8]
    ww = torch.stack((1 - frac, frac), dim=-1)  # [N, L, 3, 2]
    wx, wy, wz = ww.unbind(2)  # each [N, L, 2]
    weights = (wz[..., :, None, None] * wy[..., None, :, None]) * wx[..., None, None, :]  # [N, L, 2, 2, 2]
    return rows, weights.reshape(n, -1, 8)


class _TorchEncode(torch.autograd.Function):
    """Vectorised PyTorch lookup; backward scatters with index_add_ (zero in untouched rows)."""

    @staticmethod
    def forward(ctx, xn, table, levels, n_dense: int, hash_mask: int):
        rows, weights = _torch_cells(xn, levels, n_dense, hash_mask)  # [N, L, 8] each
        feats = table[rows]  # [N, L, 8, F]
        out = (feats * weights[..., None]).sum(dim=2)  # [N, L, F]
        ctx.save_for_backward(rows, weights)
        ctx.table_shape = table.shape
        return out.reshape(xn.shape[0], -1)  # [N, L*F]

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        rows, weights = ctx.saved_tensors
        n_rows, n_feat = ctx.table_shape
        g = grad_out.reshape(rows.shape[0], rows.shape[1], 1, n_feat) * weights[..., None]  # [N, L, 8, F]
        grad_table = torch.zeros(n_rows, n_feat, dtype=g.dtype, device=g.device)
        grad_table.index_add_(0, rows.reshape(-1), g.reshape(-1, n_feat))
        return None, grad_table, None, None, None


class _CppEncode(torch.autograd.Function):
    """Compiled CPU kernel on world points (it normalises them itself); backward recomputes the cells."""

    @staticmethod
    def forward(ctx, x, box, table, levels, hash_mask: int, kernel: ModuleType):
        ctx.save_for_backward(x, box, levels)
        ctx.hash_mask, ctx.kernel, ctx.table_shape = hash_mask, kernel, table.shape
        return kernel.forward(x, box, table, levels, hash_mask, kernel_threads())  # [N, L*F]

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        x, box, levels = ctx.saved_tensors
        n_rows, n_feat = ctx.table_shape
        grad_out = grad_out.contiguous()
        grad_table = ctx.kernel.backward(x, box, grad_out, levels, ctx.hash_mask, n_rows, n_feat, kernel_threads())
        return None, None, grad_table, None, None, None


# ------------------------------------------------------------------------------------------------ module


class HashGrid(nn.Module):
    """V_Theta: world points [N, 3] -> multi-resolution features [N, L*F] (level-major); see the module docstring.

    Attributes: ``table`` [P, F] parameter (all levels), ``level_offsets`` [L+1] buffer (level l owns rows
    ``level_offsets[l]:level_offsets[l+1]``), ``resolutions`` (L ints), ``n_dense`` (levels 0..n_dense-1 are
    dense, the rest hashed), ``output_dim`` = L*F. The state_dict holds ``table`` and ``level_offsets``.
    Thread-safe for concurrent forwards from several Python threads (the kernel releases the GIL).
    """

    def __init__(self, cfg: GridConfig, bounds: SceneBounds, seed: int = 0) -> None:
        super().__init__()
        _check_config(cfg)
        self.cfg = cfg
        self.backend = cfg.backend
        table_size = 2**cfg.log2_table_size  # T
        self.hash_mask = table_size - 1
        self.resolutions = _grid_resolutions(cfg, bounds)  # [L] ints, non-decreasing
        sizes = _level_sizes(self.resolutions, table_size)
        self.n_dense = sum((r + 1) ** 3 <= table_size for r in self.resolutions)  # dense levels come first
        offsets = [0]
        for size in sizes:
            offsets.append(offsets[-1] + size)
        self.output_dim = cfg.n_levels * cfg.n_features

        gen = torch.Generator().manual_seed(seed)
        table = torch.rand(offsets[-1], cfg.n_features, generator=gen) * (2 * _INIT_RANGE) - _INIT_RANGE
        self.table = nn.Parameter(table)  # [P, F]
        self.register_buffer("level_offsets", torch.tensor(offsets, dtype=torch.long))  # [L+1]
        strides = [r + 1 if level < self.n_dense else 0 for level, r in enumerate(self.resolutions)]
        levels = torch.tensor(list(zip(self.resolutions, offsets[:-1], strides)), dtype=torch.long)
        self.register_buffer("_levels", levels, persistent=False)  # [L, 3] (res, offset, stride; 0 = hashed)
        box = torch.tensor(np.stack([bounds.lo, bounds.extent]), dtype=torch.float32)  # [2, 3] (lo, extent)
        self.register_buffer("_box", box, persistent=False)
        if self.backend == "cpp":
            load_cpu_kernel()  # fail now, with the reason, rather than at the first step

    def level_rows(self) -> list[int]:
        """Rows of each level's part of ``table`` (L ints)."""
        return self.level_offsets.diff().tolist()

    def backend_for(self, device: torch.device | str) -> str:
        """The backend that ``forward`` uses for tensors on ``device``: ``"cpp"`` or ``"torch"``."""
        device = torch.device(device)
        if self.backend == "torch":
            return "torch"
        if self.backend == "cpp":
            if device.type != "cpu":
                raise ConfigError(
                    f"grid.backend = 'cpp' runs on CPU tensors only, got {device}; set grid.backend = 'auto'"
                )
            return "cpp"
        return "cpp" if device.type == "cpu" and _kernel_or_none() is not None else "torch"

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """World points x [N, 3] metres -> [N, 3] float32 in [0, 1] (clamped at the bounds)."""
        return ((x.to(torch.float32) - self._box[0]) / self._box[1]).clamp(0.0, 1.0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """World points x [N, 3] (no gradient) -> features [N, L*F], level 0 first; differentiable in ``table``."""
        if x.dim() != 2 or x.shape[1] != 3:
            raise ValueError(f"HashGrid expects points of shape [N, 3], got {list(x.shape)}")
        x = x.detach()
        if self.backend_for(x.device) == "cpp":
            x = x.to(torch.float32).contiguous()  # [N, 3]; the kernel applies `normalize` itself
            return _CppEncode.apply(x, self._box, self.table, self._levels, self.hash_mask, load_cpu_kernel())
        xn = self.normalize(x)  # [N, 3]
        return _TorchEncode.apply(xn, self.table, self._levels, self.n_dense, self.hash_mask)

    def extra_repr(self) -> str:
        return (
            f"levels={len(self.resolutions)}, features={self.cfg.n_features}, res={self.resolutions[0]}.."
            f"{self.resolutions[-1]}, dense_levels={self.n_dense}, rows={self.table.shape[0]}, backend={self.backend}"
        )
