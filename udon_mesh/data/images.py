"""Reading posed RGB-D image folders: validated image readers, crop and downscale, and the dataset class that
every file format (Replica, ScanNet, TUM RGB-D, 7-Scenes) builds on.

A format module only lists its files, parses its poses and intrinsics into :class:`FrameSource` records and
hands them to :class:`PosedImageDataset`, which reads, checks and converts one frame at a time.

Order of the image operations (the same for every format): read depth (raw units) -> check its size against
the intrinsics -> read colour, resize it to the depth resolution where the format allows it -> depth to metres
(invalid raw values -> 0) -> crop ``crop_edge`` pixels from every border -> downscale by ``downscale``.
``crop_edge`` is in pixels of the original depth image.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from udon_common.lazy import lazy
from udon_mesh.data.bounds import bounds_from_depth, sample_indices
from udon_mesh.data.frame import Frame, Intrinsics, RGBDDataset, SceneBounds, rigid
from udon_mesh.errors import ConfigError, DataError

trimesh = lazy("trimesh")  # only for a ground-truth mesh
MIN_MEDIAN_DEPTH = 0.05  # metres; a smaller median depth means the depth scale is wrong
MAX_MEDIAN_DEPTH = 50.0  # metres; a larger median depth means the depth scale is wrong
N_SCALE_CHECK_FRAMES = 3  # frames read when a dataset opens to check the depth scale (first, middle, last)
N_BOUNDS_FRAMES = 16  # frames back-projected to compute scene bounds when the config gives none
BOUNDS_PIXEL_STRIDE = 4  # every 4th pixel in each direction of those frames
DEPTH_EDGE_RATIO = 0.05  # downscaling: a box whose mean depth is > 5 % off its nearest pixel crosses an edge


class DataWarning(UserWarning):
    """Some input was skipped or looks odd, but the dataset is still usable (e.g. frames with -inf poses)."""


def config_hint(name: str, key: str) -> str:
    """The fix for a wrong dataset value, e.g. "set `depth_scale` in [datasets.room0] of agents.toml"."""
    return f"set `{key}` in [datasets.{name}] of agents.toml"


@dataclass(frozen=True)
class IntrinsicsConfig:
    """Pinhole intrinsics from agents.toml (``intrinsics = { fx = ..., fy = ..., cx = ..., cy = ... }``).

    Values are for the full-resolution depth image, before ``crop_edge`` and ``downscale``.
    """

    fx: float  # focal length in pixels along x
    fy: float  # focal length in pixels along y
    cx: float  # principal point x in pixels (pixel centres at integers: 0 is the centre of the first column)
    cy: float  # principal point y in pixels
    width: int | None = None  # depth image width in pixels; None: read from the first depth image
    height: int | None = None  # depth image height in pixels; None: read from the first depth image

    def __post_init__(self) -> None:
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={self.fx} fy={self.fy}")
        if (self.width is None) != (self.height is None):
            raise ValueError("give both `width` and `height` of the intrinsics, or neither")
        if self.width is not None and (self.width <= 0 or self.height <= 0):
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")

    def resolve(self, width: int, height: int) -> Intrinsics:
        """:class:`Intrinsics` with this config's size, or ``width`` x ``height`` where the config has none."""
        if self.width is not None and self.height is not None:
            width, height = self.width, self.height
        return Intrinsics(self.fx, self.fy, self.cx, self.cy, width, height)


@dataclass(frozen=True)
class ImageOptions:
    """What a user may set for any file format (from a [datasets.NAME] table); None: the format's default."""

    intrinsics: IntrinsicsConfig | None = None  # of the full-size depth image
    depth_scale: float | None = None  # raw depth units per metre
    crop_edge: int = 0  # pixels cut from every border, before downscaling
    downscale: float = 1.0  # images and intrinsics shrink by this factor
    bounds: SceneBounds | None = None  # None: from the depth back-projection plus bounds_margin
    bounds_margin: float = 0.1  # metres


@dataclass(frozen=True)
class FrameSource:
    """Where one frame lives on disk, and its pose."""

    rgb: Path | Any  # colour image file (or a format's own reference, e.g. a message in a bag)
    depth: Path | Any  # depth image (raw units; divided by the dataset's depth scale)
    c2w: np.ndarray  # [4, 4] float64 camera-to-world, OpenCV axes, metres
    pose_source: str  # where the pose was read, for messages ("traj.txt line 12", "pose/12.txt")


