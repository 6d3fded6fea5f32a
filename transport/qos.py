"""What each kind of team message gets on the bus (docs/keys.md): who receives it, its queue size and payload
limit, and the Zenoh QoS it is published with."""

from __future__ import annotations

import zenoh

RECEIVABLE = ("map", "receipt", "ack", "status", "ctl_link", "ctl_roster")
AGENT_RECEIVES = ("map", "receipt", "ack", "ctl_link", "ctl_roster")
OPERATOR_KINDS = ("ctl_link", "ctl_roster")  # operator-signed payloads: any team member may publish (forward) them
DIRECTED_KEYS = ("map", "receipt", "ack")  # keys naming one recipient: a sample claiming to come from us is refused
QUEUE_SIZES = {  # items per sender and queue (map parts are <= 8 kB from our senders; a forged one can be larger)
    "map": 256,
    "receipt": 1024,
    "ack": 1024,
    "status": 1024,
    "ctl_link": 256,
    "ctl_roster": 16,
    "policy": 256,
}
MAP_LIMIT, CONTROL_LIMIT = 32 * 2**20, 2**20  # payload bytes per kind (CodecConfig max_message/control_bytes)
ZENOH_SLACK = 1024  # Zenoh itself reassembles samples up to the largest limit + this; longer ones it drops, uncounted
SENDER_SHARE, KIND_SHARE = 2, 4  # a sender may queue this many payloads of the limit, a kind in all this many
FOREIGN_TOKENS = 4096  # tokens of ids outside the team remembered (so that a roster update can admit them)

# QoS per kind (docs/keys.md). A put with DROP never waits: when a link's queue is full the message is dropped, and
# everything here is re-sent when lost (map parts after a timeout, acks every round, status every period). Small
# control traffic runs at a higher priority so it leaves before queued map parts. udon-link's link tables are rare
# and must get through: BLOCK.
QOS = {
    "map": dict(congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA),
    "receipt": dict(congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.INTERACTIVE_HIGH),
    "ack": dict(congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.INTERACTIVE_HIGH),
    "ctl_link": dict(congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.INTERACTIVE_HIGH),
    # roster updates are rare and re-sent (udon keys push until every agent confirms; agents pass theirs on to a
    # peer that joins): DROP, so that passing one on never waits on a slow link
    "ctl_roster": dict(congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.INTERACTIVE_HIGH),
    "status": dict(congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA_HIGH),
    # an agent asks every peer for its link table every POLICY_REFRESH_S on its network thread (the answers take the
    # question's QoS: Zenoh ignores a reply's own). With Zenoh's default for queries (BLOCK), a question to a peer
    # whose link was just cut waited on that link's full queue, and the survivors' mapping with it (bench_netns.py's
    # cut: 26 rounds per minute during the cut against 43 before; with DROP 39 against 39). A lost one is asked again.
    "policy": dict(congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.INTERACTIVE_HIGH),
}
