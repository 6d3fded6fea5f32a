"""The compiled CPU kernels (hash grid; one-blob + decoders; a primal step's element-wise parts; map payloads;
budgets; the plausibility screen), built together ahead of use.

A driver that starts N agent processes calls :func:`prepare_cpu_kernels` once first, so the agents load the
kernels from the build cache (``~/.cache/torch_extensions``) instead of each compiling them on a fresh machine.
"""

from __future__ import annotations

from transport.codec import maps
from udon_common.jit import KernelBuildError
from udon_mesh.exchange import bounds, budget
from udon_mesh.map import decoders, hashgrid
from udon_mesh.optim import kernel


def prepare_cpu_kernels() -> list[str]:
    """Build (or load) every compiled CPU kernel; the reasons of those that cannot be built (their callers then
    use the pure-PyTorch or numpy path)."""
    failures = []
    for module in (hashgrid, decoders, kernel, maps, budget, bounds):
        try:
            module.load_cpu_kernel()
        except KernelBuildError as err:
            failures.append(str(err))
    return failures
