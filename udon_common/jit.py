"""C++ extensions compiled on first use (torch.utils.cpp_extension), once per machine, cached per process.

The hash grid (``udon_mesh/map/hashgrid_cpu.cpp``), the decoders (``udon_mesh/map/decoders_cpu.cpp``), a primal
step's element-wise parts (``udon_mesh/optim/objective_cpu.cpp``), the map payloads' sections and whole-map
passes (``transport/codec/sections_cpu.cpp``, ``entries_cpu.cpp``), the budgets and the plausibility screen
(``udon_mesh/exchange/budget_cpu.cpp``, ``bounds_cpu.cpp``) each have one :class:`JitExtension`. Its name changes with the source, the flags, torch, python and the machine, so a
build never goes stale; it lives in ``$TORCH_EXTENSIONS_DIR`` (or torch's default root) / udon_mesh / <name>.
Callers that have a pure Python path use :meth:`JitExtension.load_or_none`, which warns once and returns None
when the build fails (no compiler, no ninja, ...).

Threads: a kernel runs on :func:`kernel_threads` threads, torch's intra-op count unless :func:`kernels_only` holds
the pool for the compiled kernels alone (a mapping step, see there).
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import platform
import shutil
import sys
import threading
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import ModuleType

import torch
from torch.utils import cpp_extension

from udon_common.errors import UdonError

PYBIND_KERNEL_HEADER = Path(__file__).with_name("pybind_kernel.h")  # what the pybind11 kernels share
STALE_LOCK_FACTOR = 20  # a build lock older than this many expected build times was left by a killed build
_POOL = threading.local()  # .threads: the pool size held by kernels_only on this thread (0 or absent: none)


def kernel_threads() -> int:
    """Threads for a compiled kernel called now on this thread: those held by :func:`kernels_only`, else torch's."""
    return getattr(_POOL, "threads", 0) or torch.get_num_threads()


@contextmanager
def kernels_only() -> Iterator[None]:
    """Inside, torch's own ops run on the calling thread and only the compiled kernels use torch's thread count.

    On a machine busy with other work every OpenMP parallel region waits for each pool thread to be scheduled,
    and a mapping step opens ~140 of them, nearly all for element-wise ops over ~88k values that take tens of
    microseconds. Measured (2 threads, load average 12-14, benchmarks/bench_mapping_step.py settings): 3.66 s
    per step with every op parallel, 1.13 s with the small ops on one thread. Only this thread's settings
    change (OpenMP's and MKL's thread counts are per thread); nesting is harmless.
    """
    threads = torch.get_num_threads()
    if threads == 1 or getattr(_POOL, "threads", 0):
        yield
        return
    _POOL.threads = threads
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)
        _POOL.threads = 0


class KernelBuildError(UdonError):
    """A compiled CPU kernel could not be built or loaded."""


