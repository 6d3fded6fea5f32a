"""The plain records the codec turns into bytes and back (no I/O, no wire format here)."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class MapMessage:
    """Agent ``sender``'s map Theta_i and uncertainty counters u_i (UDON Eq. 4) at ``version``.

    ``theta``: float32 [P, F] hash-grid table (all levels concatenated, see ``HashGrid.level_offsets``).
    ``counters``: int32 [P, F], one counter per hash-grid parameter.
    ``version``: the sender's round number when the message was made; strictly increasing per sender.
    """

    sender: int
    version: int
    theta: torch.Tensor
    counters: torch.Tensor
