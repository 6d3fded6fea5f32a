"""Typed configuration of the consensus algorithms (UDON and its baselines), built once and passed down.

Sources: UDON = ``shared/seed/udon_paper.tex`` and the authors' code (labicon/UDON ``main.py``, configs
``configs/Replica/*.yaml``); RAMEN = labicon/RAMEN, which shares the same ``rho`` and weight scaling.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from udon_mesh.errors import ConfigError


SILENT_EDGES = ("anchor", "drop")  # UDON's rules for an edge not heard this round (udon.py's docstring)


class ConsensusConfigError(ConfigError, ValueError):
    """A ``ConsensusConfig`` field is out of range.

    It is a :class:`ConfigError` (printed without traceback) and a ``ValueError``, so
    ``conf_parse.parse_dataclass`` can prefix the file and key it came from.
    """


@dataclass(frozen=True)
class ConsensusConfig:
    """Step sizes and weight range of the consensus updates, Eqs. (1), (2), (5)-(7).

    ``beta_l`` / ``beta_u`` are absolute weights: the authors' code scales the uncertainty weights of Eq. (5)
    into ``[rho / 1000, rho]`` and uses them in place of ``rho * W`` in Eqs. (6) and (7), so the weights
    already carry the step size (see ``udon.py``).
    """

    rho: float = 1e-4  # step size rho of Eqs. (1), (2); UDON/RAMEN configs `multi_agents.rho: 0.0001`
    beta_l: float | None = None  # lower end of the Eq. (5) weight range; None -> rho / 1000 (authors' code, a_1)
    beta_u: float | None = None  # upper end of the Eq. (5) weight range; None -> rho (authors' code, b_1)
    primal_steps: int = 10  # B of Algorithm 1, primal steps per round; UDON/RAMEN configs `mapping.iters: 10`
    silent_edges: str = "anchor"  # UDON only: an edge not heard this round (SILENT_EDGES; the paper: "drop")
    # UDON only: an edge's Eq. (6) step is tentative until the peer's StepRecord shows it took the same step (the
    # same pair of map versions), and undone when it shows it did not; needs rounds on a common clock (udon.py)
    matched_steps: bool = False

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
        if not isinstance(self.matched_steps, bool):
            raise ConsensusConfigError(f"matched_steps must be true or false, got {self.matched_steps!r}")

    @property
    def weight_bounds(self) -> tuple[float, float]:
        """(beta_l, beta_u) with the defaults resolved from ``rho``."""
        lo = self.rho / 1000.0 if self.beta_l is None else float(self.beta_l)
        hi = self.rho if self.beta_u is None else float(self.beta_u)
        return lo, hi


def _positive_number(value: object) -> bool:
    return (
        isinstance(value, (int, float))
        and not isinstance(value, bool)
        and math.isfinite(value)
        and value > 0
    )
