"""Named datasets (agents.toml [datasets.NAME]), layout detection, the built-in synthetic room, and udon data."""

from __future__ import annotations

import re
import tomllib
import warnings

import numpy as np
import pytest
from PIL import Image
from room_layouts import (
    CLASSES,
    HAVE_REPLICA_WRITER,
    HAVE_SYNTHETIC,
    INTR,
    N_FRAMES,
    REAL_7SCENES,
    REPO,
    RGB_TOLERANCE,
    WRITERS,
    make,
    write_config,
)
from scipy.spatial import cKDTree
from typer.testing import CliRunner

from udon_mesh.cli.data import app
from udon_mesh.data.bounds import backproject
from udon_mesh.data.frame import Intrinsics
from udon_mesh.data.images import DataWarning, ImageOptions, IntrinsicsConfig
from udon_mesh.data.registry import DatasetEntry, load_dataset_entries, open_dataset
from udon_mesh.data.replica import ReplicaDataset
from udon_mesh.data.sevenscenes import SevenScenesDataset
from udon_mesh.errors import ConfigError, DataError


def test_named_dataset_with_relative_path(tmp_path, monkeypatch):
    make(tmp_path / "conf" / "data", "replica")
    cfg = write_config(
        tmp_path,
        """
[datasets.room]
kind = "replica"
path = "data/replica"
downscale = 2
bounds = [[-3, -2, -0.5], [3, 2, 3]]
""",
    )
    monkeypatch.chdir(tmp_path)  # relative to agents.toml, not to the working directory
    ds = open_dataset("room", config_path=cfg)
    assert isinstance(ds, ReplicaDataset) and ds.name == "room" and len(ds) == N_FRAMES
    assert ds.intrinsics == INTR.scaled(2)
    assert ds.bounds.lo == (-3.0, -2.0, -0.5) and ds.bounds.hi == (3.0, 2.0, 3.0)
    assert open_dataset("room", config_path=cfg, downscale=1).intrinsics == INTR


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ('kind = "replica"\npath = "x"\ndepth_scal = 1000', r"unknown key 'datasets\.d\.depth_scal'"),
        ('kind = "replica"\npath = "x"\ncrop_edge = "10"', r"'datasets\.d\.crop_edge' must be an integer"),
        ('kind = "scannet"', r"'datasets\.d'.*needs `path`"),
        ('kind = "scanet"\npath = "x"', r"unknown kind 'scanet'"),
        ('kind = "replica"\npath = "x"\nbounds = [[0, 1], [0, 1], [0, 1]]', r"transpose"),
        ('kind = "synthetic-room"\npath = "x"', r"`path` does not apply to kind = 'synthetic-room'"),
        ('kind = "replica"\npath = "x"\nseed = 3', r"`seed` applies only to kind = 'synthetic-room'"),
        ('kind = "replica"\npath = "x"\nintrinsics = { fx = 600.0, fy = 600.0 }', r"datasets\.d\.intrinsics"),
        ('kind = "tum"\npath = "x"\nmesh = "m.ply"', r"`mesh` applies only to kinds replica, scannet"),
    ],
)
def test_bad_entries_name_key_and_file(tmp_path, body, message):
    cfg = write_config(tmp_path, f"[datasets.d]\n{body}\n")
    with pytest.raises(ConfigError, match=message) as err:
        open_dataset("d", config_path=cfg)
    assert str(cfg) in str(err.value)


def test_missing_path_names_key_file_and_resolved_folder(tmp_path):
    cfg = write_config(tmp_path, '[datasets.scene0000]\nkind = "scannet"\npath = "data/scannet/scene0000_00"\n')
    with pytest.raises(
        DataError,
        match=r"agents\.toml: 'datasets\.scene0000\.path' = 'data/scannet/scene0000_00' "
        r"does not exist \(resolved to .*conf/data/scannet/scene0000_00\)",
    ):
        open_dataset("scene0000", config_path=cfg)


def test_unknown_name_lists_the_known_ones(tmp_path):
    cfg = write_config(tmp_path, '[datasets.fr1_desk]\nkind = "tum"\npath = "x"\n')
    with pytest.raises(DataError, match=r"neither a dataset name .* known names: fr1_desk, synthetic-room"):
        open_dataset("scene0000", config_path=cfg)


def test_kind_option_must_agree_with_the_entry(tmp_path):
    make(tmp_path / "conf", "tum")
    cfg = write_config(tmp_path, '[datasets.desk]\nkind = "tum"\npath = "tum"\n')
    with pytest.raises(ConfigError, match="has kind = 'tum', but --kind replica"):
        open_dataset("desk", config_path=cfg, kind="replica")


