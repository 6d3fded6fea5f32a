"""Theta_initial, version 0 of every map: the common start of a team (Algorithm 1) and a base every reader holds."""

from __future__ import annotations

import torch

from transport.messages import MapMessage
from udon_mesh.config import GridConfig
from udon_mesh.data.frame import SceneBounds
from udon_mesh.map.hashgrid import HashGrid


def initial_map(grid: GridConfig, bounds: SceneBounds, seed: int) -> MapMessage:
    """Theta_initial (version 0, zero counters), drawn from the team seed: every agent of a team starts from it, and
    every reader of the team's map messages and snapshots (``MapReceiver``) needs it."""
    table = HashGrid(grid, bounds, seed=seed).table.detach()  # [P, F]
    return MapMessage(0, 0, table.clone(), torch.zeros(table.shape, dtype=torch.int32))