# ---------------------------------------------------------------------------------------------------------------
# Image readers: every failure is a DataError that names the file.


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file, from its header only."""
    try:
        with Image.open(path) as im:
            return im.size
    except FileNotFoundError:
        raise DataError(f"image {path} does not exist") from None
    except (OSError, ValueError) as err:
        raise DataError(f"cannot read image {path} ({err}); re-export the file or remove the frame") from None


def _decode(path: Path, what: str) -> Image.Image:
    """Open and fully decode an image (so a truncated file fails here), naming the file in any error."""
    try:
        im = Image.open(path)
        im.load()
        return im
    except FileNotFoundError:
        raise DataError(f"{what} {path} does not exist") from None
    except (OSError, ValueError, Image.DecompressionBombError) as err:
        raise DataError(
            f"cannot read {what} {path} ({err}); the file is truncated or not an image: re-export it or remove "
            "the frame"
        ) from None


def read_rgb(path: Path) -> np.ndarray:
    """Colour image -> [H, W, 3] float32 in [0, 1]."""
    im = _decode(path, "colour image")
    if im.mode not in ("RGB", "RGBA", "L", "P", "CMYK", "YCbCr"):
        raise DataError(f"colour image {path} has pixel mode {im.mode}; expected 8-bit RGB")
    return np.asarray(im.convert("RGB"), dtype=np.float32) / 255.0  # [H, W, 3]


def read_depth_raw(path: Path) -> np.ndarray:
    """16-bit (or float) depth image -> [H, W] float32 in the file's raw units."""
    im = _decode(path, "depth image")
    if im.mode not in ("I;16", "I;16B", "I;16L", "I", "F"):
        raise DataError(
            f"depth image {path} has pixel mode {im.mode}; depth must be a 16-bit PNG/PGM (or 32-bit integer or "
            "float) image, not 8-bit or colour"
        )
    return np.asarray(im).astype(np.float32)  # [H, W]


def depth_to_metres(raw: np.ndarray, scale: float, invalid: Sequence[float] = ()) -> np.ndarray:
    """[H, W] raw depth -> [H, W] float32 metres; ``invalid`` raw values, non-finite and negative values -> 0."""
    bad = ~np.isfinite(raw) | (raw < 0)
    for value in invalid:
        bad |= raw == value
    depth = raw / np.float32(scale)
    depth[bad] = 0.0
    return depth.astype(np.float32, copy=False)


# ---------------------------------------------------------------------------------------------------------------
# Geometry of images: crop and resize keep pixels and intrinsics consistent.


def crop_intrinsics(intr: Intrinsics, edge: int) -> Intrinsics:
    """Intrinsics after removing ``edge`` pixels from every border."""
    return Intrinsics(intr.fx, intr.fy, intr.cx - edge, intr.cy - edge, intr.width - 2 * edge, intr.height - 2 * edge)


def resize_rgb(rgb: np.ndarray, width: int, height: int) -> np.ndarray:
    """[H, W, 3] float -> [height, width, 3]; area averaging when shrinking, bilinear when enlarging."""
    h, w = rgb.shape[:2]
    if (w, h) == (width, height):
        return rgb
    method = Image.Resampling.BOX if width <= w and height <= h else Image.Resampling.BILINEAR
    channels = [np.asarray(Image.fromarray(rgb[..., c]).resize((width, height), method)) for c in range(3)]
    return np.clip(np.stack(channels, axis=-1), 0.0, 1.0).astype(np.float32)  # [height, width, 3]


def resize_depth(depth: np.ndarray, width: int, height: int) -> np.ndarray:
    """[H, W] metres (0 = missing) -> [height, width], without blending a surface with what lies behind it.

    On a smooth surface a new pixel is 1 / (box mean of 1 / depth) over the old pixels it covers: 1 / depth is
    affine in (u, v) on a plane, so this is the plane's depth at the new pixel's centre, consistent with
    :meth:`Intrinsics.scaled`. Where the box crosses a depth edge or a hole, the nearest old pixel is kept.
    """
    h, w = depth.shape
    if (w, h) == (width, height):
        return depth
    size = (width, height)
    valid = (depth > 0).astype(np.float32)  # [H, W]
    inv = np.where(depth > 0, 1.0 / np.maximum(depth, 1e-12), 0.0).astype(np.float32)  # [H, W]
    near = np.asarray(Image.fromarray(depth).resize(size, Image.Resampling.NEAREST), dtype=np.float32)
    cover = np.asarray(Image.fromarray(valid).resize(size, Image.Resampling.BOX))  # [height, width] valid share
    inv_mean = np.asarray(Image.fromarray(inv).resize(size, Image.Resampling.BOX)) / np.maximum(cover, 1e-6)
    smooth = 1.0 / np.maximum(inv_mean, 1e-12)  # [height, width]
    use = (cover > 0.999) & (np.abs(smooth - near) <= DEPTH_EDGE_RATIO * near)
    return np.where(use, smooth, near).astype(np.float32)


