"""Named datasets (``[datasets.NAME]`` tables of agents.toml), layout detection, and :func:`open_dataset`.

``--dataset X`` resolves in this order: a ``[datasets.X]`` table of the config file; the built-in
``synthetic-room``; a folder path (its kind detected from the layout, or given with ``--kind``).
Relative ``path`` / ``mesh`` values in agents.toml are relative to the folder of that agents.toml.
"""

from __future__ import annotations

import inspect
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from udon_common.conf import parse_dataclass
from udon_mesh.data.frame import RGBDDataset, SceneBounds
from udon_mesh.data.images import ImageOptions, IntrinsicsConfig
from udon_mesh.data.replica import ReplicaDataset
from udon_mesh.data.rosbag import BAG_SUFFIXES, RosbagConfig, RosbagDataset, is_bag
from udon_mesh.data.scannet import ScanNetDataset
from udon_mesh.data.sevenscenes import SevenScenesDataset
from udon_mesh.data.tum import TUMDataset
from udon_mesh.errors import ConfigError, DataError

SYNTHETIC = "synthetic-room"
FILE_KINDS = {
    "replica": ReplicaDataset,
    "scannet": ScanNetDataset,
    "tum": TUMDataset,
    "7scenes": SevenScenesDataset,
    "rosbag": RosbagDataset,
}
KINDS = (*FILE_KINDS, SYNTHETIC)
_SYNTHETIC_KEYS = ("seed", "size", "n_frames", "width", "height", "depth_noise")  # SyntheticRoom options
_MESH_KINDS = ("replica", "scannet")  # formats that come with a ground-truth mesh
_FILE_ONLY_KEYS = ("path", "depth_scale", "intrinsics", "crop_edge", "bounds", "mesh", "time_tolerance", "bag")
_TIMED_KINDS = ("tum", "rosbag")  # formats that pair colour, depth and poses by timestamp


@dataclass(frozen=True)
class DatasetEntry:
    """One ``[datasets.NAME]`` table of agents.toml."""

    kind: str  # "replica" | "scannet" | "tum" | "7scenes" | "rosbag" | "synthetic-room"
    path: str | None = None  # scene folder or bag; relative to the folder of agents.toml (file kinds only, required)
    depth_scale: float | None = None  # raw depth units per metre; None: the format's (6553.5, 1000, 5000, 1000)
    intrinsics: IntrinsicsConfig | None = None  # of the full-size depth image; None: from the data or defaults
    crop_edge: int = 0  # pixels removed from every border before downscaling (Co-SLAM ScanNet: 10)
    downscale: float = 1.0  # images and intrinsics shrink by this factor (e.g. 4 for CPU runs)
    bounds: tuple[tuple[float, ...], ...] | None = None  # [[x_lo, y_lo, z_lo], [x_hi, y_hi, z_hi]] metres
    bounds_margin: float = 0.1  # metres added around the depth back-projection when `bounds` is not given
    mesh: str | None = None  # ground-truth mesh file (relative to agents.toml); None: the format's usual place
    time_tolerance: float | None = None  # tum, rosbag: max seconds between paired colour, depth, pose (0.08)
    bag: RosbagConfig | None = None  # rosbag only: topics and tf frames; None: those of TUM RGB-D's bags
    seed: int | None = None  # synthetic-room only: scene seed (default 0)
    size: tuple[float, float, float] | None = None  # synthetic-room only: room size x, y, z metres
    n_frames: int | None = None  # synthetic-room only: trajectory length
    width: int | None = None  # synthetic-room only: image width in pixels
    height: int | None = None  # synthetic-room only: image height in pixels
    depth_noise: float | None = None  # synthetic-room only: depth noise std in metres at 1 m (default 0: exact)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"unknown kind {self.kind!r}; use one of: {', '.join(KINDS)}")
        if self.kind == SYNTHETIC:
            given = [k for k in _FILE_ONLY_KEYS if getattr(self, k) not in (None, 0)]
            if given:
                raise ValueError(f"`{given[0]}` does not apply to kind = {SYNTHETIC!r} (it renders its own frames)")
        else:
            if self.path is None:
                raise ValueError(f"kind = {self.kind!r} needs `path` = the scene folder (relative to agents.toml)")
            given = [k for k in _SYNTHETIC_KEYS if getattr(self, k) is not None]
            if given:
                raise ValueError(f"`{given[0]}` applies only to kind = {SYNTHETIC!r}")
            if self.time_tolerance is not None and self.kind not in _TIMED_KINDS:
                raise ValueError(f"`time_tolerance` applies only to kinds {', '.join(_TIMED_KINDS)}")
            if self.bag is not None and self.kind != "rosbag":
                raise ValueError("`bag` (topics and frames) applies only to kind = 'rosbag'")
            if self.mesh is not None and self.kind not in _MESH_KINDS:
                raise ValueError(f"`mesh` applies only to kinds {', '.join(_MESH_KINDS)} (the others have no mesh)")
        if self.downscale < 1.0:
            raise ValueError(f"`downscale` must be >= 1 (e.g. 4 for CPU runs), got {self.downscale}")
        if self.crop_edge < 0:
            raise ValueError(f"`crop_edge` must be >= 0, got {self.crop_edge}")
        if self.bounds is not None:
            self.scene_bounds()  # validates the shape

    def scene_bounds(self) -> SceneBounds | None:
        """`bounds` as :class:`SceneBounds` (None when not given)."""
        if self.bounds is None:
            return None
        b = self.bounds
        if len(b) != 2 or any(len(row) != 3 for row in b):
            raise ValueError(
                f"`bounds` must be [[x_lo, y_lo, z_lo], [x_hi, y_hi, z_hi]] in metres, got {[list(r) for r in b]} "
                "(Co-SLAM configs write [[x_lo, x_hi], [y_lo, y_hi], [z_lo, z_hi]]: transpose those)"
            )
        return SceneBounds(tuple(b[0]), tuple(b[1]))


