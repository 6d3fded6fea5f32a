"""Session set-up shared by every test module."""

from __future__ import annotations

import pytest

from udon_common.jit import KernelBuildError
from udon_mesh.map import decoders, hashgrid


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels():
    """Build the compiled CPU kernels of the hash grid and the decoders once, before the first test, in this process: the
    agent and peer processes the multi-process tests start then load them from the build cache instead of
    compiling them (~1 min on 2 cores) inside a test's time limit. Where they cannot be built, the code falls
    back to its numpy / torch path and the tests of the kernels themselves say why."""
    for module in (hashgrid, decoders):
        try:
            module.load_cpu_kernel()
        except KernelBuildError:
            pass