# ---------------------------------------------------------------------------------------------------------------
# Listing numbered files and reading small text matrices.


def require_folder(path: Path, what: str) -> Path:
    """``path`` when it is a folder, else a DataError naming it and ``what`` should be there."""
    if not path.is_dir():
        state = "is a file, not a folder" if path.exists() else "does not exist"
        raise DataError(f"{what} {path} {state}")
    return path


def numbered_files(folder: Path, pattern: re.Pattern) -> dict[int, Path]:
    """{frame number: path} of the files in ``folder`` whose name matches ``pattern`` (group 1 = the number)."""
    out = {}
    for p in folder.iterdir():
        m = pattern.match(p.name)
        if m:
            out[int(m.group(1))] = p
    return out


def common_frames(where: str, **files: dict[int, Path]) -> list[int]:
    """Sorted frame numbers, checking that every kind of file (``colour=..., depth=...``) has the same ones."""
    numbers = set.union(*(set(f) for f in files.values()))
    for kind, found in files.items():
        missing = sorted(numbers - set(found))
        if missing:
            counts = ", ".join(f"{len(f)} {k}" for k, f in files.items())
            raise DataError(
                f"{where}: mismatched counts ({counts}); frame {missing[0]} has no {kind} file"
                f"{f' (and {len(missing) - 1} more)' if len(missing) > 1 else ''}. Every frame needs all of: "
                f"{', '.join(files)}; re-export the sequence or delete the incomplete frames"
            )
    return sorted(numbers)


def read_matrix(path: Path, what: str) -> np.ndarray:
    """A whitespace-separated text matrix (pose, intrinsics) -> [rows, cols] float64."""
    try:
        rows = [[float(x) for x in line.split()] for line in path.read_text().splitlines() if line.strip()]
    except FileNotFoundError:
        raise DataError(f"{what} {path} does not exist") from None
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise DataError(f"cannot read {what} {path} ({err}); it must hold rows of numbers") from None
    if not rows or any(len(r) != len(rows[0]) for r in rows):
        raise DataError(f"{what} {path} is not a matrix (empty, or rows of different lengths)")
    return np.array(rows, dtype=np.float64)


def read_pose(path: Path) -> np.ndarray:
    """A text file with a 4x4 camera-to-world matrix -> [4, 4] (validity is checked by :func:`pose_problem`)."""
    m = read_matrix(path, "pose file")
    if m.size != 16:
        raise DataError(f"pose file {path} has {m.size} numbers; it must hold a 4x4 matrix (4 rows of 4)")
    return m.reshape(4, 4)


def intrinsics_from_matrix(k: np.ndarray, width: int, height: int, path: Path) -> Intrinsics:
    """3x3 or 4x4 K (as in ScanNet intrinsic_depth.txt, 7-Scenes camera-intrinsics.txt) -> :class:`Intrinsics`."""
    if k.shape not in ((3, 3), (4, 4)) or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise DataError(f"intrinsics file {path} must hold a 3x3 or 4x4 K with positive fx, fy; got shape {k.shape}")
    return Intrinsics(float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]), width, height)


# ---------------------------------------------------------------------------------------------------------------
# Poses.


