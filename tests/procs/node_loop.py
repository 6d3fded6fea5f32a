"""A minimal agent loop on transport.node.Node for the multi-process tests (no map: deterministic dummy payloads).

Each round it offers a map-sized payload to every live peer (the n-th to a peer is ``dummy_map(me, n, size)``; only
``--send-rounds`` of them when set), acks what it receives, handles control (inside Node.poll) and publishes a status message whose extra
fields count the maps received per sender (``maps_from``) and, with ``--hash``, name the SHA-256 of the last one
(``last_map_sha``), until its stdin closes or ``--max-s`` passes. With ``--status-file`` each status body is also
written to a file.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path

from harness import dummy_map, peer_args, stdin_closed_flag

from transport.codec import Codec, CodecConfig
from transport.config import TransportConfig
from transport.node import Node
from transport.session import enable_zenoh_log, finish_process


def main() -> None:
    ap = peer_args(__doc__)
    ap.add_argument("--payload-bytes", type=int, default=2000)
    ap.add_argument("--round-s", type=float, default=0.05)
    ap.add_argument("--send-rounds", type=int, default=None, help="send each peer N maps only (its first N rounds)")
    ap.add_argument("--hash", action="store_true", help="report the SHA-256 of the last map of each sender")
    ap.add_argument("--no-gossip", action="store_true", help="connect only to the --connect endpoints")
    ap.add_argument(
        "--status-file",
        type=Path,
        help="also write each status body here (JSON), for a test that "
        "cannot reach the node's network (another network namespace)",
    )
    args = ap.parse_args()
    enable_zenoh_log()  # a transport Zenoh closes shows in the log
    done = stdin_closed_flag()
    cfg = TransportConfig(team=args.team, listen=(args.listen,), connect=tuple(args.connect), gossip=not args.no_gossip)
    codec = Codec(CodecConfig(team=args.team), cfg.team_key(), args.id)
    end = time.monotonic() + args.max_s
    maps_from: dict[str, int] = {}
    sent: dict[int, int] = {}  # peer -> maps offered to it (the n-th is dummy_map(me, n, size))
    last_sha: dict[str, str] = {}
    with Node(cfg, args.id, codec, seed=args.id, status_period_s=0.2) as node:
        print(f"node {args.id} up, pid {os.getpid()}", flush=True)
        rnd = 0
        while not done.is_set() and time.monotonic() < end:
            rnd += 1
            for peer in sorted(node.peers()):
                if args.send_rounds is None or sent.get(peer, 0) < args.send_rounds:
                    sent[peer] = sent.get(peer, 0) + 1
                    node.send_map(peer, dummy_map(args.id, sent[peer], args.payload_bytes))
            deadline = time.monotonic() + args.round_s
            while (left := deadline - time.monotonic()) > 0:
                for item in node.poll(timeout=left):
                    if item.kind == "map":
                        node.send_ack(item.sender, b"ack " + item.payload[:8])
                        maps_from[str(item.sender)] = maps_from.get(str(item.sender), 0) + 1
                        if args.hash:
                            last_sha[str(item.sender)] = hashlib.sha256(item.payload).hexdigest()
            extra = {"maps_from": maps_from, "last_map_sha": last_sha}
            if node.publish_status(rnd, frames=rnd, extra=extra) and args.status_file:
                tmp = args.status_file.with_suffix(".tmp")
                tmp.write_text(json.dumps(node.status_body(rnd, rnd, extra=extra)))
                tmp.replace(args.status_file)
    finish_process(0)


if __name__ == "__main__":
    main()
