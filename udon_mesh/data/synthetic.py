"""The built-in ``synthetic-room`` dataset: a seeded furnished room rendered analytically, no download needed.

Defaults (small enough for CPU mapping): a 6 x 5 x 2.7 m room, 300 frames of 160 x 120 pixels with
fx = fy = 0.625 * width (77.3 deg horizontal, 61.9 deg vertical field of view), exact depth up to 8 m.
Frames are rendered on first access and cached as compressed npz files, one per frame, under
``<cache root>/<cache key>/``; the cache root is ``cache_dir``, else ``$UDON_CACHE/synthetic``, else
``~/.cache/udon-mesh/synthetic``. Files are written to a temporary name and renamed, so concurrent processes
can share a cache. Colour is quantised to 8 bits, exactly as stored, so a rendered and a cached frame are
bit-identical. The camera path's poses are cached there too (``path.npz``, float64 as computed).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import operator
import os
import tempfile
import warnings
import zipfile
from pathlib import Path

import numpy as np

from udon_mesh.data.frame import Frame, Intrinsics, RGBDDataset, SceneBounds
from udon_mesh.data.synthetic_layout import furnished_room
from udon_mesh.data.synthetic_scene import Scene
from udon_mesh.data.synthetic_trajectory import CameraPath, room_path
from udon_mesh.errors import ConfigError

GENERATOR_VERSION = 1  # bump whenever the scene, the path or the renderer changes: it is part of the cache key
MAX_DEPTH = 8.0  # metres; farther hits read as 0 (no measurement), like a depth camera's range limit
FOCAL_PER_WIDTH = 0.625  # fx = fy = 0.625 * width -> 77.3 deg horizontal FOV (Replica's is 90, Kinect's ~60)
BOUNDS_MARGIN = 0.1  # metres added around the room box for ``bounds``
MIN_SIZE = (3.5, 3.0, 2.2)  # metres: smallest room the camera path and the furniture fit in


def default_cache_root() -> Path:
    """``$UDON_CACHE/synthetic`` when UDON_CACHE is set, else ``~/.cache/udon-mesh/synthetic``."""
    env = os.environ.get("UDON_CACHE")
    return Path(env) / "synthetic" if env else Path.home() / ".cache" / "udon-mesh" / "synthetic"


class SyntheticRoom(RGBDDataset):
    """Seeded furnished room, rendered along :func:`room_path` (ground robot / handheld, zone by zone).

    ``seed`` picks the furniture, its sizes, positions and textures; ``size`` is (x length, y width, height) in
    metres; ``depth_noise`` (default 0: exact depth) is the standard deviation in metres of seeded Gaussian depth
    noise at 1 m, growing with depth squared like a structured-light sensor.
    """

    name = "synthetic-room"

    def __init__(
        self,
        seed: int = 0,
        size: tuple[float, float, float] = (6.0, 5.0, 2.7),
        n_frames: int = 300,
        width: int = 160,
        height: int = 120,
        cache_dir: str | Path | None = None,
        *,
        depth_noise: float = 0.0,
    ):
        size = tuple(float(s) for s in size)
        if len(size) != 3 or any(s < m for s, m in zip(size, MIN_SIZE)):
            raise ConfigError(f"synthetic room size {size} is too small; use at least {MIN_SIZE} metres (x, y, z)")
        if n_frames < 2 or width < 8 or height < 8:
            raise ConfigError(
                f"synthetic room needs n_frames >= 2 and at least 8 x 8 pixels, got {n_frames} "
                f"frames of {width} x {height}"
            )
        if depth_noise < 0:
            raise ConfigError(f"depth_noise must be >= 0 metres, got {depth_noise}")
        self.seed, self.size, self.n_frames, self.depth_noise = int(seed), size, int(n_frames), float(depth_noise)
        f = FOCAL_PER_WIDTH * width
        self._intrinsics = Intrinsics(f, f, (width - 1) / 2, (height - 1) / 2, int(width), int(height))
        self.cache_path = Path(cache_dir) if cache_dir is not None else default_cache_root()
        self.cache_path = self.cache_path / self.cache_key
        self.n_rendered = 0  # frames this instance rendered (the others came from the cache)
        self._cache_ok = True
        self._mesh = None
        self._poses, positions = self._camera_path()  # [n, 4, 4] poses, [m, 3] camera centres along the path
        self.scene: Scene = furnished_room(self.seed, size, positions)

    @property
    def cache_key(self) -> str:
        """Folder name of this configuration's cache: readable fields plus a hash of all of them."""
        params = dict(
            version=GENERATOR_VERSION,
            seed=self.seed,
            size=self.size,
            n_frames=self.n_frames,
            width=self.intrinsics.width,
            height=self.intrinsics.height,
            depth_noise=self.depth_noise,
        )
        digest = hashlib.sha1(json.dumps(params, sort_keys=True).encode()).hexdigest()[:10]
        dims = "x".join(f"{s:g}" for s in self.size)
        return (
            f"v{GENERATOR_VERSION}-seed{self.seed}-{dims}-n{self.n_frames}-"
            f"{self.intrinsics.width}x{self.intrinsics.height}-{digest}"
        )

    def __len__(self) -> int:
        return self.n_frames

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intrinsics

    @property
    def bounds(self) -> SceneBounds:
        lo, hi = self.scene.lo - BOUNDS_MARGIN, self.scene.hi + BOUNDS_MARGIN
        return SceneBounds(tuple(float(v) for v in lo), tuple(float(v) for v in hi))

    def poses(self) -> np.ndarray:
        return self._poses.copy()

    def gt_mesh(self):
        """Exact surface of the room and its furniture (the parts no other solid covers), a trimesh.Trimesh."""
        if self._mesh is None:
            self._mesh = self.scene.gt_mesh()
        return self._mesh.copy()

    def __getitem__(self, i: int) -> Frame:
        i = operator.index(i)
        if not -self.n_frames <= i < self.n_frames:
            raise IndexError(f"frame {i} out of range for {self.n_frames} frames")
        i %= self.n_frames
        rgb8, depth = self._load(i)
        rgb = rgb8.astype(np.float32) / np.float32(255.0)
        return Frame(i, rgb, depth, self._poses[i].copy(), self.intrinsics)

    def render(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Render frame i without the cache: uint8 RGB [H, W, 3] and float32 depth [H, W] (metres, 0 = none)."""
        rgb, depth = self.scene.render(self._poses[i], self.intrinsics, MAX_DEPTH)
        depth = depth.astype(np.float32)
        if self.depth_noise > 0:
            noise = np.random.default_rng([self.seed, i]).standard_normal(depth.shape).astype(np.float32)
            depth = np.where(depth > 0, np.maximum(depth + self.depth_noise * depth**2 * noise, 1e-3), 0.0)
            depth = depth.astype(np.float32)
        return np.round(rgb * 255.0).astype(np.uint8), depth

    def _camera_path(self) -> tuple[np.ndarray, np.ndarray]:
        """Frame poses [n, 4, 4] and dense camera centres [m, 3] of :func:`room_path`, from the cache (``path.npz``,
        float64 as computed) when there, else computed and cached: building the path imports scipy's
        interpolation (~40 MB in every process that reads the room)."""
        file = self.cache_path / "path.npz"
        try:
            with np.load(file) as z:
                poses, positions = z["poses"], z["positions"]
            if poses.shape == (self.n_frames, 4, 4) and positions.ndim == 2 and positions.shape[1] == 3:
                return poses, positions
        except (OSError, KeyError, ValueError, zipfile.BadZipFile):
            pass
        path: CameraPath = room_path(self.size)
        poses, positions = path.poses(self.n_frames), path.positions()
        with contextlib.suppress(OSError):  # an unwritable cache is reported once, by the first frame (_load)
            _atomic_savez(file, poses=poses, positions=positions)
        return poses, positions

    def _load(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame i from the cache, rendering (and caching) it when it is missing or unreadable."""
        file = self.cache_path / f"frame_{i:06d}.npz"
        shape = (self.intrinsics.height, self.intrinsics.width)
        try:
            with np.load(file) as z:
                rgb8, depth = z["rgb"], z["depth"]
            if rgb8.shape == (*shape, 3) and depth.shape == shape:
                return rgb8, depth
        except (OSError, KeyError, ValueError, zipfile.BadZipFile):
            pass
        rgb8, depth = self.render(i)
        self.n_rendered += 1
        if self._cache_ok:
            try:
                _atomic_savez(file, rgb=rgb8, depth=depth)
            except OSError as err:
                self._cache_ok = False
                warnings.warn(
                    f"cannot write the synthetic-room cache at {self.cache_path} ({err}); frames will be "
                    f"rendered on every access. Set UDON_CACHE to a writable folder.",
                    stacklevel=3,
                )
        return rgb8, depth


def _atomic_savez(path: Path, **arrays: np.ndarray) -> None:
    """Write a compressed npz to a temporary file next to ``path``, then rename it into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez_compressed(f, **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
