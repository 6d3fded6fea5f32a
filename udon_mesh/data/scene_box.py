"""A scene known only by its box: what a collector of a live team has when no recording of the scene is given.

Live agents map a box fixed in advance (``[live] bounds``); their maps can be meshed over it, but there are no
frames to cull a mesh by, no trajectory and no ground truth. :class:`SceneBox` is that: an RGBDDataset of no
frames whose ``bounds`` is the box.
"""

from __future__ import annotations

import numpy as np

from udon_mesh.data.frame import Frame, Intrinsics, RGBDDataset, SceneBounds
from udon_mesh.errors import DataError


class SceneBox(RGBDDataset):
    """No frames, no ground truth, only ``bounds`` (named ``name``, e.g. the agents' ``live:robot0``)."""

    def __init__(self, name: str, bounds: SceneBounds):
        self.name = name
        self._bounds = bounds

    def __len__(self) -> int:
        return 0

    def __getitem__(self, i: int) -> Frame:
        raise DataError(f"{self.name} is a scene box: it has no frames")

    @property
    def intrinsics(self) -> Intrinsics:
        raise DataError(f"{self.name} is a scene box: it has no camera")

    def poses(self) -> np.ndarray:
        return np.zeros((0, 4, 4))

    @property
    def bounds(self) -> SceneBounds:
        return self._bounds
