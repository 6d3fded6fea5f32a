"""A local team's udon-agent processes: free loopback ports, one process group per agent, clean stops.

Used by ``udon demo``, the benchmarks (live_team.py, bench_fuzz, bench_live: :func:`spawn`) and the tests. Each agent is
the leader of its own process group and session (so a stop also reaches whatever it started, e.g. a compiler)
and gets SIGTERM from the kernel if its parent dies (PR_SET_PDEATHSIG on Linux). :meth:`Team.stop` sends SIGTERM
(each agent writes its final checkpoint), waits a grace period, then SIGKILLs every group.
"""

from __future__ import annotations

import ctypes
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import udon_mesh
from udon_mesh.errors import UdonError

_PR_SET_PDEATHSIG = 1  # prctl option (linux/prctl.h)


class AgentFailed(UdonError):
    """An agent process failed to start, crashed or exited before the demo stopped it."""


LISTEN_PORTS_FROM = 20000  # free_ports draws below the kernel's ephemeral range, from here up
PORT_TRIES = 200


def free_ports(n: int) -> list[int]:
    """``n`` distinct TCP ports on 127.0.0.1 that were free a moment ago (all held open until all are picked).

    Drawn at random below the kernel's ephemeral range (net.ipv4.ip_local_port_range): a port from that range,
    free when picked, may be taken by any process's outgoing connection or listen-on-0 before the agent that is
    to listen on it has started (two demos at once failed that way), one below it only by another such draw."""
    low = _ephemeral_low()
    socks: list[socket.socket] = []
    try:
        for _ in range(PORT_TRIES if low > LISTEN_PORTS_FROM + 4 * n else 0):
            if len(socks) == n:
                break
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            try:
                s.bind(("127.0.0.1", secrets.randbelow(low - LISTEN_PORTS_FROM) + LISTEN_PORTS_FROM))
            except OSError:
                s.close()
                continue
            socks.append(s)
        while len(socks) < n:  # no room below the ephemeral range: the kernel's choice
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _ephemeral_low() -> int:
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768  # Linux's default; elsewhere a guess


def endpoints(ports: list[int]) -> list[str]:
    return [f"tcp/127.0.0.1:{p}" for p in ports]


def agent_command(agent_id: int, config: Path, dataset: str) -> list[str]:
    """The udon-agent command line of one robot."""
    return udon_agent("--id", str(agent_id), "--config", str(config), "--dataset", dataset)


def udon_agent(*args: str) -> list[str]:
    """``udon-agent ARGS``: the console script next to this Python, else its module."""
    script = Path(sys.executable).with_name("udon-agent")
    if script.is_file() and os.access(script, os.X_OK):
        return [str(script), *args]
    return [sys.executable, "-m", "udon_mesh.cli.agent", *args]


