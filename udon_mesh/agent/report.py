"""What an udon-agent reports while it runs: each round's status message and log row, and the start line.

Functions of a running :class:`udon_mesh.agent.daemon.AgentDaemon` (they read its member, network thread and
config; the log format itself is ``udon_mesh.agent.status``).
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, Any

from udon_mesh.agent.status import RoundRow
from udon_mesh.consensus.base import RoundStats
from udon_mesh.data.live import LiveStream

if TYPE_CHECKING:
    from udon_mesh.agent.daemon import AgentDaemon


def report_round(d: AgentDaemon, stats: RoundStats, round_s: float) -> None:
    """The round's status message (through the network thread) and log row."""
    net = d.net
    losses = {
        k: v
        for k, v in (
            ("reconstruction", stats.reconstruction),
            ("dual", stats.dual),
            ("l2", stats.l2),
            ("dual_norm", stats.dual_norm),
        )
        if math.isfinite(v)
    }
    per_peer = sorted(d.protocol.stats.items())
    rejected = sum(st.rejected for _, st in per_peer)
    extra = {
        "method": d.method,
        "dataset": d.source_name,
        "frames_total": len(d.frames) if d.live is None else d.cursor,
        "state": "live" if d.live is not None else "streaming" if d.cursor < len(d.frames) else "mapping",
        "round_s": round(round_s, 4),
        "heard": list(stats.heard),
        "maps_applied": {str(p): st.maps_applied for p, st in per_peer if st.maps_applied},
        "maps_sent": {str(p): st.maps_sent for p, st in per_peer if st.maps_sent},
        "map_budget": {str(p): st.budget for p, st in per_peer if st.maps_sent},  # of the last message (bytes)
        "entries_owed": {str(p): st.entries_owed for p, st in per_peer if st.maps_sent},
        "maps_superseded": net.superseded,
        "rejected": rejected,
        **d.protocol.bounds.status(time.monotonic()),  # quarantined peers, clipped maps
        "checkpoint_round": d.checkpoint_round,
        "device": d.cfg.device,
        **({} if d.live is None else live_fields(d.live)),
    }
    net.set_status(stats.round + 1, d.cursor, losses, extra)
    d.log.round(
        RoundRow(
            round=stats.round + 1,
            frames=d.cursor,
            frames_total=extra["frames_total"],
            losses=losses,
            peers=tuple(sorted(net.peers())),
            heard=stats.heard,
            maps_applied=sum(st.maps_applied for _, st in per_peer),
            bytes_in=net.bytes_in,
            bytes_out=net.bytes_out,
            round_s=round_s,
            rejected=rejected,
        )
    )


def log_start(d: AgentDaemon) -> None:
    """The start event: team, method, dataset and frames, map, endpoints, checkpoint, key mode."""
    t = d.cfg.transport
    frames = f"frames {d.frames[0]}..{d.frames[-1]} ({len(d.frames)})" if d.frames else "no frames"
    if d.live is not None:
        frames = f"the newest frame of {', '.join(d.live.keys.values())}"
    shared = d.keyring.shared_mode  # no key folder: every robot's key derived from the team key
    d.log.event(
        "start",
        f"team '{t.team}' ({method_label(d)}, {d.cfg.team.team.n_agents} agents) | dataset "
        f"{d.source_name}: {frames} | map {list(d.mapper.theta.shape)} on {d.cfg.device} | listen "
        f"{list(t.listen) or ['tcp/127.0.0.1:0']} connect {list(t.connect)} | checkpoint {d.cfg.checkpoint_path}"
        f" | keys {'shared: any team-key holder signs as anyone (docs/security.md)' if shared else 'per robot'}",
        team=t.team,
        method=d.method,
        silent_edges=d.agent.cfg.silent_edges,
        frames=len(d.frames),
        listen=list(t.listen),
        connect=list(t.connect),
        checkpoint=str(d.cfg.checkpoint_path),
        shared_keys=shared,
    )


def method_label(d: AgentDaemon) -> str:
    """The method as the logs name it: UDON with its silent-edge rule (anchor or the paper's drop)."""
    if d.method != "udon":
        return d.method
    return f"udon, silent edges: {d.agent.cfg.silent_edges}"


def live_fields(live: LiveStream) -> dict[str, Any]:
    """The live source's fields of the status message: frames received, dropped and unpaired, lag."""
    c = live.counters
    silent = None if c.last_arrival is None else time.time() - c.last_arrival
    rounded = {
        k: None if v is None else round(v, 3)
        for k, v in (("source_lag_s", c.lag_s), ("source_age_s", c.age_s), ("source_silent_s", silent))
    }
    return {
        "source": "live",
        "keys": dict(live.keys),
        "frames_received": c.frames_received,
        "frames_dropped": c.frames_dropped,
        "frames_unpaired": c.frames_unpaired,
        **rounded,
        "messages": dict(c.messages),
        "messages_bad": c.messages_bad,
        "messages_dropped": c.messages_dropped,
        "stream_restarts": c.restarts,
        "source_problem": c.problem,
    }