def test_path_with_explicit_kind(tmp_path):
    root = make(tmp_path, "7scenes")
    assert isinstance(open_dataset(str(root), kind="7scenes"), SevenScenesDataset)
    with pytest.raises(DataError, match="has no results/ folder"):
        open_dataset(str(root), kind="replica")


def _uncommented_examples(text: str) -> str:
    """The commented [datasets.*] examples of agents.toml, uncommented."""
    keep = [line[2:] for line in text.splitlines() if re.match(r"^# (\[datasets\.[\w-]+\]|[a-z_]+ = .+)$", line)]
    return "\n".join(keep) + "\n"


def test_shipped_agents_toml_and_its_examples_parse():
    text = (REPO / "agents.toml").read_text()
    entries = load_dataset_entries(tomllib.loads(text), REPO / "agents.toml")
    assert entries["synthetic-room"] == DatasetEntry(kind="synthetic-room")
    examples = load_dataset_entries(tomllib.loads(_uncommented_examples(text)), REPO / "agents.toml")
    assert {n: e.kind for n, e in examples.items()} == {"scene0000": "scannet", "room1": "replica", "fr1_desk": "tum"}
    assert examples["scene0000"].scene_bounds().hi == (8.6, 8.9, 3.3)


# ---------------------------------------------------------------------------------------------------------------
# The synthetic room through the same interface (skipped until udon_mesh.data.synthetic lands).


@pytest.mark.skipif(not HAVE_SYNTHETIC, reason="udon_mesh.data.synthetic (SyntheticRoom) is not in the tree yet")
def test_synthetic_room_opens_without_config(tmp_path):
    opts = {"n_frames": 6, "width": 40, "height": 30, "cache_dir": tmp_path}
    ds = open_dataset("synthetic-room", synthetic_kwargs=opts)
    assert ds.name == "synthetic-room" and len(ds) == 6 and ds.intrinsics.width == 40
    f = ds[3]
    assert f.rgb.shape == (30, 40, 3) and f.depth.shape == (30, 40)
    small = open_dataset("synthetic-room", downscale=2, synthetic_kwargs=opts)
    assert (small.intrinsics.width, small.intrinsics.height) == (20, 15)


@pytest.mark.skipif(not HAVE_SYNTHETIC, reason="udon_mesh.data.synthetic (SyntheticRoom) is not in the tree yet")
def test_named_synthetic_variant(tmp_path):
    cfg = write_config(
        tmp_path,
        '[datasets.small-room]\nkind = "synthetic-room"\nseed = 3\nsize = [4.0, 3.5, 2.5]\n'
        "n_frames = 5\nwidth = 32\nheight = 24\n",
    )
    ds = open_dataset("small-room", config_path=cfg, synthetic_kwargs={"cache_dir": tmp_path})
    assert ds.name == "small-room" and len(ds) == 5 and ds.intrinsics.width == 32
    assert ds.seed == 3 and ds.size == (4.0, 3.5, 2.5)


@pytest.mark.skipif(not HAVE_SYNTHETIC, reason="udon_mesh.data.synthetic (SyntheticRoom) is not in the tree yet")
@pytest.mark.parametrize("kind", sorted(WRITERS))
def test_synthetic_room_saved_in_every_layout(tmp_path, kind):
    from udon_mesh.data.synthetic import SyntheticRoom

    room = SyntheticRoom(n_frames=4, width=40, height=30, cache_dir=tmp_path / "cache")
    k = room.intrinsics
    root = WRITERS[kind](tmp_path / kind, [(f.rgb, f.depth, f.c2w) for f in room], k)
    options = ImageOptions(IntrinsicsConfig(k.fx, k.fy, k.cx, k.cy)) if kind == "tum" else ImageOptions()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWarning)  # TUM: the fixture's unmatched colour frame
        ds = CLASSES[kind](root, options=options)
    assert len(ds) == 4 and ds.intrinsics == k
    np.testing.assert_allclose(ds.poses(), room.poses(), atol=1e-6)
    for i in (0, 3):
        a, b = ds[i], room[i]
        both = (a.depth > 0) & (b.depth > 0)
        assert both.mean() > 0.95
        np.testing.assert_allclose(a.depth[both], b.depth[both], atol=1e-3)  # mm quantisation
        assert np.abs(a.rgb - b.rgb).mean() < RGB_TOLERANCE[kind]


