"""HashGrid (V_Theta): layout, values and gradients of every backend against the per-level reference."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from udon_mesh.config import GridConfig
from udon_mesh.data.frame import SceneBounds
from udon_mesh.errors import ConfigError
from udon_mesh.map.hashgrid import HASH_PRIMES, HashGrid, load_cpu_kernel

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
from reference_hashgrid import ReferenceHashGrid  # noqa: E402

ROOM = SceneBounds(lo=(-1.0, 0.5, -0.25), hi=(5.0, 5.5, 2.5))  # 6 x 5 x 2.75 m (exact in float32), finest res 300
CFG = GridConfig()
HAS_CXX = shutil.which(os.environ.get("CXX", "c++")) is not None
BACKENDS = ["torch", pytest.param("cpp", marks=pytest.mark.skipif(not HAS_CXX, reason="no C++ compiler"))]


def grid(backend: str = "auto", seed: int = 0, **cfg) -> HashGrid:
    return HashGrid(replace(CFG, backend=backend, **cfg), ROOM, seed=seed)


def points(n: int, seed: int = 0) -> torch.Tensor:
    """[n + 10, 3] world points: inside the room, 10 on the bounds' corners/faces and outside (clamped)."""
    gen = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(ROOM.lo), torch.tensor(ROOM.hi)
    inside = lo + torch.rand(n, 3, generator=gen) * (hi - lo)
    special = torch.stack([lo, hi, torch.stack([hi[0], lo[1], hi[2]]), lo - 1.0, hi + 3.0, (lo + hi) / 2])
    special = torch.cat([special, torch.tensor([[1.0, 0.5, 30.0], [-9.0, 2.0, 1.0], [2.0, 5.5, 0.0]]), hi[None]])
    return torch.cat([inside, special])


def forward_backward(g: torch.nn.Module, x: torch.Tensor, grad_out: torch.Tensor):
    g.table.grad = None
    out = g(x)
    out.backward(grad_out)
    return out.detach(), g.table.grad.clone()


