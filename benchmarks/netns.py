"""Robots as separate hosts on one Linux machine: network namespaces joined by veth links through a bridge, each
robot's link capped by the kernel's ``tbf`` qdisc and cut with ``ip link set eth0 down``.

    with Testbed(robots=3) as net:            # root only (CAP_NET_ADMIN, CAP_SYS_ADMIN)
        net.cap("2mbit")                        # every robot's link, both directions
        subprocess.Popen(net.command(0, ["udon-agent", ...]))   # runs inside robot 0's namespace
        net.cut(2) ... net.restore(2)

Layout. Every namespace name starts with the testbed's prefix ``udnb<pid>x<n>``; nothing is added to the host's
own namespace, and the addresses exist only inside the namespaces made here::

    <prefix>s      the switch: bridge br0 and one veth port p<i> per host (the far end of each link)
    <prefix>r<i>   robot i: eth0 = 10.77.0.<i + 1>/24 (its link to the switch) and lo
    <prefix>o      the observer (e.g. a benchmark's status reader): eth0 = 10.77.0.250/24, never capped

A cap is one tbf qdisc on each end of a robot's link (eth0 in the robot, p<i> in the switch), so it holds in both
directions; tbf drops what waits longer than ``TBF_LATENCY`` (the link's buffer). A process started through
:meth:`Testbed.command` also gets its own /dev/shm (a bind mount of a folder of the caller's), so a shared-memory
file it leaves behind is seen, and no two hosts share one. :meth:`Testbed.close` (the ``with`` block's end, also
on an exception, SIGINT or SIGTERM: see :func:`cleaning_up_on_signals`) kills what still runs in the namespaces and
deletes them, which deletes every veth link and qdisc with them. ``python benchmarks/netns.py --clean`` deletes
the namespaces of testbeds whose process is gone (killed with SIGKILL).
"""

from __future__ import annotations

import itertools
import os
import re
import shutil
import signal
import subprocess
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import typer

SUBNET = "10.77.0"
OBSERVER = 250  # the observer's host number in SUBNET
TBF_BURST = "4kb"  # bytes a capped link sends at line rate before the rate applies (>= one MTU + rate / HZ)
TBF_LATENCY = "300ms"  # longest a packet waits in a capped link's buffer before tbf drops it
_PREFIX = re.compile(r"^udnb(\d+)x\d+[sor]")
_count = itertools.count()


class NetnsUnavailable(RuntimeError):
    """Network namespaces cannot be made here (not root, no ``ip``, or a container without CAP_SYS_ADMIN)."""


def available() -> str | None:
    """None when a testbed can be made here, else why not (tests skip with it)."""
    if shutil.which("ip") is None or shutil.which("tc") is None:
        return "iproute2 (ip, tc) is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root (CAP_NET_ADMIN and CAP_SYS_ADMIN)"
    probe = f"udnb{os.getpid()}x{next(_count)}p"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if made.returncode != 0:
        return f"`ip netns add` failed: {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


