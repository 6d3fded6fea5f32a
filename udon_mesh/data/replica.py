"""Replica as rendered by NICE-SLAM (the layout Co-SLAM and UDON read).

Layout of a scene folder (e.g. ``Replica/room0``)::

    results/frame000000.jpg    colour, 1200x680
    results/depth000000.png    uint16 depth, raw / 6553.5 = metres
    traj.txt                   line i: row-major 4x4 camera-to-world of frame i (16 numbers)
    ../cam_params.json         optional: {"camera": {"w", "h", "fx", "fy", "cx", "cy", "scale"}}
    ../room0_mesh.ply          optional ground-truth mesh (NICE-SLAM download)

Pose convention: traj.txt holds camera-to-world with OpenCV camera axes (x right, y down, z forward). NICE-SLAM
and Co-SLAM flip the y and z columns after reading it (``c2w[:3, 1] *= -1; c2w[:3, 2] *= -1``) because their
renderers shoot OpenGL rays (x right, y up, -z forward); we keep the file's OpenCV axes, as frame.py defines.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from udon_mesh.data.frame import Intrinsics
from udon_mesh.data.images import (
    FrameSource,
    ImageOptions,
    PosedImageDataset,
    common_frames,
    numbered_files,
    require_folder,
)
from udon_mesh.errors import DataError

# NICE-SLAM configs/Replica/replica.yaml (cam: H 680, W 1200, fx = fy = 600, cx 599.5, cy 339.5).
REPLICA_INTRINSICS = Intrinsics(fx=600.0, fy=600.0, cx=599.5, cy=339.5, width=1200, height=680)
REPLICA_DEPTH_SCALE = 6553.5  # NICE-SLAM / Co-SLAM png_depth_scale for Replica

_FRAME = re.compile(r"^frame(\d+)\.(?:jpg|jpeg|png)$")
_DEPTH = re.compile(r"^depth(\d+)\.png$")


class ReplicaDataset(PosedImageDataset):
    """A Replica scene in the NICE-SLAM layout (see module docstring)."""

    def __init__(
        self,
        path: Path,
        *,
        name: str | None = None,
        options: ImageOptions = ImageOptions(),
        mesh: Path | None = None,
    ) -> None:
        """``options`` override cam_params.json, which overrides the NICE-SLAM defaults."""
        path = require_folder(Path(path), "Replica scene")
        name = name or path.name
        results = path / "results"
        if not results.is_dir():
            raise DataError(f"Replica scene {path} has no results/ folder (expected results/frameNNNNNN.jpg)")
        colour = numbered_files(results, _FRAME)
        depth = numbered_files(results, _DEPTH)
        if not colour and not depth:
            raise DataError(f"no frames results/frameNNNNNN.jpg + results/depthNNNNNN.png in {path}")
        numbers = common_frames(f"Replica scene {path}", colour=colour, depth=depth)
        if numbers != list(range(len(numbers))):
            gap = next(i for i, k in enumerate(numbers) if k != i)
            raise DataError(
                f"Replica scene {path}: frames must be numbered 0..{len(numbers) - 1} to match traj.txt lines, "
                f"but frame {gap} is missing"
            )
        poses, lines = _read_traj(path / "traj.txt")
        if len(poses) != len(numbers):
            raise DataError(
                f"Replica scene {path}: traj.txt has {len(poses)} poses but results/ has {len(numbers)} frames; "
                "traj.txt needs one line (16 numbers) per frame"
            )
        sources = [FrameSource(colour[k], depth[k], poses[k], f"{path / 'traj.txt'} line {lines[k]}") for k in numbers]
        cam = _read_cam_params(path)
        if mesh is None:
            mesh = next((p for p in (path.parent / f"{path.name}_mesh.ply", path / "mesh.ply") if p.is_file()), None)
        super().__init__(
            name,
            sources,
            options,
            default_intrinsics=lambda: cam[0] if cam else REPLICA_INTRINSICS,
            default_depth_scale=cam[1] if cam else REPLICA_DEPTH_SCALE,
            mesh_path=mesh,
        )


def _read_traj(path: Path) -> tuple[list[np.ndarray], list[int]]:
    """traj.txt -> (poses [4, 4] each, 1-based line number of each pose)."""
    if not path.is_file():
        raise DataError(f"Replica trajectory {path} does not exist (one row-major 4x4 camera-to-world per line)")
    poses, lines = [], []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            values = [float(x) for x in line.split()]
        except ValueError:
            raise DataError(f"{path} line {lineno} is not a list of numbers: {line[:60]!r}") from None
        if len(values) != 16:
            raise DataError(f"{path} line {lineno} has {len(values)} numbers; a pose line needs 16 (row-major 4x4)")
        poses.append(np.array(values, dtype=np.float64).reshape(4, 4))
        lines.append(lineno)
    return poses, lines


def _read_cam_params(path: Path) -> tuple[Intrinsics, float] | None:
    """(intrinsics, depth scale) from cam_params.json in the scene folder or its parent, if there is one."""
    for file in (path / "cam_params.json", path.parent / "cam_params.json"):
        if file.is_file():
            break
    else:
        return None
    try:
        cam = json.loads(file.read_text())["camera"]
        intr = Intrinsics(
            float(cam["fx"]), float(cam["fy"]), float(cam["cx"]), float(cam["cy"]), int(cam["w"]), int(cam["h"])
        )
        return intr, float(cam.get("scale", REPLICA_DEPTH_SCALE))
    except (ValueError, KeyError, TypeError) as err:
        raise DataError(
            f"cannot read {file} ({type(err).__name__}: {err}); expected "
            '{"camera": {"w": 1200, "h": 680, "fx": 600.0, "fy": 600.0, "cx": 599.5, "cy": 339.5, "scale": 6553.5}}'
        ) from None