def test_layout_dense_then_hashed():
    g = grid("torch")
    assert g.resolutions == [16, 19, 23, 28, 34, 42, 51, 62, 76, 92, 112, 137, 166, 202, 246, 300]
    assert g.n_dense == 5  # (res + 1)^3 <= 2^16 up to res 34
    sizes = (g.level_offsets[1:] - g.level_offsets[:-1]).tolist()
    assert sizes[:5] == [4920, 8000, 13824, 24392, 42880]  # (res+1)^3 rounded up to a multiple of 8
    assert sizes[5:] == [2**16] * 11
    assert g.level_offsets[0] == 0 and g.table.shape == (g.level_offsets[-1], 2)
    assert g.output_dim == 32 and set(g.state_dict()) == {"table", "level_offsets"}

    ref = ReferenceHashGrid(CFG, ROOM)
    assert ref.resolutions == g.resolutions and torch.equal(ref.level_offsets, g.level_offsets)

    tiny = grid("torch", log2_table_size=8)  # 17^3 > 256: every level hashed
    assert tiny.n_dense == 0 and tiny.table.shape[0] == 16 * 256
    coarse = grid("torch", voxel_size=0.2)  # finest 30, 31^3 <= 2^16: every level dense
    assert coarse.resolutions[-1] == 30 and coarse.n_dense == 16
    assert coarse.table.shape[0] == sum(-(-((r + 1) ** 3) // 8) * 8 for r in coarse.resolutions)


def test_init_is_seeded_and_small():
    a, b, c = grid(seed=3), grid(seed=3), grid(seed=4)
    assert torch.equal(a.table, b.table) and not torch.equal(a.table, c.table)
    assert a.table.abs().max() <= 1e-4 and a.table.std() > 3e-5
    assert torch.equal(ReferenceHashGrid(CFG, ROOM, seed=3).table, a.table)


@pytest.mark.parametrize("backend", BACKENDS)
def test_values_and_gradients_match_reference(backend):
    x = points(4000)
    grad_out = torch.randn(x.shape[0], 32, generator=torch.Generator().manual_seed(1))
    ref = ReferenceHashGrid(CFG, ROOM, seed=0)
    g = grid(backend)
    with torch.no_grad():  # a table with O(1) entries makes value errors visible
        ref.table.normal_(generator=torch.Generator().manual_seed(2))
    g.load_state_dict(ref.state_dict())
    out_ref, grad_ref = forward_backward(ref, x, grad_out)
    out, grad = forward_backward(g, x, grad_out)
    assert out.shape == (x.shape[0], 32) and out.dtype == torch.float32
    torch.testing.assert_close(out, out_ref, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(grad, grad_ref, rtol=1e-5, atol=1e-5)
    assert torch.equal(grad != 0, grad_ref != 0)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("layout", [{"log2_table_size": 8}, {"voxel_size": 0.2}], ids=["all-hashed", "all-dense"])
def test_all_hashed_and_all_dense_match_reference(backend, layout):
    x = points(300)
    grad_out = torch.randn(x.shape[0], 32, generator=torch.Generator().manual_seed(5))
    g = grid(backend, **layout)
    assert g.n_dense == (0 if "log2_table_size" in layout else 16)
    ref = ReferenceHashGrid(replace(CFG, **layout), ROOM)
    out_ref, grad_ref = forward_backward(ref, x, grad_out)
    out, grad = forward_backward(g, x, grad_out)
    torch.testing.assert_close(out, out_ref, rtol=1e-5, atol=1e-9)
    torch.testing.assert_close(grad, grad_ref, rtol=1e-5, atol=1e-6)
    assert torch.equal(grad != 0, grad_ref != 0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_corner_points_touch_exactly_one_row_per_level(backend):
    """At lo every level reads corner (0, 0, 0) alone; at hi (and beyond) corner (res, res, res)."""
    g = grid(backend)
    off = g.level_offsets
    lo, hi = torch.tensor([ROOM.lo]), torch.tensor([ROOM.hi])
    far = hi + torch.tensor([[1.0, 2.0, 40.0]])  # outside: clamps to hi
    rows_hi = []
    for level, res in enumerate(g.resolutions):
        s = res + 1
        local = s**3 - 1 if level < g.n_dense else (res ^ res * HASH_PRIMES[1] ^ res * HASH_PRIMES[2]) % 2**16
        rows_hi.append(off[level] + local)
    for x, rows in ((lo, off[:-1]), (hi, torch.stack(rows_hi)), (far, torch.stack(rows_hi))):
        out, grad = forward_backward(g, x, torch.ones(1, 32))
        assert torch.equal(out[0], g.table.detach()[rows].reshape(-1))
        touched = grad.abs().sum(1).nonzero().flatten()
        assert torch.equal(touched, rows)
        assert torch.equal(grad[rows], torch.ones(16, 2))


def corner_rows(g: HashGrid, x: torch.Tensor) -> set[int]:
    """Table rows of the 8 cell corners of every point in every level, from the layout in plain Python."""
    rows = set()
    for xn in g.normalize(x).tolist():
        for level, res in enumerate(g.resolutions):
            cell = [min(int(v * res), res - 1) for v in xn]
            for k in range(8):
                c = [cell[d] + (k >> d & 1) for d in range(3)]
                if level < g.n_dense:
                    local = c[0] + c[1] * (res + 1) + c[2] * (res + 1) ** 2
                else:
                    local = (c[0] * HASH_PRIMES[0] ^ c[1] * HASH_PRIMES[1] ^ c[2] * HASH_PRIMES[2]) % 2**16
                rows.add(int(g.level_offsets[level]) + local)
    return rows


@pytest.mark.parametrize("backend", BACKENDS)
def test_untouched_rows_have_exactly_zero_gradient(backend):
    g = grid(backend)
    x = torch.tensor([[0.123, 1.234, 0.345], [3.21, 4.32, 1.23], [3.22, 4.33, 1.24]])  # inside cells: weights > 0
    _, grad = forward_backward(g, x, torch.randn(3, 32, generator=torch.Generator().manual_seed(0)))
    touched = set((grad != 0).all(1).nonzero().flatten().tolist())
    assert touched == corner_rows(g, x)
    assert int((grad != 0).sum()) == 2 * len(touched)  # every other entry exactly zero


@pytest.mark.parametrize("backend", BACKENDS)
def test_nan_points_give_nan_features_not_a_crash(backend):
    x = torch.tensor([[1.0, 2.0, 1.0], [float("nan"), 2.0, 1.0]])
    out = grid(backend)(x)
    assert out[0].isfinite().all() and out[1].isnan().all()


@pytest.mark.skipif(not HAS_CXX, reason="no C++ compiler")
def test_cpp_drops_zero_gradient_rows_but_nan_points_still_poison():
    """The kernel skips points with an all-zero gradient row; a NaN point still gives NaN (0 * NaN), as torch."""
    x = points(2000, seed=3)
    x[8] = torch.tensor([float("nan"), 1.0, 1.0])
    grad_out = torch.randn(x.shape[0], 32, generator=torch.Generator().manual_seed(4))
    grad_out[::2] = 0.0  # every other point adds nothing, the NaN point (8) included
    grad_out[1::4] = 0.0
    _, grad_torch = forward_backward(grid("torch"), x, grad_out)
    _, grad = forward_backward(grid("cpp"), x, grad_out)
    assert grad.isnan().any() and torch.equal(grad.isnan(), grad_torch.isnan())
    torch.testing.assert_close(grad, grad_torch, rtol=1e-5, atol=1e-6, equal_nan=True)
    assert torch.equal(grad != 0, grad_torch != 0)


@pytest.mark.skipif(not HAS_CXX, reason="no C++ compiler")
def test_cpp_backward_is_bit_identical_across_threads():
    g = grid("cpp")
    x = points(3000, seed=7)
    grad_out = torch.randn(x.shape[0], 32, generator=torch.Generator().manual_seed(7))
    threads = torch.get_num_threads()
    try:
        grads = []
        for n in (1, 2, 1):
            torch.set_num_threads(n)
            grads.append(forward_backward(g, x, grad_out)[1])
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(grads[0], grads[1]) and torch.equal(grads[0], grads[2])


def test_auto_uses_the_kernel_on_cpu_and_shapes():
    g = grid("auto")
    assert g.backend_for("cpu") == ("cpp" if HAS_CXX else "torch")
    assert g(torch.zeros(0, 3)).shape == (0, 32)
    x = points(50).requires_grad_(True)
    out = g(x)
    out.sum().backward()
    assert x.grad is None and g.table.grad is not None  # positions never get gradients
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        g(torch.zeros(4, 2))
    with pytest.raises(ConfigError, match="backend"):
        grid("cuda-magic")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu_reference():
    x = points(2000)
    grad_out = torch.randn(x.shape[0], 32, generator=torch.Generator().manual_seed(3))
    ref = ReferenceHashGrid(CFG, ROOM)
    out_ref, grad_ref = forward_backward(ref, x, grad_out)
    g = grid("auto").cuda()
    assert g.backend_for("cuda") == "torch"
    out, grad = forward_backward(g, x.cuda(), grad_out.cuda())
    torch.testing.assert_close(out.cpu(), out_ref, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(grad.cpu(), grad_ref, rtol=1e-4, atol=1e-5)


def test_without_compiler_auto_falls_back_with_one_warning(tmp_path):
    script = textwrap.dedent(
        """
        import warnings, torch
        from udon_mesh.config import GridConfig
        from udon_mesh.data.frame import SceneBounds
        from udon_mesh.map.hashgrid import HashGrid, KernelBuildError
        bounds = SceneBounds((0, 0, 0), (1, 1, 1))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            g = HashGrid(GridConfig(n_levels=4, voxel_size=0.05), bounds)
            g(torch.rand(10, 3)); g(torch.rand(10, 3))
        assert g.backend_for("cpu") == "torch"
        assert len(caught) == 1 and "no C++ compiler" in str(caught[0].message), [str(w.message) for w in caught]
        try:
            HashGrid(GridConfig(n_levels=4, voxel_size=0.05, backend="cpp"), bounds)
        except KernelBuildError as err:
            print("raised:", err)
        """
    )
    env = dict(os.environ, CXX=str(tmp_path / "no-such-c++"), TORCH_EXTENSIONS_DIR=str(tmp_path / "ext"))
    run = subprocess.run([sys.executable, "-c", script], env=env, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert "raised: no C++ compiler" in run.stdout


def test_kernel_is_cached_per_process():
    if not HAS_CXX:
        pytest.skip("no C++ compiler")
    assert load_cpu_kernel() is load_cpu_kernel()
