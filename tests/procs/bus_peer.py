"""A byte-level ZenohBus peer for tests/test_bus.py.

It reports its whole state (peers, join/leave events, maps received with their SHA-256) as
JSON on its status key every 0.1 s, so the test reads the latest state instead of racing single events.
Optionally sends one map of ``--size`` deterministic bytes to ``--send-to`` once that peer is alive, or with
``--flood`` that map ten times every 20 ms while the peer is alive (counted in ``flooded``). On the way out it says whether
its session closed within ZenohBus.close's bound, and ends through transport.bus.finish_process.
"""

from __future__ import annotations

import hashlib
import json
import time

import numpy as np
from harness import peer_args, stdin_closed_flag

from transport.bus import ZenohBus
from transport.config import TransportConfig
from transport.session import finish_process


def payload(agent: int, size: int) -> bytes:
    """The deterministic bytes agent ``agent`` sends (the test recomputes them)."""
    return np.random.default_rng(agent).bytes(size)


def main() -> None:
    ap = peer_args(__doc__)
    ap.add_argument("--send-to", type=int)
    ap.add_argument("--size", type=int, default=0)
    ap.add_argument("--flood", action="store_true")
    ap.add_argument("--lease-s", type=float, default=TransportConfig.lease_s)
    args = ap.parse_args()
    done = stdin_closed_flag()
    cfg = TransportConfig(team=args.team, listen=(args.listen,), connect=tuple(args.connect), lease_s=args.lease_s)
    state = {"id": args.id, "peers": [], "events": [], "maps": [], "sent": None, "flooded": 0}
    big = payload(args.id, args.size) if args.send_to is not None else b""
    end = time.monotonic() + args.max_s
    bus = ZenohBus(cfg, args.id, receive=("map",), snapshot_provider=lambda: f"snapshot of {args.id}".encode())
    with bus:
        last_report = 0.0
        while not done.is_set() and time.monotonic() < end:
            bus.wait(0.02 if args.flood else 0.1)
            for ev in bus.events():
                state["events"].append(["joined" if ev.joined else "left", ev.agent])
            for item in bus.poll():
                if item.kind == "map":
                    state["maps"].append([item.sender, len(item.payload), hashlib.sha256(item.payload).hexdigest()])
            state["peers"] = sorted(bus.peers())
            if args.send_to is not None and state["sent"] is None and args.send_to in bus.peers():
                bus.publish_map(args.send_to, big)
                state["sent"] = hashlib.sha256(big).hexdigest()
            elif args.flood and args.send_to in bus.peers():
                for _ in range(10):
                    bus.publish_map(args.send_to, big)  # congestion control DROP: never waits, also on a dead link
                    state["flooded"] += len(big)
            if time.monotonic() - last_report >= 0.1:
                bus.publish_status(json.dumps(state).encode())
                last_report = time.monotonic()
        began = time.monotonic()
        closed = bus.close()
        print(f"closed in time: {closed} after {time.monotonic() - began:.2f} s", flush=True)
    finish_process(0)


if __name__ == "__main__":
    main()
