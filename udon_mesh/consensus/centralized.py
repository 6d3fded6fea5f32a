"""Centralized oracle: one agent trained on every agent's frames (the driver feeds it all of them)."""

from __future__ import annotations

from udon_mesh.consensus.nocomm import NoCommAgent


class CentralizedAgent(NoCommAgent):
    """Algorithmically ``none``: no consensus terms; its own class so factory and drivers treat it alike."""

    name = "centralized"