def pose_problem(c2w: np.ndarray) -> str | None:
    """Why ``c2w`` [4, 4] is not a usable camera-to-world pose, or None when it is."""
    if c2w.shape != (4, 4):
        return f"it has shape {c2w.shape}, not 4x4"
    if not np.isfinite(c2w).all():
        return "it has non-finite values (NaN or inf)"
    if np.abs(c2w[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > 1e-6:
        return f"its last row is {c2w[3].tolist()}, not [0, 0, 0, 1]"
    rot = c2w[:3, :3]
    det = float(np.linalg.det(rot))
    if abs(det) < 1e-6:
        return "its rotation is singular"
    if det < 0 or np.abs(rot.T @ rot - np.eye(3)).max() > 1e-2:
        return f"its 3x3 part is not a rotation (det {det:.3g})"
    return None


def drop_invalid_poses(sources: Sequence[FrameSource], name: str) -> list[FrameSource]:
    """Keep the frames with usable poses; warn once with the count and the first bad pose, error if none remain."""
    if not sources:
        raise DataError(f"dataset '{name}' has no frames")
    kept, bad = [], []
    for src in sources:
        problem = pose_problem(src.c2w)
        if problem is None:
            kept.append(src)
        else:
            bad.append((src, problem))
    if bad and not kept:
        src, problem = bad[0]
        raise DataError(f"dataset '{name}': no frame has a usable pose (e.g. {src.pose_source}: {problem})")
    if bad:
        src, problem = bad[0]
        warnings.warn(
            f"dataset '{name}': skipped {len(bad)} of {len(sources)} frames with unusable poses "
            f"(first: {src.pose_source}: {problem})",
            DataWarning,
            stacklevel=2,
        )
    return kept


# ---------------------------------------------------------------------------------------------------------------


class PosedImageDataset(RGBDDataset):
    """Frames stored as colour + depth image files with known poses; read lazily, one frame per ``[i]``.

    ``default_intrinsics`` (of the full-size depth image; called only when ``options`` give none) and
    ``default_depth_scale`` are the format's. Every depth image must have the intrinsics' size. Colour images
    must have the same size, unless ``resize_rgb_to_depth`` (ScanNet: 1296x968 colour, 640x480 depth).
    A format whose images are not files (a bag) overrides ``_read_rgb``, ``_read_depth_raw`` and ``_image_size``.
    """

    def __init__(
        self,
        name: str,
        sources: Sequence[FrameSource],
        options: ImageOptions,
        *,
        default_intrinsics: Callable[[], Intrinsics],
        default_depth_scale: float,
        invalid_depth: Sequence[float] = (),
        resize_rgb_to_depth: bool = False,
        mesh_path: Path | None = None,
    ) -> None:
        self.name = name
        sources = drop_invalid_poses(sources, name)
        if options.intrinsics is not None:  # a size not given is that of the depth images
            intrinsics = options.intrinsics.resolve(*self._image_size(sources[0].depth))
        else:
            intrinsics = default_intrinsics()
        depth_scale = default_depth_scale if options.depth_scale is None else options.depth_scale
        crop, factor = options.crop_edge, options.downscale
        if not (np.isfinite(depth_scale) and depth_scale > 0):
            raise ConfigError(f"depth scale must be positive, got {depth_scale}; {config_hint(name, 'depth_scale')}")
        if crop < 0 or 2 * crop >= min(intrinsics.width, intrinsics.height):
            raise ConfigError(
                f"crop_edge {crop} does not fit a {intrinsics.width}x{intrinsics.height} image; "
                f"{config_hint(name, 'crop_edge')} (0 to keep the whole image)"
            )
        if not (np.isfinite(factor) and factor >= 1.0):
            raise ConfigError(f"downscale must be >= 1 (e.g. 4), got {factor}; {config_hint(name, 'downscale')}")
        self._sources = sources
        self._raw_intrinsics = intrinsics  # full-resolution depth image
        self._depth_scale = float(depth_scale)
        self._crop_edge = int(crop)
        self._downscale = float(factor)
        self._invalid_depth = tuple(invalid_depth)
        self._resize_rgb = resize_rgb_to_depth
        self._mesh_path = mesh_path
        self._bounds = options.bounds
        self._bounds_margin = options.bounds_margin
        self._intrinsics = crop_intrinsics(intrinsics, self._crop_edge)
        if self._downscale != 1.0:
            self._intrinsics = self._intrinsics.scaled(self._downscale)
        self._poses = rigid(np.stack([s.c2w for s in self._sources]))  # [n, 4, 4]
        self._check_depth_scale()

    # --- RGBDDataset ---------------------------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._sources)

    def __getitem__(self, i: int) -> Frame:
        i = self._index(i)
        src = self._sources[i]
        depth = self._read_depth_metres(src)  # [H0, W0] full resolution
        rgb = self._read_rgb(src.rgb)  # [h, w, 3]
        if rgb.shape[:2] != depth.shape:
            if not self._resize_rgb:
                raise DataError(
                    f"colour image {src.rgb} is {rgb.shape[1]}x{rgb.shape[0]} but depth image {src.depth} is "
                    f"{depth.shape[1]}x{depth.shape[0]}; this format needs colour and depth of the same size"
                )
            rgb = resize_rgb(rgb, depth.shape[1], depth.shape[0])
        rgb = self._crop_and_scale(rgb, resize_rgb)
        depth = self._crop_and_scale(depth, resize_depth)
        return Frame(index=i, rgb=rgb, depth=depth, c2w=self._poses[i].copy(), intrinsics=self._intrinsics)

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intrinsics

    def poses(self) -> np.ndarray:
        return self._poses.copy()

    @property
    def bounds(self) -> SceneBounds:
        if self._bounds is None:
            idx = sample_indices(len(self), N_BOUNDS_FRAMES)
            samples = ((self.depth(i), self._poses[i]) for i in idx)
            self._bounds = bounds_from_depth(
                samples,
                self._intrinsics,
                margin=self._bounds_margin,
                pixel_stride=BOUNDS_PIXEL_STRIDE,
                name=self.name,
            )
        return self._bounds

    def gt_mesh(self):  # -> trimesh.Trimesh | None
        try:
            return None if self._mesh_path is None else trimesh.load(self._mesh_path, force="mesh", process=False)
        except Exception as err:  # trimesh raises many types for a bad file
            raise DataError(
                f"cannot read ground-truth mesh {self._mesh_path} ({err}); {config_hint(self.name, 'mesh')}"
            ) from None

    # --- extras --------------------------------------------------------------------------------------------------

    def depth(self, i: int) -> np.ndarray:
        """[H, W] float32 metres of frame i (after crop and downscale), without reading the colour image."""
        src = self._sources[self._index(i)]
        return self._crop_and_scale(self._read_depth_metres(src), resize_depth)

    def source(self, i: int) -> FrameSource:
        """The files and pose of frame i."""
        return self._sources[self._index(i)]

    @property
    def depth_scale(self) -> float:
        """Raw depth units per metre."""
        return self._depth_scale

    # --- internals -----------------------------------------------------------------------------------------------

    def _index(self, i: int) -> int:
        n = len(self._sources)
        if not -n <= i < n:
            raise IndexError(f"frame {i} is out of range for dataset '{self.name}' with {n} frames")
        return i % n

    def _read_rgb(self, ref: Path) -> np.ndarray:
        """[H, W, 3] float32 in [0, 1] of the colour image ``ref`` (a file here)."""
        return read_rgb(ref)

    def _read_depth_raw(self, ref: Path) -> np.ndarray:
        """[H, W] float32 raw depth of the depth image ``ref`` (a file here)."""
        return read_depth_raw(ref)

    def _image_size(self, ref: Path) -> tuple[int, int]:
        """(width, height) of the depth image ``ref``."""
        return image_size(ref)

    def _read_depth_metres(self, src: FrameSource) -> np.ndarray:
        raw = self._read_depth_raw(src.depth)  # [H0, W0]
        want = (self._raw_intrinsics.height, self._raw_intrinsics.width)
        if raw.shape != want:
            raise DataError(
                f"depth image {src.depth} is {raw.shape[1]}x{raw.shape[0]} but the intrinsics are for "
                f"{want[1]}x{want[0]}; {config_hint(self.name, 'intrinsics')} "
                "(fx, fy, cx, cy, width, height of the depth camera)"
            )
        return depth_to_metres(raw, self._depth_scale, self._invalid_depth)

    def _crop_and_scale(self, img: np.ndarray, resize) -> np.ndarray:
        e = self._crop_edge
        if e:
            img = img[e:-e, e:-e]
        if self._downscale != 1.0:
            img = resize(img, self._intrinsics.width, self._intrinsics.height)
        return np.ascontiguousarray(img)

    def _check_depth_scale(self) -> None:
        """Read a few depth images and reject a depth scale that gives an implausible median depth."""
        idx = sample_indices(len(self), N_SCALE_CHECK_FRAMES)
        valid = [d[d > 0] for d in (self._read_depth_metres(self._sources[i]) for i in idx)]
        values = np.concatenate(valid)
        files = ", ".join(str(self._sources[i].depth) for i in idx)
        if values.size == 0:
            raise DataError(
                f"dataset '{self.name}': depth images {files} have no valid pixels; check that the depth folder "
                f"holds depth maps and {config_hint(self.name, 'depth_scale')}"
            )
        median = float(np.median(values))
        if not MIN_MEDIAN_DEPTH <= median <= MAX_MEDIAN_DEPTH:
            raw_median = median * self._depth_scale
            raise DataError(
                f"dataset '{self.name}': median depth is {_metres(median)} with depth_scale {self._depth_scale:g} "
                f"(raw median {raw_median:g} in {files}); plausible is {MIN_MEDIAN_DEPTH * 100:g} cm to "
                f"{MAX_MEDIAN_DEPTH:g} m. {config_hint(self.name, 'depth_scale')} to the raw units per metre "
                f"(millimetres: 1000, TUM: 5000, Replica: 6553.5); a scale near {raw_median / 2.0:.3g} "
                "would put the median at 2 m"
            )


def _metres(x: float) -> str:
    if x >= 1000:
        return f"{x / 1000:.3g} km"
    if x < 1:
        return f"{x * 100:.3g} cm"
    return f"{x:.3g} m"