def load_dataset_entries(toml_dict: dict[str, Any], file: Path) -> dict[str, DatasetEntry]:
    """The ``[datasets.*]`` tables of a parsed agents.toml document (the whole document) -> {name: entry}."""
    tables = toml_dict.get("datasets", {})
    if not isinstance(tables, dict):
        raise ConfigError(f"{file}: 'datasets' must be a table of [datasets.NAME] tables")
    return {name: parse_dataclass(DatasetEntry, t, where=f"datasets.{name}", file=file) for name, t in tables.items()}


def read_dataset_entries(config_path: Path) -> dict[str, DatasetEntry]:
    """:func:`load_dataset_entries` of an agents.toml file."""
    try:
        doc = tomllib.loads(Path(config_path).read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file {config_path} does not exist; pass --config PATH to an agents.toml") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"cannot read config file {config_path} ({err})") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{config_path} is not valid TOML ({err})") from None
    return load_dataset_entries(doc, Path(config_path))


def detect_kind(path: Path) -> str:
    """Which layout ``path`` holds: "replica", "scannet", "tum", "7scenes" (folders) or "rosbag" (a .bag, .db3
    or .mcap file, or a ROS 2 bag folder)."""
    path = Path(path)
    if is_bag(path):
        return "rosbag"
    if path.is_file():
        raise DataError(
            f"cannot tell what {path} holds: a dataset file must be a bag ({', '.join(BAG_SUFFIXES)}); "
            "other formats are folders"
        )
    if not path.is_dir():
        raise DataError(f"dataset folder {path} does not exist")
    if (path / "results").is_dir() and (path / "traj.txt").is_file():
        return "replica"
    if all((path / sub).is_dir() for sub in ("color", "depth", "pose")) or (path / "frames" / "color").is_dir():
        return "scannet"
    if (path / "rgb.txt").is_file() and (path / "depth.txt").is_file():
        return "tum"
    if next(path.glob("frame-*.pose.txt"), None) is not None:
        return "7scenes"
    raise DataError(
        f"cannot tell the layout of {path}: expected results/ + traj.txt (Replica), color/ depth/ pose/ "
        "(ScanNet), rgb.txt + depth.txt (TUM RGB-D), frame-NNNNNN.pose.txt files (7-Scenes) or metadata.yaml "
        "(a ROS 2 bag); "
        f"pass --kind ({', '.join(FILE_KINDS)}) or fix the folder"
    )


