"""udon_mesh.optim.adam against torch.optim.Adam(fused=True): the same bits, and checkpoints load either way."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from udon_mesh.optim.adam import Adam

HYPER = {"lr": 0.01, "betas": (0.9, 0.99), "eps": 1e-15}  # Co-SLAM's


def grads(step: int, shapes) -> list[torch.Tensor | None]:
    g = torch.Generator().manual_seed(step)
    out = [torch.randn(*s, generator=g) * torch.rand(*s, generator=g).lt(0.7) for s in shapes]
    if step % 3 == 2:
        out[1] = None  # a parameter without a gradient in this step is left alone
    return out


def run(opt, params, steps: range) -> None:
    for t in steps:
        opt.zero_grad()
        for p, g in zip(params, grads(t, [p.shape for p in params])):
            p.grad = None if g is None else g.clone()
        opt.step()


def fresh() -> list[torch.nn.Parameter]:
    g = torch.Generator().manual_seed(0)
    return [torch.nn.Parameter(torch.randn(1000, 2, generator=g)), torch.nn.Parameter(torch.randn(7, generator=g))]


def test_steps_are_torchs_fused_adam_bit_for_bit():
    ours, theirs = fresh(), fresh()
    run(Adam(ours, **HYPER), ours, range(12))
    run(torch.optim.Adam(theirs, fused=True, **HYPER), theirs, range(12))
    for a, b in zip(ours, theirs):
        assert torch.equal(a, b)


def test_checkpoints_load_from_and_into_torchs_adam_and_resume_exactly():
    straight = fresh()
    run(Adam(straight, **HYPER), straight, range(10))
    # torch's Adam for 5 steps, its state into ours, 5 more
    params = fresh()
    torch_opt = torch.optim.Adam(params, fused=True, **HYPER)
    run(torch_opt, params, range(5))
    ours = Adam(params, **HYPER)
    ours.load_state_dict(torch_opt.state_dict())
    run(ours, params, range(5, 10))
    assert all(torch.equal(a, b) for a, b in zip(params, straight))
    # and ours into torch's
    params = fresh()
    ours = Adam(params, **HYPER)
    run(ours, params, range(5))
    torch_opt = torch.optim.Adam(params, fused=True, **HYPER)
    torch_opt.load_state_dict(ours.state_dict())
    run(torch_opt, params, range(5, 10))
    assert all(torch.equal(a, b) for a, b in zip(params, straight))


def test_bad_hyper_parameters_and_mismatched_state_are_clear_errors():
    params = fresh()
    with pytest.raises(ValueError, match="lr > 0"):
        Adam(params, lr=0.0, betas=(0.9, 0.99), eps=1e-15)
    other = [torch.nn.Parameter(torch.zeros(3, 2)), torch.nn.Parameter(torch.zeros(7))]
    donor = Adam(other, **HYPER)
    run(donor, other, range(1))
    with pytest.raises(ValueError, match="moments of shape"):
        Adam(params, **HYPER).load_state_dict(donor.state_dict())
    with pytest.raises(ValueError, match="for 1 parameters"):
        Adam(params, **HYPER).load_state_dict(Adam(params[:1], **HYPER).state_dict())


def test_a_mapper_step_does_not_import_torch_dynamo():
    """Building a torch.optim optimiser imports torch._dynamo (hundreds of modules, tens of MB per process)."""
    code = (
        "import sys, torch\n"
        "from udon_mesh.config import MapConfig\n"
        "from udon_mesh.data.synthetic import SyntheticRoom\n"
        "from udon_mesh.optim.mapper import Mapper\n"
        "room = SyntheticRoom(width=32, height=24, n_frames=2)\n"
        "m = Mapper(MapConfig(), room.bounds)\n"
        "m.add_frame(room[0]); m.primal_step()\n"
        "print('torch._dynamo' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip().splitlines()[-1] == "False", out.stdout + out.stderr
