"""What an udon-agent tells its operator: one line per round (at most one per ``log_period_s``) and events.

Human form on stderr::

    agent 1 | round 37 | frames 12/15 | loss 0.0412 dual 1.2e-05 l2 3.4e-06 | peers 0,2 heard 0 | in 3.1MB out 6.2MB | 0.84 s/round
    agent 1 | checkpoint round 50 -> runs/udon/checkpoints/agent_1.ckpt (62.1 MB in 0.41 s)

With ``--log-json``: the same as one JSON object per line on stdout, ``{"event": "round", ...}`` for round lines
and ``{"event": NAME, "message": ..., ...}`` for the others (start, resumed, checkpoint, checkpoint_rejected,
peer_joined, peer_left, rejected, snapshot, stop).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, TextIO


@dataclass(frozen=True)
class RoundRow:
    """One round as the log shows it."""

    round: int  # rounds completed
    frames: int  # frames of the agent's share consumed
    frames_total: int  # frames in the agent's share
    losses: dict[str, float]  # reconstruction, dual, l2 (means over the B primal steps), dual_norm
    peers: tuple[int, ...]  # alive (liveliness)
    heard: tuple[int, ...]  # peers whose map entered this round's consensus
    maps_applied: int  # peer maps decoded and handed to the consensus agent so far
    bytes_in: int  # bytes received from peers (Node's count)
    bytes_out: int  # bytes published to peers (Node's count)
    round_s: float  # wall seconds of the round
    rejected: int = 0  # peer messages refused by the codec so far


class StatusLog:
    """Event and round output of one agent (human lines on stderr, or JSON lines on stdout)."""

    def __init__(
        self, agent_id: int, *, json_lines: bool = False, period_s: float = 1.0, stream: TextIO | None = None
    ) -> None:
        self.agent_id = agent_id
        self.json_lines = json_lines
        self.period_s = period_s
        self._stream = stream
        self._last_round = -float("inf")

    @property
    def stream(self) -> TextIO:
        if self._stream is not None:
            return self._stream
        return sys.stdout if self.json_lines else sys.stderr

    def event(self, name: str, message: str, **fields: Any) -> None:
        """An event line (never throttled)."""
        if self.json_lines:
            self._write(
                json.dumps(
                    {"event": name, "agent": self.agent_id, "time": time.time(), "message": message, **fields},
                    default=str,
                )
            )
        else:
            self._write(f"agent {self.agent_id} | {message}")

    def round(self, row: RoundRow, *, force: bool = False) -> bool:
        """The round line, unless one was written less than ``period_s`` ago (``force``: always); True if written."""
        now = time.monotonic()
        if not force and now - self._last_round < self.period_s:
            return False
        self._last_round = now
        if self.json_lines:
            self._write(json.dumps({"event": "round", "agent": self.agent_id, "time": time.time(), **asdict(row)}))
        else:
            self._write(format_round(self.agent_id, row))
        return True

    def _write(self, line: str) -> None:
        try:
            print(line, file=self.stream, flush=True)
        except (BrokenPipeError, ValueError):
            pass  # the reader went away (closed pipe or file); keep mapping


def format_round(agent_id: int, row: RoundRow) -> str:
    """The human round line (see the module docstring)."""
    loss = row.losses.get("reconstruction")
    parts = [
        f"agent {agent_id}",
        f"round {row.round}",
        f"frames {row.frames}/{row.frames_total}",
        "loss -"
        if loss is None
        else f"loss {loss:.4f} dual {row.losses.get('dual', 0.0):.2g} l2 {row.losses.get('l2', 0.0):.2g}",
        f"peers {','.join(map(str, row.peers)) or '-'} heard {','.join(map(str, row.heard)) or '-'}",
        f"in {format_bytes(row.bytes_in)} out {format_bytes(row.bytes_out)}",
        f"{row.round_s:.2f} s/round",
    ]
    if row.rejected:
        parts.append(f"rejected {row.rejected}")
    return " | ".join(parts)


def format_bytes(n: float) -> str:
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.1f}{unit}"
    return f"{int(n)}B"


def read_events(path: Path, name: str | None = None) -> list[dict[str, Any]]:
    """The ``--log-json`` events in the log file ``path`` (only those named ``name`` if given), in order; lines
    that are not JSON objects (human output, a line cut short by a kill) are skipped; [] if there is no file."""
    try:
        lines = Path(path).read_text(errors="replace").splitlines()
    except FileNotFoundError:
        return []
    out = []
    for line in lines:
        if not line.startswith("{"):
            continue
        try:
            event = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(event, dict) and (name is None or event.get("event") == name):
            out.append(event)
    return out
