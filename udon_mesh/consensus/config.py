"""Typed configuration of the consensus algorithms (UDON and its baselines), built once and passed down.

Sources: UDON = ``shared/seed/udon_paper.tex`` and the authors' code (labicon/UDON ``main.py``, configs
``configs/Replica/*.yaml``); RAMEN = labicon/RAMEN, which shares the same ``rho`` and weight scaling.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from udon_mesh.errors import ConfigError

SILENT_EDGES = ("anchor", "drop")  # UDON's rules for an edge not heard this round (consensus/silent_edges.py)


class ConsensusConfigError(ConfigError, ValueError):
    """A ``ConsensusConfig`` field is out of range.

    It is a :class:`ConfigError` (printed without traceback) and a ``ValueError``, so
    ``udon_common.conf.parse_dataclass`` can prefix the file and key it came from.
    """


@dataclass(frozen=True)
class ConsensusConfig:
    """Step sizes and weight range of the consensus updates, Eqs. (1), (2), (5)-(7).

    ``beta_l`` / ``beta_u`` are absolute weights: the authors' code scales the uncertainty weights of Eq. (5)
    into ``[rho / 1000, rho]`` and uses them in place of ``rho * W`` in Eqs. (6) and (7), so the weights
    already carry the step size (see ``udon.py``).
    """

    rho: float = 1e-4  # consensus step size rho, Eqs. (1), (2) (UDON/RAMEN configs multi_agents.rho)
    beta_l: float | None = None  # lower end of the Eq. (5) weights; unset: rho / 1000 (UDON code a_1)
    beta_u: float | None = None  # upper end of the Eq. (5) weights; unset: rho (UDON code b_1)
    primal_steps: int = 10  # B of Algorithm 1: primal steps per round (UDON/RAMEN configs mapping.iters)
    # UDON: an edge not heard this round; anchor (ours) keeps its Eq. (7) term from the peer's last map, drop is the
    # paper's (consensus/silent_edges.py)
    silent_edges: str = "anchor"

    def __post_init__(self) -> None:
        if not _positive_number(self.rho):
            raise ConsensusConfigError(f"rho must be a positive finite number (UDON uses 1e-4), got {self.rho!r}")
        for name in ("beta_l", "beta_u"):
            value = getattr(self, name)
            if value is not None and not _positive_number(value):
                raise ConsensusConfigError(
                    f"{name} must be a positive finite number or left unset (default from rho), got {value!r}"
                )
        lo, hi = self.weight_bounds
        if lo > hi:
            raise ConsensusConfigError(
                f"beta_l ({lo:g}) must not exceed beta_u ({hi:g}); the defaults are rho/1000 and rho"
            )
        steps = self.primal_steps
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise ConsensusConfigError(f"primal_steps (B) must be an integer >= 1 (UDON uses 10), got {steps!r}")
        if self.silent_edges not in SILENT_EDGES:
            raise ConsensusConfigError(
                f"silent_edges must be one of {', '.join(SILENT_EDGES)} (the paper: drop), got {self.silent_edges!r}"
            )

    @property
    def weight_bounds(self) -> tuple[float, float]:
        """(beta_l, beta_u) with the defaults resolved from ``rho``."""
        lo = self.rho / 1000.0 if self.beta_l is None else float(self.beta_l)
        hi = self.rho if self.beta_u is None else float(self.beta_u)
        return lo, hi


def _positive_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0
