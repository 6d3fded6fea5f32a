"""A byte-level ZenohBus peer for tests/test_bus.py.

It reports its whole state (peers, join/leave events, maps received with their SHA-256) as
JSON on its status key every 0.1 s, so the test reads the latest state instead of racing single events.
Optionally sends one map of ``--size`` deterministic bytes to ``--send-to`` once that peer is alive.
"""

from __future__ import annotations

import hashlib
import json
import time

import numpy as np
from harness import peer_args, stdin_closed_flag

from transport.bus import ZenohBus
from transport.config import TransportConfig


def payload(agent: int, size: int) -> bytes:
    """The deterministic bytes agent ``agent`` sends (the test recomputes them)."""
    return np.random.default_rng(agent).bytes(size)


def main() -> None:
    ap = peer_args(__doc__)
    ap.add_argument("--send-to", type=int)
    ap.add_argument("--size", type=int, default=0)
    args = ap.parse_args()
    done = stdin_closed_flag()
    cfg = TransportConfig(team=args.team, listen=(args.listen,), connect=tuple(args.connect))
    state = {"id": args.id, "peers": [], "events": [], "maps": [], "sent": None}
    big = payload(args.id, args.size) if args.send_to is not None else b""
    end = time.monotonic() + args.max_s
    with ZenohBus(cfg, args.id, receive=("map",), snapshot_provider=lambda: f"snapshot of {args.id}".encode()) as bus:
        last_report = 0.0
        while not done.is_set() and time.monotonic() < end:
            bus.wait(0.1)
            for ev in bus.events():
                state["events"].append(["joined" if ev.joined else "left", ev.agent])
            for item in bus.poll():
                if item.kind == "map":
                    state["maps"].append([item.sender, len(item.payload), hashlib.sha256(item.payload).hexdigest()])
            state["peers"] = sorted(bus.peers())
            if args.send_to is not None and state["sent"] is None and args.send_to in bus.peers():
                bus.publish_map(args.send_to, big)
                state["sent"] = hashlib.sha256(big).hexdigest()
            if time.monotonic() - last_report >= 0.1:
                bus.publish_status(json.dumps(state).encode())
                last_report = time.monotonic()


if __name__ == "__main__":
    main()
