"""Plain message objects exchanged between consensus agents (the wire encoding lives in ``transport``)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from udon_mesh.config import GridConfig
from udon_mesh.data.frame import SceneBounds
from udon_mesh.map.hashgrid import HashGrid


@dataclass(frozen=True)
class MapMessage:
    """Agent ``sender``'s map Theta_i and uncertainty counters u_i (Eq. 4) at ``version``.

    ``theta``: float32 [P, F] hash-grid table (all levels concatenated, see ``HashGrid.level_offsets``).
    ``counters``: int32 [P, F], one counter per hash-grid parameter.
    ``version``: the sender's round number when the message was made; strictly increasing per sender.
    """

    sender: int
    version: int
    theta: torch.Tensor
    counters: torch.Tensor


STEP_WINDOW = 64  # rounds a StepRecord covers; a tentative step unresolved for longer is undone


@dataclass(frozen=True)
class StepRecord:
    """Which Eq. (6) steps agent ``sender`` took on its edge to the recipient (UDON's matched steps, udon.py).

    ``round``: rounds the sender has completed, so its steps for its versions below ``round`` are final.
    ``pairs``: (sender's map version, recipient's map version) of every step it took on this edge for its versions
    in ``[round - STEP_WINDOW, round)``, oldest first.
    ``life``: the sender's dual life (a random id, new whenever its duals start from zero); ``peer_life``: the
    recipient's life the sender's dual for it counts from (0: none yet).
    """

    sender: int
    round: int
    pairs: tuple[tuple[int, int], ...]
    life: int
    peer_life: int


def initial_map(grid: GridConfig, bounds: SceneBounds, seed: int) -> MapMessage:
    """Theta_initial (version 0, zero counters): every agent of a team starts from it (Algorithm 1), and every
    reader of the team's map messages and snapshots (``MapReceiver``) needs it. Drawn from the team seed."""
    table = HashGrid(grid, bounds, seed=seed).table.detach()  # [P, F]
    return MapMessage(0, 0, table.clone(), torch.zeros(table.shape, dtype=torch.int32))
