"""The primal step's element-wise kernel ("cpp") against the PyTorch reference ("torch"): sample depths, rendering
losses, total variation, and whole mapping steps with every kernel against the pure-PyTorch mapper."""

from __future__ import annotations

import os
import shutil
from dataclasses import replace

import pytest
import torch

from udon_mesh.config import MapConfig
from udon_mesh.data.synthetic import SyntheticRoom
from udon_mesh.optim.kernel import load_cpu_kernel
from udon_mesh.optim.losses import rendering_losses, total_variation
from udon_mesh.optim.mapper import Mapper
from udon_mesh.optim.rays import RayBatch, sample_depths

pytestmark = pytest.mark.skipif(shutil.which(os.environ.get("CXX", "c++")) is None, reason="no C++ compiler")
CFG = MapConfig()


def depths(n: int, seed: int) -> torch.Tensor:
    """[n] depths: most inside (near, far), every 5th missing, some at and beyond the ends."""
    d = torch.rand(n, generator=torch.Generator().manual_seed(seed)) * 6.0 - 0.5
    d[::5] = 0.0
    d[1:4] = torch.tensor([CFG.render.far, CFG.render.far + 0.05, 0.05])
    return d


def test_sample_depths_are_the_same_bits_from_the_same_random_numbers():
    d = depths(3000, seed=1)
    for render in (CFG.render, replace(CFG.render, n_stratified=3, n_surface=1), replace(CFG.render, n_surface=0)):
        ref = sample_depths(d, render, torch.Generator().manual_seed(2), "torch")
        fast = sample_depths(d, render, torch.Generator().manual_seed(2), "cpp")
        assert torch.equal(ref, fast)


def rays_and_samples(n_rays: int, n_samples: int, seed: int):
    """Rays with depth (and some without), a noisy SDF crossing zero near each depth, random colours; a ray far in
    front of every surface (sigmoids underflow) and one far behind."""
    gen = torch.Generator().manual_seed(seed)
    d = depths(n_rays, seed)
    rays = RayBatch(
        torch.zeros(n_rays, 3), torch.randn(n_rays, 3, generator=gen), torch.rand(n_rays, 3, generator=gen), d
    )
    z = sample_depths(d, replace(CFG.render, n_stratified=n_samples - 11), gen, "torch")
    sdf = ((d[:, None] - z) / CFG.render.truncation).clamp(-3, 3) + 0.3 * torch.randn(z.shape, generator=gen)
    sdf[5], sdf[6] = 95.0, -95.0
    return rays, z, sdf, torch.rand(*z.shape, 3, generator=gen)


@pytest.mark.parametrize("n_samples", [43, 12])
def test_rendering_losses_and_gradients_match_the_reference(n_samples):
    rays, z, sdf0, rgb0 = rays_and_samples(1500, n_samples, seed=3)
    loss_cfg = replace(CFG.loss, rgb_missing_depth=0.4)  # rays without depth weigh their colour error
    results = []
    for backend in ("torch", "cpp"):
        sdf, rgb = sdf0.clone().requires_grad_(), rgb0.clone().requires_grad_()
        terms = rendering_losses(sdf, rgb, z, rays, loss_cfg, CFG.render.truncation, backend)
        # different weights per term, so a term's gradient going to another term's place is seen
        total = sum((i + 1.0) * t for i, t in enumerate(terms.values()))
        results.append((terms, *torch.autograd.grad(total, (sdf, rgb))))
    (ref, ref_dsdf, ref_drgb), (fast, fast_dsdf, fast_drgb) = results
    assert list(ref) == list(fast) == ["rgb", "depth", "sdf", "free_space"]
    for name in ref:
        torch.testing.assert_close(fast[name], ref[name], rtol=2e-6, atol=0.0)
    for a, b in ((ref_dsdf, fast_dsdf), (ref_drgb, fast_drgb)):
        # sums of a ray's samples in another order: errors of float32 rounding of the largest terms
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-7 * float(a.abs().max()))
        # the same exact zeros (Eq. 4's counters see the same entries), but where a ray's terms cancel (one sample
        # inside the cut): there either may round to zero or leave a residue of the last bits
        differ = (a == 0) != (b == 0)
        assert int((a == 0).sum()) > a.numel() // 10 and int(differ.sum()) <= a.numel() // 1000
        assert float(torch.where(differ, (a - b).abs(), 0.0).max()) <= 1e-8 * float(a.abs().max())
    assert bool((ref_drgb[5] == 0).all()) and bool((ref_drgb[7] != 0).any())  # underflowing weights: no colour


