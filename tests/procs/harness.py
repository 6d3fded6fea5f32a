"""Running test processes: free loopback ports, spawning scripts, waiting on conditions, cleaning up.

A child exits when its stdin closes (the test ended or died) or after ``--max-s`` seconds, so nothing lingers.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from udon_mesh.processes import free_ports

REPO = Path(__file__).resolve().parents[2]
PROCS = Path(__file__).resolve().parent
T = TypeVar("T")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago, below the ephemeral range (processes.free_ports)."""
    return free_ports(1)[0]


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def child_env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env.setdefault("COLUMNS", "200")
    env.update(extra)
    return env


class Children:
    """Spawned processes of one test; :meth:`close` ends every one (stdin EOF, then SIGTERM, then SIGKILL)."""

    def __init__(self, logdir: Path, env: dict[str, str] | None = None):
        self.logdir = logdir
        self.env = env or child_env()
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, script: str, *args: str, prefix: tuple[str, ...] = ()) -> subprocess.Popen:
        """Run ``script`` (a file of tests/procs) with ``args``, after ``prefix`` (e.g. ``ip netns exec NS``)."""
        log = open(self.logdir / f"{name}.log", "ab")
        proc = subprocess.Popen(
            [*prefix, sys.executable, str(PROCS / script), *args],
            stdin=subprocess.PIPE,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=self.env,
            cwd=REPO,
        )
        log.close()
        self.procs[name] = proc
        return proc

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        proc = self.procs.pop(name)
        proc.send_signal(sig)
        proc.wait(timeout=10)
        if proc.stdin:
            proc.stdin.close()

    def stop(self, name: str) -> int:
        """Close stdin (the child's signal to leave cleanly) and wait for it."""
        proc = self.procs.pop(name)
        return _end(proc)

    def logs(self) -> str:
        return "\n".join(
            f"--- {p.name}\n{p.read_text(errors='replace')[-3000:]}" for p in sorted(self.logdir.glob("*.log"))
        )

    def close(self) -> None:
        for name in list(self.procs):
            _end(self.procs.pop(name))


def _end(proc: subprocess.Popen) -> int:
    try:
        if proc.stdin:
            proc.stdin.close()
        return proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        proc.terminate()
        try:
            return proc.wait(timeout=3)
        except subprocess.TimeoutExpired:
            proc.kill()
            return proc.wait(timeout=3)


def wait_until(fn: Callable[[], T], timeout: float, what: str, poll: Callable[[float], object]) -> T:
    """Call ``poll(step)`` (which blocks on a message or times out) until ``fn()`` is truthy; AssertionError
    naming ``what`` after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        value = fn()
        if value:
            return value
        left = deadline - time.monotonic()
        if left <= 0:
            raise AssertionError(f"timed out after {timeout}s waiting for {what}")
        poll(min(0.2, left))


def dummy_map(agent: int, rnd: int, size: int) -> bytes:
    """The deterministic ``size`` bytes node_loop.py's agent ``agent`` sends in round ``rnd``."""
    return rnd.to_bytes(8, "big") * (size // 8) + bytes([agent]) * (size % 8)


def peer_args(doc: str | None) -> argparse.ArgumentParser:
    """The options every peer script takes: team, id, listen endpoint, connect endpoints, lifetime."""
    ap = argparse.ArgumentParser(description=doc)
    ap.add_argument("--team", required=True)
    ap.add_argument("--id", type=int, required=True)
    ap.add_argument("--listen", required=True)
    ap.add_argument("--connect", nargs="*", default=[])
    ap.add_argument("--max-s", type=float, default=60.0, help="exit after this many seconds at the latest")
    return ap


def stdin_closed_flag():
    """A threading.Event set when this process's stdin reaches EOF (the parent test closed it or died)."""
    done = threading.Event()

    def watch() -> None:
        try:  # os.read, not sys.stdin: no Python buffer lock held at interpreter shutdown
            while os.read(0, 1024):
                pass
        finally:
            done.set()

    threading.Thread(target=watch, daemon=True).start()
    return done
