"""udon_common.jit: the build-lock handling around torch's JIT builds (no compiler run here)."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest
import torch
from torch.utils import cpp_extension

from udon_common.jit import STALE_LOCK_FACTOR, JitExtension, KernelBuildError, kernel_threads, kernels_only
from udon_mesh.map import hashgrid


def test_a_lock_left_by_a_killed_build_is_removed_and_a_fresh_one_kept(tmp_path, capsys):
    ext = JitExtension("t", Path(__file__), [], [], what="test kernel", hint="", compile_seconds=3)
    lock = tmp_path / "lock"
    lock.touch()
    ext._clear_stale_lock(lock)
    assert lock.exists(), "a build that may still run keeps its lock"
    old = time.time() - STALE_LOCK_FACTOR * 3 - 5
    os.utime(lock, (old, old))
    ext._clear_stale_lock(lock)
    assert not lock.exists() and "stale build lock of the test kernel" in capsys.readouterr().err
    ext._clear_stale_lock(lock)  # no lock: nothing to do


def test_a_change_to_an_included_header_names_a_new_build(tmp_path):
    source, header = tmp_path / "k.cpp", tmp_path / "shared.h"
    source.write_text('#include "shared.h"\n')
    header.write_text("// one\n")
    ext = JitExtension("t", source, [], [], what="test kernel", hint="", compile_seconds=3, headers=(header,))
    before = ext.name()
    header.write_text("// two\n")
    assert ext.name() != before  # a stale build of the old header is never imported


def test_a_built_library_is_imported_without_running_ninja(monkeypatch):
    """Another checkout (another source path) must not make ninja rebuild, and hold the lock, for everyone."""
    built = hashgrid._EXTENSION
    try:
        built.load()
    except KernelBuildError:
        pytest.skip("the hash-grid kernel cannot be built here (no compiler): nothing to import")
    fresh = JitExtension(
        built.prefix, built.source, built.cflags, built.ldflags, what="copy", hint="", compile_seconds=1
    )
    monkeypatch.setattr(cpp_extension, "load", lambda **_: pytest.fail("ninja ran for a library already built"))
    module = fresh.load()
    assert module.__name__ == built.name() and module.__file__ == str(
        built.build_dir() / f"{built.name()}{cpp_extension.LIB_EXT}"
    )


def test_kernels_only_hands_the_pool_to_kernels_and_restores_it():
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        assert kernel_threads() == 2
        with kernels_only():
            assert torch.get_num_threads() == 1 and kernel_threads() == 2
            with kernels_only():  # nested: still the outer pool
                assert torch.get_num_threads() == 1 and kernel_threads() == 2
            assert torch.get_num_threads() == 1
        assert torch.get_num_threads() == 2 and kernel_threads() == 2
        with pytest.raises(RuntimeError), kernels_only():
            raise RuntimeError("a failing step")
        assert torch.get_num_threads() == 2 and kernel_threads() == 2
    finally:
        torch.set_num_threads(threads)