def test_total_variation_matches_the_reference():
    gen = torch.Generator().manual_seed(4)
    for shape in ((32, 32, 32, 32), (5, 5, 5, 7), (2, 2, 2, 1), (1, 1, 1, 3)):
        f0 = torch.randn(*shape, generator=gen) * 1e-3
        results = []
        for backend in ("torch", "cpp"):
            f = f0.clone().requires_grad_()
            tv = total_variation(f, backend)
            results.append((tv.detach(), *torch.autograd.grad(3.5 * tv, f)))
        (ref, ref_grad), (fast, fast_grad) = results
        torch.testing.assert_close(fast, ref, rtol=1e-5, atol=0.0)
        # six differences summed in another order: rounding of the largest, where they nearly cancel
        torch.testing.assert_close(fast_grad, ref_grad, rtol=1e-5, atol=1e-6 * float(ref_grad.abs().max()))
    assert float(total_variation(torch.ones(3, 3, 3, 2), "cpp")) == 0.0


def test_counters_count_non_zero_gradients_in_place():
    grad = torch.tensor([[0.0, -0.0], [1e-40, float("nan")], [-3.0, float("inf")]])
    counters = torch.tensor([[5, 0], [1, 2], [0, 7]], dtype=torch.int32)
    load_cpu_kernel().count_nonzero(counters, grad, 2)
    assert counters.tolist() == [[5, 0], [2, 3], [1, 8]]  # what counters.add_(grad != 0) gives


def test_kernel_refuses_wrong_shapes_clearly():
    kernel = load_cpu_kernel()
    with pytest.raises(RuntimeError, match=r"\[n, n, n, C\]"):
        kernel.tv_forward(torch.zeros(4, 4, 3, 2), 1)
    with pytest.raises(RuntimeError, match=r"sdf and z \[R, S\]"):
        kernel.render_losses_forward(
            torch.zeros(4, 5), torch.zeros(4, 5, 3), torch.zeros(4, 6), torch.zeros(4, 3), torch.zeros(4), 0.1, 1.0, 1
        )
    with pytest.raises(RuntimeError, match="one shape"):
        kernel.count_nonzero(torch.zeros(4, 2, dtype=torch.int32), torch.zeros(4, 3), 1)
    with pytest.raises(ValueError, match="unknown backend"):
        total_variation(torch.zeros(2, 2, 2, 1), "gpu-magic")


def test_mapping_steps_with_every_kernel_follow_the_pure_pytorch_mapper():
    """Grid, decoders and these kernels against the pure-PyTorch mapper: the same counters, the same map but for
    entries whose gradient is a rounding residue (Adam's normalised step turns its sign into a step of lr: ~100 of
    1.6M entries here, with or without this kernel, from the grid's and decoders' kernels alone as much)."""
    ds = SyntheticRoom(width=64, height=48, n_frames=12)
    mappers = []
    for backend in ("torch", "cpp"):
        cfg = replace(
            CFG,
            grid=replace(CFG.grid, backend=backend),
            decoder=replace(CFG.decoder, backend=backend),
            mapper=replace(CFG.mapper, rays_per_step=256),
            loss=replace(CFG.loss, smooth_points=8),  # the 32^3 cube is most of a pure-PyTorch step
        )
        mapper = Mapper(cfg, ds.bounds)
        for i in range(0, 12, 3):
            mapper.add_frame(ds[i])
            stats = [mapper.primal_step(None) for _ in range(2)]
        mappers.append((mapper, stats[-1]))
    (ref, ref_stats), (fast, fast_stats) = mappers
    assert fast.field.compiled("cpu") and not ref.field.compiled("cpu")
    assert torch.equal(fast.counters, ref.counters)
    off = (fast.theta - ref.theta).abs() > 1e-5
    assert int(off.sum()) <= off.numel() // 5000
    for name, value in ref_stats.items():
        assert fast_stats[name] == pytest.approx(value, rel=1e-3, abs=1e-9), name
