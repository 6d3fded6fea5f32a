"""udon_mesh.jit: the build-lock handling around torch's JIT builds (no compiler run here)."""

from __future__ import annotations

import os
import time
from pathlib import Path

from udon_mesh.jit import STALE_LOCK_FACTOR, JitExtension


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
