"""Session set-up shared by every test module."""

from __future__ import annotations

import pytest

from udon_mesh.kernels import prepare_cpu_kernels


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels():
    """Build the map's compiled CPU kernels once, before the first test, in this process: the agent and peer
    processes the multi-process tests start then load them from the build cache instead of compiling them
    (~1 min on 2 cores) inside a test's time limit. Where they cannot be built, the code falls back to its
    torch path and the tests of the kernels themselves say why."""
    prepare_cpu_kernels()
