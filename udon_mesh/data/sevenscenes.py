"""Microsoft 7-Scenes (Kinect v1), one sequence folder (e.g. ``redkitchen/seq-01``).

Layout::

    frame-000000.color.png (or .jpg)   colour, 640x480
    frame-000000.depth.png             uint16 depth in millimetres, 640x480; 0 and 65535 mean "no depth"
    frame-000000.pose.txt              4x4 camera-to-world, metres (KinectFusion reference poses)
    camera-intrinsics.txt              optional 3x3 K of the depth images (else fx = fy = 585, cx = 320, cy = 240)

Poses use OpenCV camera axes. Colour and depth are NOT registered to each other in 7-Scenes (two Kinect
cameras), so colour sits a few pixels off the depth; the intrinsics are those of the depth camera.
"""

from __future__ import annotations

import re
from pathlib import Path

from udon_mesh.data.frame import Intrinsics
from udon_mesh.data.images import (
    FrameSource,
    ImageOptions,
    PosedImageDataset,
    common_frames,
    image_size,
    intrinsics_from_matrix,
    numbered_files,
    read_matrix,
    read_pose,
    require_folder,
)
from udon_mesh.errors import DataError

# 7-Scenes dataset page: "principle point (320, 240), focal length (585, 585)".
SEVENSCENES_INTRINSICS = Intrinsics(fx=585.0, fy=585.0, cx=320.0, cy=240.0, width=640, height=480)
SEVENSCENES_DEPTH_SCALE = 1000.0  # millimetres
SEVENSCENES_INVALID_DEPTH = (0.0, 65535.0)  # raw values that mean "no measurement"

_COLOUR = re.compile(r"^frame-(\d+)\.color\.(?:png|jpg|jpeg)$")
_DEPTH = re.compile(r"^frame-(\d+)\.depth\.png$")
_POSE = re.compile(r"^frame-(\d+)\.pose\.txt$")


class SevenScenesDataset(PosedImageDataset):
    """A 7-Scenes sequence (see module docstring)."""

    def __init__(
        self,
        path: Path,
        *,
        name: str | None = None,
        options: ImageOptions = ImageOptions(),
    ) -> None:
        path = require_folder(Path(path), "7-Scenes sequence")
        name = name or path.name
        colour = numbered_files(path, _COLOUR)
        depth = numbered_files(path, _DEPTH)
        pose = numbered_files(path, _POSE)
        if not colour and not depth and not pose:
            seqs = sorted(p.name for p in path.glob("seq-*") if p.is_dir())
            hint = f"; point at one sequence folder, e.g. {path / seqs[0]}" if seqs else ""
            raise DataError(f"no 7-Scenes frames (frame-NNNNNN.color.png/.depth.png/.pose.txt) in {path}{hint}")
        numbers = common_frames(f"7-Scenes sequence {path}", colour=colour, depth=depth, pose=pose)
        sources = [FrameSource(colour[k], depth[k], read_pose(pose[k]), str(pose[k])) for k in numbers]
        super().__init__(
            name,
            sources,
            options,
            default_intrinsics=lambda: _intrinsics(path, sources[0].depth),
            default_depth_scale=SEVENSCENES_DEPTH_SCALE,
            invalid_depth=SEVENSCENES_INVALID_DEPTH,
        )


def _intrinsics(path: Path, first_depth: Path) -> Intrinsics:
    """camera-intrinsics.txt (a K without a size: that of the depth images), else the dataset's defaults."""
    k_file = path / "camera-intrinsics.txt"
    if not k_file.is_file():
        return SEVENSCENES_INTRINSICS
    return intrinsics_from_matrix(read_matrix(k_file, "intrinsics file"), *image_size(first_depth), k_file)
