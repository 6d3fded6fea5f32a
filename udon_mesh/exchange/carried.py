"""Whether an edge's link carries the maps offered to it: the report of a link its budget starves (no I/O).

One map message a round goes to each peer; a link that cannot carry one in a round's time keeps only the newest:
the link model's bucket replaces a map still waiting for tokens (``transport.link.LinkStats.replaced``), the
daemons' send slot one still waiting for the real link (``transport.parts.SendStats.superseded``). Both drivers
count them, and an edge where at least STARVED_SHARE of the maps that reached either stage were replaced there
is *starved*: its peer gets a map only every few rounds (a budget larger than the link carries in a round, or a
link that was down for part of the run). Reports name such an edge, with what a message needed and what the link
carried, instead of leaving it to show only as few deliveries (docs/network.md, "Map budget").
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from udon_mesh.exchange.budget import edge_budget

STARVED_SHARE = 0.5  # of the maps that reached a stage (the rate's bucket, the send slot) replaced there: starved
STARVED_MIN = 4  # maps that reached a stage before it is judged at all
ADVICE = (
    "An edge that does not carry its maps gets a map only every few rounds: lower its map budget ([transport] "
    "map_budget, [links] budget_bytes, `udon sim --budget`) or leave it unset to fit the link (docs/network.md, "
    '"Map budget"); a link that was down for a while shows as not carrying its maps too.'
)


@dataclass(frozen=True)
class Carried:
    """What one directed edge did with the maps offered to it (counts over the run so far). Two stages, in order:
    the link model's bucket (a declared rate), then, in the daemons, the send slot of the real link."""

    src: int
    dst: int
    offered: int  # maps offered to the edge
    replaced: int  # of them, replaced by a newer one while waiting for the link model's declared rate
    passed: int = 0  # maps the link model passed on to a real link (the daemons' send slot; 0 in the simulator)
    superseded: int = 0  # of those, replaced in the send slot before the real link took them
    message_bytes: int | None = None  # mean bytes of its map messages (None: unknown)
    round_s: float | None = None  # seconds between two of its maps (None: unknown)
    declared_rate: float | None = None  # bytes/s of the link model (None: none declared)
    confirmed_rate: float | None = None  # bytes/s the real link's receiver confirmed lately (None: unknown)

    @property
    def starved(self) -> bool:
        """At either stage, at least STARVED_SHARE of at least STARVED_MIN maps that reached it were replaced."""
        return _starved(self.replaced, self.offered) or _starved(self.superseded, self.passed)

    def note(self) -> str | None:
        """A sentence for a report when the edge is starved, else None."""
        parts, rate = [], None
        if _starved(self.replaced, self.offered):
            parts.append(f"{self.replaced} of its {self.offered} maps were replaced while waiting for its rate")
            rate = None if self.declared_rate is None else f"its declared rate is {_kb(self.declared_rate)}/s"
        if _starved(self.superseded, self.passed):
            parts.append(f"{self.superseded} of the {self.passed} maps for its link were replaced in the send slot")
            if rate is None and self.confirmed_rate is not None:
                rate = f"the link carried {_kb(self.confirmed_rate)}/s lately"
        if not parts:
            return None
        text = f"edge {self.src} -> {self.dst} did not carry its maps: " + "; ".join(parts) + ", each by a newer one"
        if self.message_bytes and self.round_s:
            need = self.message_bytes / self.round_s
            text += f" ({_kb(self.message_bytes)} a message every {self.round_s:.2f} s needs {_kb(need)}/s"
            text += ")" if rate is None else f"; {rate})"
        return text + "."


def starved_notes(edges: Iterable[Carried]) -> list[str]:
    """The notes of the starved ``edges``, then once what to do about them (no notes: none starved)."""
    notes = [n for e in edges if (n := e.note())]
    return notes + [ADVICE] if notes else []


def budget_warning(budget: int | None, rate_bytes_per_s: float | None, round_s: float) -> str | None:
    """Before a run: a warning when a fixed ``budget`` is more than the declared rate carries in a round of
    ``round_s`` seconds (its maps would wait and be replaced by newer ones), None when it fits or either is unset."""
    if budget is None or rate_bytes_per_s is None or budget <= rate_bytes_per_s * round_s:
        return None
    carries, fits = int(rate_bytes_per_s * round_s), edge_budget(None, rate_bytes_per_s, round_s)
    return (
        f"a map budget of {budget} B is more than {_kb(rate_bytes_per_s)}/s carries in a round of {round_s:g} s "
        f"({carries} B): most maps will wait and be replaced by newer ones; {fits} B fits (leave the budget unset "
        "for it)"
    )


def status_link_notes(bodies: Mapping[int, Mapping[str, Any]]) -> list[str]:
    """A note per edge whose link did not carry its maps, from each agent's newest status body (agent -> body:
    ``transport.node.Node.status_body`` with the daemon's ``round_s``); a body it cannot read
    gives no note rather than a wrong one."""
    edges = []
    for src, body in sorted(bodies.items()):
        round_s = body.get("round_s")
        outgoing = body.get("edges_out")
        for out in outgoing if isinstance(outgoing, list) else []:  # in the order the sender wrote them (by peer)
            try:
                dst, offered = int(out["dst"]), int(out.get("offered", 0))
                size = int(out.get("bytes_offered", 0)) // offered if offered else None
                carried = Carried(
                    src,
                    dst,
                    offered,
                    int(out.get("replaced", 0)),
                    passed=int(out.get("delivered", 0)),
                    superseded=int(out.get("maps_superseded", 0)),
                    message_bytes=size,
                    round_s=float(round_s) if round_s else None,
                    declared_rate=_rate((out.get("policy") or {}).get("rate_bytes_per_s")),
                    confirmed_rate=_rate(out.get("rate_bytes_per_s")),
                )
            except (KeyError, TypeError, ValueError, AttributeError):
                continue  # a status of another version: no note rather than a wrong one
            edges.append(carried)
    return starved_notes(edges)


def _starved(replaced: int, reached: int) -> bool:
    return reached >= STARVED_MIN and replaced >= STARVED_SHARE * reached


def _kb(n: float) -> str:
    return f"{n / 1e3:.1f} kB" if n >= 1000 else f"{n:.0f} B"


def _rate(value: Any) -> float | None:
    """A status's bytes per second as a float (None stays None; anything else raises ValueError/TypeError)."""
    return None if value is None else float(value)
