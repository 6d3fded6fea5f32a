"""The compiled kernel of a primal step's element-wise parts: sample depths, rendering losses, smoothness, counters.

``objective_cpu.cpp`` (OpenMP), JIT-compiled once per machine. Each part has one switch, ``BACKENDS``: ``"torch"``
is the reference and runs on any device, ``"cpp"`` the kernel (CPU tensors), ``"auto"`` the kernel when it builds
(else the reference, after one warning). The mapper picks ``"auto"`` where its field runs compiled kernels.
"""

from __future__ import annotations

from pathlib import Path
from types import ModuleType

from udon_common.jit import JitExtension

BACKENDS = ("auto", "cpp", "torch")

_EXTENSION = JitExtension(
    "udon_objective_cpu",
    Path(__file__).with_name("objective_cpu.cpp"),
    ["-O3", "-fopenmp"],
    ["-fopenmp"],
    what="primal-step CPU kernel",
    hint="check the compiler, or set grid.backend = 'torch'",
    compile_seconds=25,
)


def load_cpu_kernel() -> ModuleType:
    """The compiled kernel (built on first call per machine, cached per process); raises KernelBuildError."""
    return _EXTENSION.load()


def kernel_for(backend: str, what: str) -> ModuleType | None:
    """The kernel for ``backend`` (one of BACKENDS), or None for the reference; ``what`` names the part in the
    warning given once when "auto" cannot build it."""
    return _EXTENSION.for_backend(backend, BACKENDS, f"{what} use the slower PyTorch path")