def open_entry(
    name: str,
    entry: DatasetEntry,
    *,
    base_dir: Path,
    config_file: Path | None = None,
    downscale: float | None = None,
    synthetic_kwargs: dict | None = None,
) -> RGBDDataset:
    """Open the dataset an entry describes; relative paths resolve against ``base_dir``."""
    if entry.kind == SYNTHETIC:
        room = _open_synthetic(entry, downscale, synthetic_kwargs)
        room.name = name  # a named variant ("synthetic-big") keeps its own name
        return room
    where = f"{config_file}: 'datasets.{name}" if config_file else "dataset"
    path = _resolve(entry.path, base_dir)
    if not (path.exists() if entry.kind == "rosbag" else path.is_dir()):
        raise DataError(
            f"{where}.path' = {entry.path!r} does not exist (resolved to {path.resolve()}); fix the path"
            f"{' (relative paths start at the folder of agents.toml)' if config_file else ''} or get the data"
        )
    mesh = _resolve(entry.mesh, base_dir) if entry.mesh is not None else None
    if mesh is not None and not mesh.is_file():
        raise DataError(f"{where}.mesh' = {entry.mesh!r} does not exist (resolved to {mesh.resolve()})")
    options = ImageOptions(
        intrinsics=entry.intrinsics,
        depth_scale=entry.depth_scale,
        crop_edge=entry.crop_edge,
        downscale=entry.downscale if downscale is None else downscale,
        bounds=entry.scene_bounds(),
        bounds_margin=entry.bounds_margin,
    )
    kwargs: dict[str, Any] = {"name": name, "options": options}
    if entry.kind in _MESH_KINDS:
        kwargs["mesh"] = mesh
    if entry.kind in _TIMED_KINDS:
        kwargs["time_tolerance"] = entry.time_tolerance
    if entry.kind == "rosbag":
        kwargs["topics"] = entry.bag or RosbagConfig()
    return FILE_KINDS[entry.kind](path, **kwargs)


def open_dataset(
    name_or_path: str,
    *,
    config_path: Path | None = None,
    kind: str | None = None,
    downscale: float | None = None,
    synthetic_kwargs: dict | None = None,
) -> RGBDDataset:
    """A dataset by name (``[datasets.NAME]`` of ``config_path``, or the built-in "synthetic-room") or by path.

    ``kind`` names the layout of a path (default: detected); ``downscale`` overrides the entry's;
    ``synthetic_kwargs`` (SyntheticRoom options, e.g. ``cache_dir``) override a synthetic entry's options.
    """
    if kind is not None and kind not in KINDS:
        raise ConfigError(f"unknown dataset kind {kind!r}; use one of: {', '.join(KINDS)}")
    if downscale is not None and downscale < 1.0:
        raise ConfigError(f"downscale must be >= 1 (e.g. 4 for CPU runs), got {downscale}")
    entries = read_dataset_entries(config_path) if config_path is not None else {}
    if name_or_path in entries:
        entry = entries[name_or_path]
        if kind is not None and kind != entry.kind:
            raise ConfigError(
                f"{config_path}: dataset '{name_or_path}' has kind = {entry.kind!r}, but --kind {kind} was given; "
                "drop --kind or change `kind` in agents.toml"
            )
        return open_entry(
            name_or_path,
            entry,
            base_dir=Path(config_path).parent,
            config_file=Path(config_path),
            downscale=downscale,
            synthetic_kwargs=synthetic_kwargs,
        )
    if name_or_path == SYNTHETIC or kind == SYNTHETIC:
        if name_or_path != SYNTHETIC:
            raise ConfigError(f"kind {SYNTHETIC!r} renders its own frames and takes no path; drop --kind")
        return _open_synthetic(DatasetEntry(kind=SYNTHETIC), downscale, synthetic_kwargs)
    path = Path(name_or_path).expanduser()
    if not (path.is_dir() or is_bag(path) or (kind == "rosbag" and path.is_file())):
        known = ", ".join(sorted({*entries, SYNTHETIC}))
        where = f"in {config_path}" if config_path is not None else "(no agents.toml was given: --config)"
        raise DataError(
            f"dataset {name_or_path!r} is neither a dataset name {where} nor an existing folder; known names: "
            f"{known}. Add a [datasets.{path.name or name_or_path}] table with `kind` and `path` to agents.toml, "
            f"or pass the folder of the scene or a bag ({', '.join(BAG_SUFFIXES)})"
        )
    entry = DatasetEntry(kind=kind or detect_kind(path), path=str(path))
    name = path.resolve().stem if path.is_file() else path.resolve().name
    return open_entry(name, entry, base_dir=Path.cwd(), downscale=downscale)


def _open_synthetic(entry: DatasetEntry, downscale: float | None, overrides: dict | None) -> RGBDDataset:
    from udon_mesh.data.synthetic import SyntheticRoom  # lazy: written alongside this module

    options = {k: getattr(entry, k) for k in _SYNTHETIC_KEYS if getattr(entry, k) is not None}
    options.update(overrides or {})
    factor = entry.downscale if downscale is None else downscale
    if factor != 1.0:  # render smaller images instead of resizing rendered ones
        defaults = {k: p.default for k, p in inspect.signature(SyntheticRoom).parameters.items()}
        for key in ("width", "height"):
            options[key] = max(1, int(round(options.get(key, defaults[key]) / factor)))
    return SyntheticRoom(**options)


def _resolve(value: str, base_dir: Path) -> Path:
    """A path from agents.toml: ``~`` expanded, relative ones taken from ``base_dir``."""
    path = Path(value).expanduser()
    return path if path.is_absolute() else base_dir / path