class JitExtension:
    """One C++ source file built into a Python module the first time :meth:`load` is called; ``headers``: the
    project headers it includes by name (their folders go on the include path, their bytes into :meth:`name`)."""

    def __init__(
        self,
        prefix: str,
        source: Path,
        cflags: list[str],
        ldflags: list[str],
        *,
        what: str,
        hint: str,
        compile_seconds: int,
        headers: tuple[Path, ...] = (),
    ) -> None:
        self.prefix, self.source, self.headers = prefix, source, tuple(headers)  # name prefix; the .cpp; its .h
        self.cflags, self.ldflags = list(cflags), list(ldflags)  # our own copies: see _build
        self.what = what  # "hash-grid CPU kernel": named in messages
        self.hint = hint  # what to do when the build fails ("check the compiler, or set ...")
        self.compile_seconds = compile_seconds  # measured on a 2-core machine; only shown while compiling
        self._lock = threading.Lock()
        self._module: ModuleType | None = None
        self._error: KernelBuildError | None = None
        self._warned = False

    def name(self) -> str:
        """Extension name: changes with the source, its headers, the flags, torch and python, so builds never go
        stale."""
        key = hashlib.sha256(self.source.read_bytes())
        for header in self.headers:
            key.update(header.read_bytes())
        key.update(repr((self.cflags, self.ldflags, torch.__version__, sys.version, platform.machine())).encode())
        return f"{self.prefix}_{key.hexdigest()[:12]}"

    def build_dir(self) -> Path:
        """Deterministic build folder: ``$TORCH_EXTENSIONS_DIR`` (or torch's default root) / udon_mesh / <name>."""
        root = os.environ.get("TORCH_EXTENSIONS_DIR") or cpp_extension.get_default_build_root()
        return Path(root) / "udon_mesh" / self.name()

    def load(self) -> ModuleType:
        """The compiled module (built on first call per machine, cached per process); raises KernelBuildError."""
        with self._lock:
            if self._module is None and self._error is None:
                try:
                    self._module = self._build()
                except KernelBuildError as err:
                    self._error = err
                except Exception as err:  # compiler / linker / import failures all mean "no kernel here"
                    reason = " ".join(str(err).split())[:500]
                    self._error = KernelBuildError(
                        f"building the {self.what} failed ({type(err).__name__}: {reason}); {self.hint}"
                    )
            if self._error is not None:
                raise self._error
            return self._module  # type: ignore[return-value]

    def load_or_none(self, fallback: str) -> ModuleType | None:
        """The module, or None after one warning "``fallback``: <why>" (``fallback`` names the slower path)."""
        try:
            return self.load()
        except KernelBuildError as err:
            if not self._warned:
                self._warned = True
                warnings.warn(f"{fallback}: {err}", RuntimeWarning, stacklevel=3)
            return None

    def for_backend(self, backend: str, backends: tuple[str, ...], fallback: str) -> ModuleType | None:
        """The module for a backend switch ``backends`` = ("auto", "cpp", <the pure path>): "cpp" loads it (or
        raises KernelBuildError), "auto" too or warns once "``fallback``: <why>" and gives None, the pure path None.
        ValueError for a name not in ``backends``."""
        if backend not in backends:
            raise ValueError(f"unknown backend {backend!r}; choose one of {backends}")
        if backend == "cpp":
            return self.load()
        return self.load_or_none(fallback) if backend == "auto" else None

    def _clear_stale_lock(self, lock: Path) -> None:
        try:
            age = time.time() - lock.stat().st_mtime
        except FileNotFoundError:
            return
        if age > STALE_LOCK_FACTOR * self.compile_seconds:
            print(
                f"removing a stale build lock of the {self.what} ({age:.0f} s old, left by a killed build): {lock}",
                file=sys.stderr,
            )
            lock.unlink(missing_ok=True)

    def _build(self) -> ModuleType:
        name, build_dir = self.name(), self.build_dir()
        library = build_dir / f"{name}{cpp_extension.LIB_EXT}"
        if library.exists() and not (build_dir / "lock").exists():
            # built before: the name fixes source, flags, torch and python, so import it as it is. Running ninja
            # again would rebuild whenever another checkout (another source path, a newer mtime) last wrote the
            # build file, taking the lock for a minute from every other process of the team.
            return _import_library(name, library)
        if not library.exists():
            compiler = os.environ.get("CXX", "c++")
            if shutil.which(compiler) is None:
                raise KernelBuildError(f"no C++ compiler: {compiler!r} is not on PATH (install g++ or set CXX)")
            if not cpp_extension.is_ninja_available():
                try:
                    import ninja  # the pip package, a dependency of udon-mesh; its binary may be off PATH

                    os.environ["PATH"] = ninja.BIN_DIR + os.pathsep + os.environ.get("PATH", "")
                except ImportError as err:
                    raise KernelBuildError("ninja is not installed; `pip install ninja`") from err
            print(f"compiling {self.what} (once, ~{self.compile_seconds} s) in {build_dir}", file=sys.stderr)
        build_dir.mkdir(parents=True, exist_ok=True)
        # torch's load() holds a lock file in build_dir while it builds, so concurrent processes build once;
        # with the library present it only re-runs ninja (a no-op) and imports it. A build killed with SIGKILL
        # leaves its lock behind, and torch would wait on it for ever: a lock far older than a build is stale.
        self._clear_stale_lock(build_dir / "lock")
        return cpp_extension.load(
            name=name,
            sources=[str(self.source)],
            extra_include_paths=sorted({str(h.parent) for h in self.headers}),
            extra_cflags=list(self.cflags),  # copies: torch appends its own flags to these lists, which would
            extra_ldflags=list(self.ldflags),  # change name() (and so the build folder) after a build
            build_directory=str(build_dir),
            verbose=False,
        )


def _import_library(name: str, library: Path) -> ModuleType:
    """Import the extension module ``name`` from its built ``library`` (torch is imported: its symbols resolve)."""
    spec = importlib.util.spec_from_file_location(name, library)
    if spec is None or spec.loader is None:
        raise KernelBuildError(f"cannot import {library}: not a Python extension module")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
