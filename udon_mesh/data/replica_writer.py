"""Write any :class:`RGBDDataset` in the Replica layout of NICE-SLAM / Co-SLAM, so external tools can read it.

Layout under ``out_dir``::

    results/frame000000.jpg   colour, JPEG quality 95
    results/depth000000.png   depth as uint16 = round(depth_m * 6553.5) (0 = no measurement; max 10 m)
    traj.txt                  one camera-to-world matrix per line, 16 numbers, row-major, OpenCV camera axes
    cam_params.json           {"fx", "fy", "cx", "cy", "width", "height", "depth_scale"} and, for tools that read
                              Replica's own file, the same under "camera" as {"w", "h", "fx", "fy", "cx", "cy",
                              "scale"}
    mesh.ply                  the ground-truth mesh, when the dataset has one
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
from PIL import Image

from udon_mesh.data.frame import RGBDDataset
from udon_mesh.errors import DataError

DEPTH_SCALE = 6553.5  # Replica / NICE-SLAM png_depth_scale: uint16 units per metre
JPEG_QUALITY = 95


def write_replica_layout(
    dataset: RGBDDataset, out_dir: str | Path, progress: Callable[[int, int], None] | None = None
) -> Path:
    """Write every frame, the poses, the intrinsics and the GT mesh (if any) of ``dataset``; returns ``out_dir``.
    ``progress(done, total)`` is called after each frame.

    Depths beyond what uint16 holds (65535 / 6553.5 = 10 m) are written as 0, i.e. as missing.
    """
    out = Path(out_dir)
    results = out / "results"
    try:
        results.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise DataError(f"cannot create {results} ({err}); choose a writable output folder") from err
    rows = []
    for i in range(len(dataset)):
        frame = dataset[i]
        rgb = np.round(np.clip(frame.rgb, 0.0, 1.0) * 255.0).astype(np.uint8)  # [H, W, 3]
        Image.fromarray(rgb).save(results / f"frame{i:06d}.jpg", quality=JPEG_QUALITY)
        units = np.round(frame.depth.astype(np.float64) * DEPTH_SCALE)  # [H, W]
        units[~np.isfinite(units) | (units > np.iinfo(np.uint16).max) | (units < 0)] = 0
        Image.fromarray(units.astype(np.uint16)).save(results / f"depth{i:06d}.png")
        rows.append(" ".join(repr(float(v)) for v in np.asarray(frame.c2w, dtype=np.float64).reshape(16)))
        if progress is not None:
            progress(i + 1, len(dataset))
    (out / "traj.txt").write_text("\n".join(rows) + "\n")
    k = dataset.intrinsics
    params = {
        "fx": k.fx,
        "fy": k.fy,
        "cx": k.cx,
        "cy": k.cy,
        "width": k.width,
        "height": k.height,
        "depth_scale": DEPTH_SCALE,
        "camera": {"w": k.width, "h": k.height, "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "scale": DEPTH_SCALE},
    }
    (out / "cam_params.json").write_text(json.dumps(params, indent=2) + "\n")
    mesh = dataset.gt_mesh()
    if mesh is not None:
        mesh.export(out / "mesh.ply")
    return out
