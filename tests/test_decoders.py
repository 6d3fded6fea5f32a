"""Decoders' backends: the fused CPU kernel ("cpp") against the pure-PyTorch reference ("torch")."""

from __future__ import annotations

import os
import shutil
from dataclasses import replace

import pytest
import torch

from udon_mesh.config import DecoderConfig, MapConfig
from udon_mesh.data.frame import SceneBounds
from udon_mesh.errors import ConfigError
from udon_mesh.map.decoders import Decoders
from udon_mesh.map.field import NeuralField

HAS_CXX = shutil.which(os.environ.get("CXX", "c++")) is not None
pytestmark = pytest.mark.skipif(not HAS_CXX, reason="no C++ compiler: the kernel cannot be built")
SHAPES = {
    "default": (DecoderConfig(), 32),
    "odd": (DecoderConfig(oneblob_bins=5, hidden=37, geo_features=6), 12),  # two mask words, ragged blocks
}


def pair(cfg: DecoderConfig, grid_dim: int, seed: int = 0) -> tuple[Decoders, Decoders]:
    """(torch, cpp) decoders with the same random frozen weights (std 0.3: O(1) activations)."""
    ref, fast = Decoders(replace(cfg, backend="torch"), grid_dim), Decoders(replace(cfg, backend="cpp"), grid_dim)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in ref.parameters():
            p.normal_(std=0.3, generator=gen)
    fast.load_state_dict(ref.state_dict())
    return ref.requires_grad_(False), fast.requires_grad_(False)


def inputs(n: int, grid_dim: int, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """xn [n, 3] in [0, 1] (corners included), feats [n, D] of O(1)."""
    gen = torch.Generator().manual_seed(seed)
    xn = torch.rand(n, 3, generator=gen)
    xn[:2] = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    return xn, torch.randn(n, grid_dim, generator=gen)


def run(dec: Decoders, xn, feats, grad_sdf, grad_rgb, with_color=True):
    """(sdf, rgb, d feats) of sum(sdf * grad_sdf) + sum(rgb * grad_rgb); grad_rgb None: rgb unused."""
    f = feats.clone().requires_grad_(True)
    sdf, rgb = dec(xn, f, with_color=with_color)
    loss = (sdf * grad_sdf).sum() + (0.0 if grad_rgb is None else (rgb * grad_rgb).sum())
    loss.backward()
    return sdf.detach(), None if rgb is None else rgb.detach(), f.grad


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("with_color", [True, False])
def test_values_and_feature_gradients_match_torch(shape, with_color):
    cfg, dim = SHAPES[shape]
    ref, fast = pair(cfg, dim)
    xn, feats = inputs(1000, dim)
    gen = torch.Generator().manual_seed(2)
    grad_sdf, grad_rgb = torch.randn(1000, generator=gen), torch.randn(1000, 3, generator=gen)
    grad_sdf[::3], grad_rgb[::3] = 0.0, 0.0  # points without a gradient: an exactly zero row
    grad_rgb[1::3] = 0.0
    grad_rgb = grad_rgb if with_color else None
    want, got = (
        run(ref, xn, feats, grad_sdf, grad_rgb, with_color),
        run(fast, xn, feats, grad_sdf, grad_rgb, with_color),
    )
    assert got[0].shape == (1000,) and (got[1] is None) == (not with_color) and got[2].shape == (1000, dim)
    for a, b in zip(want, got):
        if a is not None:
            torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5)
    assert torch.equal(got[2] == 0, want[2] == 0) and bool((got[2][::3] == 0).all())


def test_an_unused_colour_output_and_nan_points_match_torch():
    ref, fast = pair(DecoderConfig(), 32)
    xn, feats = inputs(200, 32)
    xn[5, 1] = float("nan")  # a NaN point: NaN outputs, and its zero upstream gradient still gives NaN (0 * NaN)
    grad_sdf = torch.randn(200, generator=torch.Generator().manual_seed(3))
    grad_sdf[5] = 0.0
    for grad_rgb in (None, torch.zeros(200, 3)):
        want, got = run(ref, xn, feats, grad_sdf, grad_rgb), run(fast, xn, feats, grad_sdf, grad_rgb)
        for a, b in zip(want, got):
            torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5, equal_nan=True)
    assert got[0][5].isnan() and got[1][5].isnan().all() and got[2][5].isnan().all()


def test_kernel_is_bit_identical_across_threads():
    _, fast = pair(DecoderConfig(), 32)
    xn, feats = inputs(3000, 32)
    grad_sdf, grad_rgb = torch.ones(3000), torch.full((3000, 3), 0.5)
    threads = torch.get_num_threads()
    try:
        outs = []
        for n in (1, 2):
            torch.set_num_threads(n)
            outs.append(run(fast, xn, feats, grad_sdf, grad_rgb))
    finally:
        torch.set_num_threads(threads)
    assert all(torch.equal(a, b) for a, b in zip(*outs))


def test_field_backends_agree_on_world_points():
    """NeuralField end to end: grid + decoders, the grid table's gradient included."""
    cfg = MapConfig()
    bounds = SceneBounds((-1.0, 0.0, -0.5), (3.0, 2.5, 2.0))
    ref_dec, fast_dec = pair(cfg.decoder, 32, seed=4)
    fields = [NeuralField(cfg, bounds, dec) for dec in (ref_dec, fast_dec)]
    x = torch.rand(2000, 3, generator=torch.Generator().manual_seed(5)) * 4.0 - 1.0  # some outside the bounds
    results = []
    for field in fields:
        with torch.no_grad():
            field.grid.table.normal_(std=0.1, generator=torch.Generator().manual_seed(6))
        sdf, rgb = field(x)
        (sdf.square().sum() + rgb.sum()).backward()
        results.append((sdf.detach(), rgb.detach(), field.grid.table.grad))
    for a, b in zip(*results):
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5)
    assert torch.equal(results[0][2] != 0, results[1][2] != 0)


def test_backend_choice_and_errors():
    dec = Decoders(DecoderConfig(), 32)  # trainable (fresh weights): auto uses torch, which trains them
    assert dec.backend_for("cpu") == "torch"
    dec.requires_grad_(False)
    assert dec.backend_for("cpu") == "cpp" and dec.backend_for("meta") == "torch"
    trainable = Decoders(replace(DecoderConfig(), backend="cpp"), 32)
    with pytest.raises(ConfigError, match="frozen decoders on CPU"):
        trainable(torch.rand(4, 3), torch.rand(4, 32))
    with pytest.raises(ConfigError, match="backend"):
        Decoders(replace(DecoderConfig(), backend="cuda-magic"), 32)
