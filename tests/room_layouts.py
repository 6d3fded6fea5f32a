"""A small box room rendered in closed form, written in every dataset layout (tests of udon_mesh/data)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
from PIL import Image
from scipy.spatial.transform import Rotation

from udon_mesh.data.frame import Intrinsics
from udon_mesh.data.replica import ReplicaDataset
from udon_mesh.data.scannet import ScanNetDataset
from udon_mesh.data.sevenscenes import SevenScenesDataset
from udon_mesh.data.tum import TUMDataset

REPO = Path(__file__).resolve().parents[1]
REAL_7SCENES = REPO.parent / "shared" / "data" / "7scenes_redkitchen"
HAVE_SYNTHETIC = importlib.util.find_spec("udon_mesh.data.synthetic") is not None
HAVE_REPLICA_WRITER = importlib.util.find_spec("udon_mesh.data.replica_writer") is not None

# ---------------------------------------------------------------------------------------------------------------
# A tiny analytic scene: the inside of a box room (z up), seen by pinhole cameras with OpenCV axes.

ROOM_LO = np.array([-2.0, -1.5, 0.0])
ROOM_HI = np.array([2.0, 1.5, 2.5])
W, H = 40, 30
INTR = Intrinsics(fx=30.0, fy=30.0, cx=19.5, cy=14.5, width=W, height=H)
N_FRAMES = 6
WALL_COLOURS = np.array(
    [[0.8, 0.2, 0.2], [0.2, 0.8, 0.2], [0.2, 0.2, 0.8], [0.8, 0.8, 0.2], [0.2, 0.8, 0.8], [0.6, 0.6, 0.6]]
)


def look_at(eye, target) -> np.ndarray:
    """[4, 4] camera-to-world, OpenCV axes (x right, y down, z forward), world z up."""
    f = np.asarray(target, float) - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([r, np.cross(f, r), f], axis=1)
    c2w[:3, 3] = eye
    return c2w


def room_poses(n: int = N_FRAMES) -> np.ndarray:
    """[n, 4, 4] cameras on a circle in the room, looking outwards at the walls."""
    out = []
    for k in range(n):
        a = 2 * np.pi * k / n
        eye = np.array([0.5 * np.cos(a), 0.4 * np.sin(a), 1.2 + 0.1 * np.sin(3 * a)])
        out.append(look_at(eye, eye + [np.cos(a + 0.4), np.sin(a + 0.4), -0.25]))
    return np.stack(out)


def render_room(c2w: np.ndarray, intr: Intrinsics = INTR) -> tuple[np.ndarray, np.ndarray]:
    """(rgb [H, W, 3] in [0, 1], depth [H, W] metres) of the box room."""
    v, u = np.mgrid[0 : intr.height, 0 : intr.width].astype(float)
    d_cam = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], -1)  # [H, W, 3]
    d = d_cam @ c2w[:3, :3].T  # [H, W, 3] world directions, z-depth 1
    o = c2w[:3, 3]
    with np.errstate(divide="ignore"):
        t = np.where(d > 0, (ROOM_HI - o) / d, (ROOM_LO - o) / d)  # [H, W, 3] hit distance per axis
    t[~np.isfinite(t)] = np.inf
    axis = t.argmin(-1)  # [H, W]
    depth = t.min(-1)
    side = np.take_along_axis(d, axis[..., None], -1)[..., 0] > 0
    rgb = WALL_COLOURS[2 * axis + side]  # [H, W, 3]
    rgb = rgb * (0.8 + 0.2 * ((u // 4 + v // 4) % 2))[..., None]  # checker texture
    return rgb.astype(np.float32), depth.astype(np.float32)


def wall_distance(points: np.ndarray) -> np.ndarray:
    """[N, 3] -> [N] distance to the nearest wall plane of the room (0 on the walls)."""
    return np.minimum(np.abs(points - ROOM_LO), np.abs(points - ROOM_HI)).min(axis=1)


def save_rgb(path: Path, rgb: np.ndarray, size: tuple[int, int] | None = None) -> None:
    im = Image.fromarray((np.clip(rgb, 0, 1) * 255).round().astype(np.uint8))
    (im.resize(size, Image.Resampling.BILINEAR) if size else im).save(path, quality=95)


def save_depth(path: Path, depth: np.ndarray, scale: float) -> None:
    Image.fromarray(np.round(depth * scale).astype(np.uint16)).save(path)


def pose_text(c2w: np.ndarray) -> str:
    return "\n".join(" ".join(f"{x:.9f}" for x in row) for row in c2w) + "\n"


# --- writers of each layout: frames are (rgb [H, W, 3], depth [H, W] metres, c2w [4, 4]) ------------------------


def room_frames(n: int = N_FRAMES) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    return [(*render_room(c2w), c2w) for c2w in room_poses(n)]


def write_replica(root: Path, frames, intr: Intrinsics = INTR) -> Path:
    (root / "results").mkdir(parents=True)
    lines = []
    for k, (rgb, depth, c2w) in enumerate(frames):
        save_rgb(root / "results" / f"frame{k:06d}.jpg", rgb)
        save_depth(root / "results" / f"depth{k:06d}.png", depth, 6553.5)
        lines.append(" ".join(f"{x:.9f}" for x in c2w.ravel()))
    (root / "traj.txt").write_text("\n".join(lines) + "\n")
    cam = {
        "w": intr.width,
        "h": intr.height,
        "fx": intr.fx,
        "fy": intr.fy,
        "cx": intr.cx,
        "cy": intr.cy,
        "scale": 6553.5,
    }
    (root / "cam_params.json").write_text(json.dumps({"camera": cam}))
    return root


def write_scannet(root: Path, frames, intr: Intrinsics = INTR, depth_ext: str = "png") -> Path:
    for sub in ("color", "depth", "pose", "intrinsic"):
        (root / sub).mkdir(parents=True)
    for k, (rgb, depth, c2w) in enumerate(frames):
        size = (2 * intr.width, 2 * intr.height)  # SensReader colour is larger than depth
        save_rgb(root / "color" / f"{k}.jpg", rgb, size=size)
        save_depth(root / "depth" / f"{k}.{depth_ext}", depth, 1000.0)
        (root / "pose" / f"{k}.txt").write_text(pose_text(c2w))
    k4 = np.eye(4)
    k4[:3, :3] = intr.matrix()
    (root / "intrinsic" / "intrinsic_depth.txt").write_text(pose_text(k4))
    return root


def write_tum(root: Path, frames, intr: Intrinsics = INTR) -> Path:
    """TUM layout (intrinsics are not stored: TUM has no intrinsics file)."""
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb_lines, depth_lines, gt_lines = ["# color images"], ["# depth maps"], ["# timestamp tx ty tz qx qy qz qw"]
    for k, (rgb, depth, c2w) in enumerate(frames):
        t = 1305031100.0 + k / 30.0
        save_rgb(root / "rgb" / f"{t:.6f}.png", rgb)
        save_depth(root / "depth" / f"{t + 0.012:.6f}.png", depth, 5000.0)
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + 0.012:.6f} depth/{t + 0.012:.6f}.png")
        q = Rotation.from_matrix(c2w[:3, :3]).as_quat()  # x y z w
        gt_lines.append(f"{t - 0.004:.4f} " + " ".join(f"{x:.9f}" for x in (*c2w[:3, 3], *q)))
    t_late = 1305031100.0 + len(frames) / 30.0 + 1.0  # a colour frame without depth or pose nearby
    save_rgb(root / "rgb" / f"{t_late:.6f}.png", frames[0][0])
    rgb_lines.append(f"{t_late:.6f} rgb/{t_late:.6f}.png")
    for name, lines in (("rgb.txt", rgb_lines), ("depth.txt", depth_lines), ("groundtruth.txt", gt_lines)):
        (root / name).write_text("\n".join(lines) + "\n")
    return root


def write_7scenes(root: Path, frames, intr: Intrinsics = INTR) -> Path:
    root.mkdir(parents=True)
    for k, (rgb, depth, c2w) in enumerate(frames):
        save_rgb(root / f"frame-{k:06d}.color.png", rgb)
        raw = np.round(depth * 1000.0).astype(np.uint16)
        raw[0, :5] = 65535  # Kinect "no depth"
        Image.fromarray(raw).save(root / f"frame-{k:06d}.depth.png")
        (root / f"frame-{k:06d}.pose.txt").write_text(pose_text(c2w))
    (root / "camera-intrinsics.txt").write_text(pose_text(intr.matrix()))
    return root


WRITERS = {"replica": write_replica, "scannet": write_scannet, "tum": write_tum, "7scenes": write_7scenes}
CLASSES = {"replica": ReplicaDataset, "scannet": ScanNetDataset, "tum": TUMDataset, "7scenes": SevenScenesDataset}
RGB_TOLERANCE = {"replica": 0.06, "scannet": 0.08, "tum": 0.01, "7scenes": 0.01}  # mean abs error (jpg, resize)


def make(tmp_path: Path, kind: str) -> Path:
    return WRITERS[kind](tmp_path / kind, room_frames())


# ---------------------------------------------------------------------------------------------------------------
# Every layout loads to the same frames.


def write_config(tmp_path: Path, text: str) -> Path:
    cfg = tmp_path / "conf" / "agents.toml"
    cfg.parent.mkdir(parents=True, exist_ok=True)
    cfg.write_text(text)
    return cfg
