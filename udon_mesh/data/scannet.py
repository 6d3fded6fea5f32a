"""ScanNet as exported by the ScanNet SensReader (``reader.py --export_color_images --export_depth_images ...``).

Layout of a scene folder (e.g. ``scans/scene0000_00``; a ``frames/`` subfolder holding the same is accepted)::

    color/N.jpg                       colour, 1296x968 (resized to the depth resolution when read)
    depth/N.png  (or N.pgm)           uint16 depth in millimetres, 640x480
    pose/N.txt                        4x4 camera-to-world; some are -inf (tracking lost) and are skipped
    intrinsic/intrinsic_depth.txt     4x4 K of the depth camera (used unless agents.toml gives `intrinsics`)
    scene0000_00_vh_clean_2.ply       optional ground-truth mesh

N counts from 0 without zero padding. Poses are camera-to-world with OpenCV camera axes (NICE-SLAM and Co-SLAM
flip the y and z columns only to feed their OpenGL-axis renderers); we keep them as they are.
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
    config_hint,
    image_size,
    intrinsics_from_matrix,
    numbered_files,
    read_matrix,
    read_pose,
    require_folder,
)
from udon_mesh.errors import DataError

SCANNET_DEPTH_SCALE = 1000.0  # depth PNGs are in millimetres (Co-SLAM scannet.yaml png_depth_scale)

_COLOUR = re.compile(r"^(\d+)\.(?:jpg|jpeg|png)$")
_DEPTH = re.compile(r"^(\d+)\.(?:png|pgm)$")
_POSE = re.compile(r"^(\d+)\.txt$")


class ScanNetDataset(PosedImageDataset):
    """A ScanNet scene exported by SensReader (see module docstring)."""

    def __init__(
        self,
        path: Path,
        *,
        name: str | None = None,
        options: ImageOptions = ImageOptions(),
        mesh: Path | None = None,
    ) -> None:
        path = require_folder(Path(path), "ScanNet scene")
        name = name or path.name
        root = path / "frames" if not (path / "color").is_dir() and (path / "frames" / "color").is_dir() else path
        for sub in ("color", "depth", "pose"):
            if not (root / sub).is_dir():
                raise DataError(
                    f"ScanNet scene {path} has no {sub}/ folder; export it with the ScanNet SensReader "
                    "(color/N.jpg, depth/N.png, pose/N.txt)"
                )
        colour = numbered_files(root / "color", _COLOUR)
        depth = numbered_files(root / "depth", _DEPTH)
        pose = numbered_files(root / "pose", _POSE)
        if not colour and not depth and not pose:
            raise DataError(f"ScanNet scene {path}: color/, depth/ and pose/ hold no numbered frames")
        numbers = common_frames(f"ScanNet scene {path}", colour=colour, depth=depth, pose=pose)
        sources = [FrameSource(colour[k], depth[k], read_pose(pose[k]), str(pose[k])) for k in numbers]
        if mesh is None:
            mesh = next(iter(sorted(path.glob("*_vh_clean_2.ply"))), None)
        super().__init__(
            name,
            sources,
            options,
            default_intrinsics=lambda: _intrinsics_file(root, name, image_size(sources[0].depth)),
            default_depth_scale=SCANNET_DEPTH_SCALE,
            resize_rgb_to_depth=True,
            mesh_path=mesh,
        )


def _intrinsics_file(root: Path, name: str, size: tuple[int, int]) -> Intrinsics:
    """The depth camera's K from intrinsic/intrinsic_depth.txt, for images of ``size`` (width, height)."""
    k_file = root / "intrinsic" / "intrinsic_depth.txt"
    if not k_file.is_file():
        raise DataError(
            f"ScanNet scene {root} has no intrinsic/intrinsic_depth.txt; export it with SensReader "
            f"(--export_intrinsics) or {config_hint(name, 'intrinsics')} "
            "(e.g. { fx = 577.59, fy = 578.73, cx = 318.91, cy = 242.68 } for scene0000_00)"
        )
    return intrinsics_from_matrix(read_matrix(k_file, "intrinsics file"), *size, k_file)