@pytest.mark.skipif(
    not (HAVE_SYNTHETIC and HAVE_REPLICA_WRITER),
    reason="udon_mesh.data.synthetic / replica_writer are not in the tree yet",
)
def test_synthetic_room_saved_as_replica_round_trips(tmp_path):
    from udon_mesh.data.replica_writer import write_replica_layout
    from udon_mesh.data.synthetic import SyntheticRoom

    room = SyntheticRoom(n_frames=5, width=40, height=30, cache_dir=tmp_path / "cache")
    write_replica_layout(room, tmp_path / "room")
    ds = open_dataset(str(tmp_path / "room"))
    assert isinstance(ds, ReplicaDataset) and len(ds) == 5
    assert ds.intrinsics == room.intrinsics
    np.testing.assert_allclose(ds.poses(), room.poses(), atol=1e-6)
    for i in (0, 4):
        a, b = ds[i], room[i]
        np.testing.assert_allclose(a.depth, b.depth, atol=2.0 / 6553.5)
        assert np.abs(a.rgb - b.rgb).mean() < 0.05
    assert len(ds.gt_mesh().faces) == len(room.gt_mesh().faces)  # the writer's mesh.ply is found


# ---------------------------------------------------------------------------------------------------------------
# Real data: 150 Kinect frames of 7-Scenes redkitchen.


@pytest.mark.skipif(not REAL_7SCENES.is_dir(), reason=f"real 7-Scenes frames not found at {REAL_7SCENES}")
def test_real_7scenes_redkitchen():
    ds = open_dataset(str(REAL_7SCENES))
    assert isinstance(ds, SevenScenesDataset)
    assert len(ds) == 150 and ds.poses().shape == (150, 4, 4)
    assert ds.intrinsics == Intrinsics(585.0, 585.0, 320.0, 240.0, 640, 480)
    f0, f10 = ds[0], ds[10]
    assert 0.5 < np.median(f0.depth[f0.depth > 0]) < 4.0
    a = backproject(f0.depth, f0.intrinsics, f0.c2w, pixel_stride=2)
    b = backproject(f10.depth, f10.intrinsics, f10.c2w, pixel_stride=2)
    dist, _ = cKDTree(a).query(b)
    assert np.median(dist) < 0.05


# ---------------------------------------------------------------------------------------------------------------
# `udon data` CLI.

runner = CliRunner()


def test_cli_info_prints_counts_bounds_and_split(tmp_path):
    root = make(tmp_path, "7scenes")
    res = runner.invoke(app, ["info", str(root), "--agents", "2", "--stride", "2"])
    assert res.exit_code == 0, res.output
    assert re.search(r"frames\s+│ 6\b", res.output)
    assert "40 x 30 px" in res.output and "bounds" in res.output and "depth" in res.output
    assert re.search(r"│\s+0 │\s+2 │\s+0 │\s+2 │", res.output)  # agent 0: frames 0, 2
    assert re.search(r"│\s+1 │\s+2 │\s+3 │\s+5 │", res.output)  # agent 1: frames 3, 5


def test_cli_preview_writes_a_png(tmp_path):
    root = make(tmp_path, "7scenes")
    out = tmp_path / "preview.png"
    res = runner.invoke(app, ["preview", str(root), "--out", str(out), "--ranges", "0:3,2:6", "--agents", "2"])
    assert res.exit_code == 0, res.output
    with Image.open(out) as im:
        assert im.size[0] > 400 and im.size[1] > 200


def test_cli_export_writes_a_replica_folder_that_reads_back(tmp_path):
    root = make(tmp_path, "7scenes")
    out = tmp_path / "exported"
    res = runner.invoke(app, ["export", str(root), "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "wrote 6 frames" in res.output
    src, back = open_dataset(str(root)), open_dataset(str(out))
    assert isinstance(back, ReplicaDataset) and len(back) == len(src)
    for i in (0, len(src) - 1):
        np.testing.assert_allclose(back[i].c2w, src[i].c2w, atol=1e-9)
        np.testing.assert_allclose(back[i].depth, src[i].depth, atol=1.0 / 6553.5)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["info", "no/such/folder"], "neither a dataset name"),
        (["info", "{root}", "--agents", "7"], "too few to give each of 7 agents"),
        (["info", "{root}", "--ranges", "0:3,x"], "START:END"),
        (["info", "{root}", "--ranges", "0:3,3:9", "--agents", "2"], "ends after the last frame"),
        (["info", "{root}", "--kind", "scannet"], "has no color/ folder"),
        (["preview", "{root}", "--out", "{root}/missing/p.png"], "does not exist"),
        (["export", "{root}", "--out", "{root}"], "is not an empty folder"),
        (["export", "{root}", "--out", "{root}/new", "--layout", "tum"], "layouts written are: replica"),
    ],
)
def test_cli_bad_input_is_one_error_line(tmp_path, args, message):
    root = make(tmp_path, "7scenes")
    res = runner.invoke(app, [a.format(root=root) for a in args])
    assert res.exit_code == 2, res.output
    assert "error:" in res.output and message in res.output
    assert "Traceback" not in res.output
