"""The frame record every dataset returns, and the dataset interface.

Conventions (all loaders convert to these):
- ``rgb``: float32 [H, W, 3] in [0, 1].
- ``depth``: float32 [H, W] in metres; 0 means "no measurement".
- ``c2w``: float64 [4, 4] camera-to-world, OpenCV camera axes (x right, y down, z forward), metres; rigid (its
  3x3 part a rotation: :func:`rigid` replaces a nearly orthonormal one read from a file by the nearest rotation).
- pixel (u, v) centre maps to the camera ray ((u - cx) / fx, (v - cy) / fy, 1).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np


def rigid(c2w: np.ndarray) -> np.ndarray:
    """[..., 4, 4] poses with each 3x3 part replaced by its nearest rotation (polar factor, U V^T of its SVD).

    Pose files print rotations that are orthonormal only to ~1e-4 (7-Scenes: 1.5e-4), which scales and shears
    the rays; a unit quaternion (a tf transform in a bag) can carry only the rigid pose. Expects det > 0.
    """
    out = np.array(c2w, dtype=np.float64)
    u, _, vt = np.linalg.svd(out[..., :3, :3])
    out[..., :3, :3] = u @ vt
    return out


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of an image of ``width`` x ``height`` pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def scaled(self, factor: float) -> Intrinsics:
        """Intrinsics of the image downscaled by ``factor`` (e.g. 4 -> a quarter of the width)."""
        w, h = int(round(self.width / factor)), int(round(self.height / factor))
        sx, sy = w / self.width, h / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, w, h)

    def matrix(self) -> np.ndarray:
        """3x3 K."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)


@dataclass(frozen=True)
class SceneBounds:
    """Axis-aligned world box [lo, hi] in metres that the map covers."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    def __post_init__(self) -> None:
        if len(self.lo) != 3 or len(self.hi) != 3 or any(hi <= lo for lo, hi in zip(self.lo, self.hi)):
            raise ValueError(f"scene bounds need lo < hi on every axis, got lo={self.lo} hi={self.hi}")

    @property
    def extent(self) -> np.ndarray:
        """[3] side lengths in metres."""
        return np.asarray(self.hi, dtype=np.float64) - np.asarray(self.lo, dtype=np.float64)

    def as_array(self) -> np.ndarray:
        """[2, 3] array (row 0 = lo, row 1 = hi)."""
        return np.array([self.lo, self.hi], dtype=np.float64)


@dataclass(frozen=True)
class Frame:
    """One posed RGB-D frame (see module docstring for conventions)."""

    index: int  # position of the frame in its dataset (after skipping invalid frames)
    rgb: np.ndarray  # [H, W, 3] float32 in [0, 1]
    depth: np.ndarray  # [H, W] float32 metres, 0 = missing
    c2w: np.ndarray  # [4, 4] float64 camera-to-world (OpenCV axes)
    intrinsics: Intrinsics


class RGBDDataset(ABC):
    """A lazily loaded sequence of posed RGB-D frames.

    ``dataset[i]`` reads frame i from disk (or renders it) on demand; a dataset never holds all frames.
    """

    name: str

    @abstractmethod
    def __len__(self) -> int: ...

    @abstractmethod
    def __getitem__(self, i: int) -> Frame: ...

    @property
    @abstractmethod
    def intrinsics(self) -> Intrinsics:
        """Intrinsics of every frame (after any downscale)."""

    @abstractmethod
    def poses(self) -> np.ndarray:
        """[n, 4, 4] camera-to-world of every frame, cheap (no image loading)."""

    @property
    @abstractmethod
    def bounds(self) -> SceneBounds:
        """World box the map covers (from config, the scene, or the depth back-projection with a margin)."""

    def gt_mesh(self):  # -> trimesh.Trimesh | None
        """Ground-truth surface mesh when the dataset has one, else None."""
        return None
