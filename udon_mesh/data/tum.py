"""TUM RGB-D (e.g. ``rgbd_dataset_freiburg1_desk``).

Layout of a sequence folder::

    rgb.txt           "timestamp rgb/TIMESTAMP.png" per line ('#' lines are comments)
    depth.txt         "timestamp depth/TIMESTAMP.png" per line; uint16, raw / 5000 = metres
    groundtruth.txt   "timestamp tx ty tz qx qy qz qw" per line: camera-to-world (motion capture), metres

Each colour frame is paired with the nearest depth image and the nearest ground-truth pose; it is kept only when
both lie within ``time_tolerance`` seconds (NICE-SLAM / Co-SLAM ``associate_frames``, max_dt = 0.08 s).
The pose is camera-to-world with OpenCV camera axes (optical frame); NICE-SLAM and Co-SLAM flip its y and z
columns only for their OpenGL-axis renderers, so we keep it as it is.
Lens distortion is not removed (freiburg1/2 colour images are distorted slightly; Co-SLAM undistorts them).
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np

from udon_common.lazy import lazy
from udon_mesh.data.frame import Intrinsics
from udon_mesh.data.images import DataWarning, FrameSource, ImageOptions, PosedImageDataset, require_folder
from udon_mesh.errors import DataError

transform = lazy("scipy.spatial.transform")  # Rotation, once the poses are read

TUM_DEPTH_SCALE = 5000.0  # TUM RGB-D file formats page: depth images are scaled by a factor of 5000
TUM_TIME_TOLERANCE = 0.08  # seconds; NICE-SLAM / Co-SLAM associate_frames max_dt
TUM_SIZE = (640, 480)
# Calibrated intrinsics from the TUM RGB-D "camera calibration" page, chosen by the sensor in the folder name.
TUM_INTRINSICS = {
    "freiburg1": Intrinsics(517.3, 516.5, 318.6, 255.3, *TUM_SIZE),
    "freiburg2": Intrinsics(520.9, 521.0, 325.1, 249.7, *TUM_SIZE),
    "freiburg3": Intrinsics(535.4, 539.2, 320.1, 247.6, *TUM_SIZE),
}
TUM_DEFAULT_INTRINSICS = Intrinsics(525.0, 525.0, 319.5, 239.5, *TUM_SIZE)  # TUM's "ROS default" camera
_SENSOR = re.compile(r"freiburg([123])|fr([123])(?:_|$)")


class TUMDataset(PosedImageDataset):
    """A TUM RGB-D sequence (see module docstring)."""

    def __init__(
        self,
        path: Path,
        *,
        name: str | None = None,
        options: ImageOptions = ImageOptions(),
        time_tolerance: float | None = None,
    ) -> None:
        path = require_folder(Path(path), "TUM sequence")
        name = name or path.name
        tol = TUM_TIME_TOLERANCE if time_tolerance is None else time_tolerance
        rgb_t, rgb_files = _read_file_list(path / "rgb.txt", path)
        depth_t, depth_files = _read_file_list(path / "depth.txt", path)
        pose_t, pose_rows, pose_lines = _read_groundtruth(path / "groundtruth.txt")
        j = nearest_index(depth_t, rgb_t)  # [n_rgb] index of the nearest depth image
        k = nearest_index(pose_t, rgb_t)  # [n_rgb] index of the nearest pose
        ok = (np.abs(depth_t[j] - rgb_t) <= tol) & (np.abs(pose_t[k] - rgb_t) <= tol)  # [n_rgb]
        if not ok.any():
            raise DataError(
                f"TUM sequence {path}: no colour frame has a depth image and a ground-truth pose within "
                f"{tol} s; check the timestamps in rgb.txt, depth.txt and groundtruth.txt, or raise "
                f"`time_tolerance` in [datasets.{name}] of agents.toml"
            )
        if not ok.all():
            warnings.warn(
                f"dataset '{name}': {int((~ok).sum())} of {len(rgb_t)} colour frames have no depth image or "
                f"ground-truth pose within {tol} s and are skipped",
                DataWarning,
                stacklevel=2,
            )
        sources = [
            FrameSource(
                rgb_files[i],
                depth_files[j[i]],
                _pose_matrix(pose_rows[k[i]]),
                f"{path / 'groundtruth.txt'} line {pose_lines[k[i]]}",
            )
            for i in np.flatnonzero(ok)
        ]
        super().__init__(
            name,
            sources,
            options,
            default_intrinsics=lambda: _default_intrinsics(path),
            default_depth_scale=TUM_DEPTH_SCALE,
        )


def _default_intrinsics(path: Path) -> Intrinsics:
    m = _SENSOR.search(path.resolve().name)
    if m is None:
        return TUM_DEFAULT_INTRINSICS
    return TUM_INTRINSICS[f"freiburg{m.group(1) or m.group(2)}"]


def _data_lines(path: Path, what: str):
    """(1-based line number, fields) of the non-comment lines of a TUM list file."""
    if not path.is_file():
        raise DataError(f"TUM sequence {path.parent} has no {path.name} ({what})")
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if line.strip() and not line.lstrip().startswith("#"):
            yield lineno, line.split()


def _read_file_list(path: Path, root: Path) -> tuple[np.ndarray, list[Path]]:
    """rgb.txt / depth.txt -> (timestamps [n] sorted, image paths)."""
    rows = []
    for lineno, fields in _data_lines(path, "lines 'timestamp filename'"):
        try:
            t = float(fields[0])
        except ValueError:
            raise DataError(f"{path} line {lineno}: {fields[0]!r} is not a timestamp") from None
        if len(fields) != 2:
            raise DataError(f"{path} line {lineno} has {len(fields)} fields; expected 'timestamp filename'")
        file = root / fields[1]
        if not file.is_file():
            raise DataError(f"{path} line {lineno} names {fields[1]}, which does not exist in {root}")
        rows.append((t, file))
    if not rows:
        raise DataError(f"{path} lists no images")
    rows.sort(key=lambda r: r[0])
    return np.array([r[0] for r in rows]), [r[1] for r in rows]


def _read_groundtruth(path: Path) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """groundtruth.txt -> (timestamps [m] sorted, rows [m, 7] tx ty tz qx qy qz qw, line numbers)."""
    rows = []
    for lineno, fields in _data_lines(path, "lines 'timestamp tx ty tz qx qy qz qw'"):
        if len(fields) != 8:
            raise DataError(f"{path} line {lineno} has {len(fields)} fields; expected 'timestamp tx ty tz qx qy qz qw'")
        try:
            rows.append((lineno, [float(x) for x in fields]))
        except ValueError:
            raise DataError(f"{path} line {lineno} is not a list of numbers") from None
    if not rows:
        raise DataError(f"{path} lists no poses")
    rows.sort(key=lambda r: r[1][0])
    data = np.array([r[1] for r in rows], dtype=np.float64)  # [m, 8]
    return data[:, 0], data[:, 1:], [r[0] for r in rows]


def nearest_index(sorted_t: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Index into ``sorted_t`` [m] of the nearest value to each of ``t`` [n]."""
    right = np.clip(np.searchsorted(sorted_t, t), 1, len(sorted_t) - 1) if len(sorted_t) > 1 else np.zeros(len(t), int)
    left = np.maximum(right - 1, 0)
    return np.where(np.abs(sorted_t[left] - t) <= np.abs(sorted_t[right] - t), left, right)


def _pose_matrix(row: np.ndarray) -> np.ndarray:
    """[7] tx ty tz qx qy qz qw -> [4, 4]; a zero or non-finite quaternion gives a NaN pose (skipped later)."""
    c2w = np.full((4, 4), np.nan)
    q = row[3:]
    norm = float(np.linalg.norm(q))
    if np.isfinite(row).all() and norm > 1e-6:
        c2w = np.eye(4)
        c2w[:3, :3] = transform.Rotation.from_quat(q / norm).as_matrix()  # scipy order: x, y, z, w (as TUM)
        c2w[:3, 3] = row[:3]
    return c2w