class Testbed:
    """``robots`` hosts and an observer in their own network namespaces, on one bridge (see the module doc)."""

    __test__ = False  # not a pytest test class

    def __init__(self, robots: int, *, shm_root: Path | None = None):
        if not 1 <= robots <= 200:
            raise ValueError(f"a testbed has 1..200 robots, got {robots}")
        self.robots = robots
        self.prefix = f"udnb{os.getpid()}x{next(_count)}"
        self.switch = f"{self.prefix}s"
        self.observer = f"{self.prefix}o"
        self.shm_root = shm_root  # per-host /dev/shm folders go here (None: the host's /dev/shm is kept)
        self.made: list[str] = []  # namespaces made so far, in order
        self.caps: dict[int, str | None] = {}

    # -- lifetime --------------------------------------------------------------------------------------------
    def __enter__(self) -> Testbed:
        why = available()
        if why is not None:
            raise NetnsUnavailable(why)
        try:
            self._build()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _build(self) -> None:
        self._add(self.switch)
        self._ip(self.switch, "link", "add", "br0", "type", "bridge")
        self._ip(self.switch, "link", "set", "br0", "up")
        for i, host in enumerate([*map(self.robot, range(self.robots)), self.observer]):
            self._add(host)
            port = f"p{i}"
            self._ip(self.switch, "link", "add", port, "type", "veth", "peer", "name", "eth0", "netns", host)
            self._ip(self.switch, "link", "set", port, "master", "br0")
            self._ip(self.switch, "link", "set", port, "up")
            self._ip(host, "addr", "add", f"{self.address(i if i < self.robots else None)}/24", "dev", "eth0")
            self._ip(host, "link", "set", "eth0", "up")

    def close(self) -> None:
        """Kill what still runs in the namespaces, delete them (their links and qdiscs go with them). Idempotent."""
        for ns in reversed(self.made):
            pids = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True).stdout.split()
            for pid in map(int, pids):
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        self.made.clear()

    # -- hosts -----------------------------------------------------------------------------------------------
    def robot(self, i: int) -> str:
        """The namespace of robot ``i``."""
        return f"{self.prefix}r{i}"

    def address(self, i: int | None) -> str:
        """Robot ``i``'s IP address (None: the observer's)."""
        return f"{SUBNET}.{OBSERVER if i is None else i + 1}"

    def command(self, host: int | None, argv: Sequence[str]) -> list[str]:
        """``argv`` run inside robot ``host``'s namespace (None: the observer's), with its own /dev/shm when the
        testbed has a ``shm_root``."""
        ns = self.observer if host is None else self.robot(host)
        if self.shm_root is None:
            return ["ip", "netns", "exec", ns, *argv]
        shm = self.shm_dir(host)
        shm.mkdir(parents=True, exist_ok=True)
        # `ip netns exec` runs the command in a new mount namespace: the bind mount is seen by it alone
        return ["ip", "netns", "exec", ns, "sh", "-c", 'mount --bind "$0" /dev/shm && exec "$@"', str(shm), *argv]

    def shm_dir(self, host: int | None) -> Path:
        assert self.shm_root is not None
        return self.shm_root / ("observer" if host is None else f"robot{host}")

    # -- links -----------------------------------------------------------------------------------------------
    def cap(self, rate: str | None, robots: Sequence[int] | None = None) -> None:
        """Cap robot links to ``rate`` (tc syntax: "2mbit", "256kbit"; None: uncapped) in both directions."""
        for i in range(self.robots) if robots is None else robots:
            for ns, dev in ((self.robot(i), "eth0"), (self.switch, f"p{i}")):
                if rate is None:
                    subprocess.run(["tc", "-n", ns, "qdisc", "del", "dev", dev, "root"], capture_output=True)
                else:
                    _run(
                        [
                            "tc",
                            "-n",
                            ns,
                            "qdisc",
                            "replace",
                            "dev",
                            dev,
                            "root",
                            "tbf",
                            "rate",
                            rate,
                            "burst",
                            TBF_BURST,
                            "latency",
                            TBF_LATENCY,
                        ]
                    )
            self.caps[i] = rate

    def qdisc(self, i: int) -> str:
        """``tc qdisc show`` of robot ``i``'s end of its link."""
        return _run(["tc", "-n", self.robot(i), "qdisc", "show", "dev", "eth0"])

    def cut(self, i: int) -> None:
        """Take robot ``i``'s link down (``ip link set eth0 down`` in its namespace)."""
        self._ip(self.robot(i), "link", "set", "eth0", "down")

    def restore(self, i: int) -> None:
        self._ip(self.robot(i), "link", "set", "eth0", "up")

    # -- internals -------------------------------------------------------------------------------------------
    def _add(self, ns: str) -> None:
        _run(["ip", "netns", "add", ns])
        self.made.append(ns)
        self._ip(ns, "link", "set", "lo", "up")

    def _ip(self, ns: str, *args: str) -> str:
        return _run(["ip", "-n", ns, *args])


def _run(argv: list[str]) -> str:
    done = subprocess.run(argv, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"`{' '.join(argv)}` failed: {done.stderr.strip()}")
    return done.stdout


@contextmanager
def cleaning_up_on_signals() -> Iterator[None]:
    """Within the block SIGTERM and SIGHUP raise SystemExit and SIGINT KeyboardInterrupt (also in a process started
    with SIGINT ignored, as a shell's background job is), so ``with`` blocks inside it (a Testbed, the processes)
    unwind and clean up. Main thread only."""

    def leave(signum: int, _frame) -> None:
        raise SystemExit(128 + signum)

    previous = {s: signal.signal(s, leave) for s in (signal.SIGTERM, signal.SIGHUP)}
    previous[signal.SIGINT] = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def stale_namespaces() -> list[str]:
    """Namespaces of testbeds whose process is gone."""
    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    names = [line.split()[0] for line in out.splitlines() if line.strip()]
    return [n for n in names if (m := _PREFIX.match(n)) and not Path(f"/proc/{m.group(1)}").exists()]


def main(
    clean: bool = typer.Option(False, "--clean", help="delete the namespaces of testbeds whose process is gone"),
    hold: int | None = typer.Option(
        None,
        "--hold",
        metavar="ROBOTS",
        help="make a testbed, print its prefix, wait for a signal (tests of the clean-up use it)",
    ),
) -> None:
    """Network-namespace testbeds: delete stale ones, or hold one (module doc)."""
    if clean:
        for ns in stale_namespaces():
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
            print(f"deleted {ns}")
    elif hold:
        with cleaning_up_on_signals(), Testbed(hold) as net:
            net.cap("2mbit")
            print(f"ready {net.prefix}", flush=True)
            while True:
                signal.pause()


if __name__ == "__main__":
    typer.run(main)