def spawn(cmd: list[str], log: Path, cwd: Path, threads: int | None = None) -> subprocess.Popen:
    """``cmd`` (an agent) as the leader of its own process group that dies with this process, this checkout on its
    PYTHONPATH, output appended to ``log``; ``threads``: its OpenMP / MKL threads."""
    log.parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    package_root = str(Path(udon_mesh.__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (package_root, env.get("PYTHONPATH")) if p)
    env.update(PYTHONUNBUFFERED="1", COLUMNS="200")
    if threads is not None:
        env.update(OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    with open(log, "ab") as f:
        return subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=f,
            stderr=subprocess.STDOUT,
            env=env,
            cwd=cwd,
            start_new_session=True,
            preexec_fn=_die_with_parent,
        )


def _die_with_parent() -> None:  # runs in the child between fork and exec
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


@dataclass
class AgentProcess:
    """One spawned udon-agent, leader of its own process group."""

    agent_id: int
    proc: subprocess.Popen
    log: Path

    def log_tail(self, n: int = 12) -> str:
        try:
            lines = self.log.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(f"    {line}" for line in lines[-n:])


class Team:
    """A local team's agent processes: start, watch for early exits, stop (SIGTERM, grace, SIGKILL) every group;
    also start one agent again (the same command: it resumes from its checkpoint) or kill one."""

    def __init__(
        self, config: Path, n_agents: int, logs: Path, threads: int, *, dataset: str, extra_args: tuple[str, ...] = ()
    ):
        self.config, self.n_agents, self.logs, self.threads = config, n_agents, logs, threads
        self.dataset = dataset  # the [datasets.*] name every agent maps its share of
        self.extra_args = extra_args  # appended to every agent's command line (e.g. "--log-json")
        self.agents: list[AgentProcess] = []
        self.interrupted: int | None = None  # a signal the demo received while stop() ran

    def command(self, agent_id: int) -> list[str]:
        return agent_command(agent_id, self.config, self.dataset) + list(self.extra_args)

    def start(self) -> None:
        for i in range(self.n_agents):
            self.start_agent(i)

    def start_agent(self, agent_id: int) -> subprocess.Popen:
        """Spawn agent ``agent_id`` in its own process group, output appended to logs/agent_<id>.log."""
        log = self.logs / f"agent_{agent_id}.log"
        proc = spawn(self.command(agent_id), log, self.config.parent, self.threads)
        self.agents = sorted(
            [a for a in self.agents if a.agent_id != agent_id] + [AgentProcess(agent_id, proc, log)],
            key=lambda a: a.agent_id,
        )
        return proc

    def process(self, agent_id: int) -> subprocess.Popen:
        return next(a.proc for a in self.agents if a.agent_id == agent_id)

    def kill(self, agent_id: int, sig: int = signal.SIGKILL) -> int:
        """Send ``sig`` to agent ``agent_id``'s process group, reap it and forget it (:meth:`check` no longer
        looks at it); returns its exit status."""
        proc = self.process(agent_id)
        signal_group(proc, sig)
        code = proc.wait(timeout=30)
        self.agents = [a for a in self.agents if a.agent_id != agent_id]
        return code

    def pids(self) -> dict[int, int]:
        return {a.agent_id: a.proc.pid for a in self.agents}

    def check(self) -> None:
        """AgentFailed naming the first agent that has exited (the demo stops agents; none may leave by itself)."""
        for a in self.agents:
            code = a.proc.poll()
            if code is not None:
                how = f"was killed by {signal.Signals(-code).name}" if code < 0 else f"exited with status {code}"
                raise AgentFailed(
                    f"agent {a.agent_id} (pid {a.proc.pid}) {how}; the last lines of {a.log}:\n{a.log_tail()}"
                )

    def stop(self, grace_s: float) -> dict[int, int]:
        """SIGTERM every process group, SIGKILL what is left after ``grace_s``; returns agent -> exit status.

        Signals to the demo meanwhile cannot cut this short: a SIGINT, SIGTERM or SIGHUP only skips the rest of
        the grace period, and is remembered in :attr:`interrupted` for the caller."""
        with deferred_signals() as received:
            for a in self.agents:
                signal_group(a.proc, signal.SIGTERM)
            deadline = time.monotonic() + grace_s
            for a in self.agents:
                while not received and a.proc.poll() is None and time.monotonic() < deadline:
                    try:
                        a.proc.wait(timeout=0.2)
                    except subprocess.TimeoutExpired:
                        pass
            codes = {}
            for a in self.agents:
                signal_group(a.proc, signal.SIGKILL)  # also whatever an agent started (compilers), even if it left
                try:
                    codes[a.agent_id] = a.proc.wait(timeout=10)
                except subprocess.TimeoutExpired:  # not reaped after SIGKILL: only an uninterruptible kernel wait
                    codes[a.agent_id] = -int(signal.SIGKILL)
            if received:
                self.interrupted = received[0]
        return codes


def signal_group(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)  # start_new_session: the group id is the child's pid
    except (ProcessLookupError, PermissionError):
        pass


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


@contextmanager
def handling_signals(signals: tuple[int, ...], handler) -> Iterator[None]:
    """``handler`` for ``signals`` within the block (only the main thread can set handlers; elsewhere: none)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, handler) for s in signals}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


@contextmanager
def deferred_signals() -> Iterator[list[int]]:
    """Within the block, SIGINT / SIGTERM / SIGHUP are only recorded in the yielded list."""
    received: list[int] = []
    with handling_signals(STOP_SIGNALS, lambda signum, _frame: received.append(signum)):
        yield received
