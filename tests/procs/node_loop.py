"""A minimal agent loop on transport.node.Node for tests/test_link_cli.py (no map: fixed-size dummy payloads).

Each round it offers a map-sized payload to every live peer, acks what it receives, handles control (inside
Node.poll) and publishes a status message, until its stdin closes or ``--max-s`` passes.
"""

from __future__ import annotations

import os
import time

from harness import peer_args, stdin_closed_flag

from transport.codec import Codec, CodecConfig
from transport.config import TransportConfig
from transport.node import Node


def main() -> None:
    ap = peer_args(__doc__)
    ap.add_argument("--payload-bytes", type=int, default=2000)
    ap.add_argument("--round-s", type=float, default=0.05)
    args = ap.parse_args()
    done = stdin_closed_flag()
    cfg = TransportConfig(team=args.team, listen=(args.listen,), connect=tuple(args.connect))
    codec = Codec(CodecConfig(team=args.team), cfg.team_key(), args.id)
    end = time.monotonic() + args.max_s
    with Node(cfg, args.id, codec, seed=args.id, status_period_s=0.2) as node:
        print(f"node {args.id} up, pid {os.getpid()}", flush=True)
        rnd = 0
        while not done.is_set() and time.monotonic() < end:
            rnd += 1
            for peer in sorted(node.peers()):
                node.send_map(peer, rnd.to_bytes(8, "big") * (args.payload_bytes // 8))
            deadline = time.monotonic() + args.round_s
            while (left := deadline - time.monotonic()) > 0:
                for item in node.poll(timeout=left):
                    if item.kind == "map":
                        node.send_ack(item.sender, b"ack " + item.payload[:8])
            node.publish_status(rnd, frames=rnd)


if __name__ == "__main__":
    main()
