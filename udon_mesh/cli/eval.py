"""`udon eval`: score any mesh file (this project's or another system's) against a ground-truth mesh under a named
evaluation protocol, culling with a dataset's poses and intrinsics (docs/evaluation.md)."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import trimesh
import typer
from rich.console import Console

from udon_mesh.cli.common import CONFIG_OPTION, default_config_path, user_errors
from udon_mesh.cli.map import parse_frames
from udon_mesh.data.frame import RGBDDataset
from udon_mesh.data.registry import open_dataset
from udon_mesh.errors import DataError
from udon_mesh.evaluation.evaluate import EvalConfig, Scorer
from udon_mesh.evaluation.meshing import save_ply
from udon_mesh.evaluation.protocols import PROTOCOLS, CoSlamProtocol
from udon_mesh.evaluation.tables import metrics_rich_table


@dataclass(frozen=True)
class EvalRunConfig:
    """One ``udon eval`` invocation."""

    mesh: str  # reconstruction mesh file (any format trimesh reads: PLY, OBJ, OFF, GLB, ...)
    gt: str | None = None  # ground-truth mesh file; None: the dataset's own (synthetic-room, Replica, ScanNet)
    dataset: str = "synthetic-room"  # whose poses and intrinsics cull: agents.toml name, folder or synthetic-room
    frames: str | None = None  # "A:B": the evaluated trajectory (B exclusive); None: every frame
    out: str | None = None  # metrics JSON file; None: none written
    save_culled: str | None = None  # folder for the culled meshes (rec_culled.ply, gt_culled.ply); None: none
    config_path: str | None = None  # agents.toml with [datasets.*]
    kind: str | None = None  # layout of a dataset folder; None: detected
    downscale: float | None = None  # shrink the dataset's images and intrinsics (cheaper culling)
    eval: EvalConfig = field(default_factory=EvalConfig)


def load_mesh(path: str | Path, what: str) -> trimesh.Trimesh:
    """The triangle mesh in file ``path`` (vertex positions as stored, nothing merged); a DataError naming the
    problem when it is missing, unreadable or has no faces."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{what} file {path} does not exist; pass the path of a mesh file (PLY, OBJ, ...)")
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as err:  # trimesh raises ValueError, KeyError, IndexError, ... for malformed files
        raise DataError(f"cannot read {what} file {path} ({type(err).__name__}: {err}); is it a mesh?") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise DataError(
            f"{what} file {path} has no faces (a point cloud or an empty mesh?); udon eval scores triangle meshes"
        )
    return mesh


def run(cfg: EvalRunConfig, dataset: RGBDDataset) -> dict:
    """Cull the mesh and the GT by ``cfg.eval.protocol`` along the dataset's trajectory and score them; returns
    the metrics and what was scored (also written to ``cfg.out`` as JSON, when given)."""
    start = time.time()
    rec = load_mesh(cfg.mesh, "mesh")
    gt = load_mesh(cfg.gt, "GT mesh") if cfg.gt is not None else dataset.gt_mesh()
    if gt is None:
        raise DataError(f"dataset {dataset.name!r} has no ground-truth mesh; pass --gt GT_MESH")
    frames = parse_frames(cfg.frames, len(dataset))
    scorer = Scorer(dataset, frames, cfg.eval, gt=gt)
    culled = scorer.cull(rec)
    metrics, found = scorer.evaluate(culled)
    if cfg.save_culled is not None:
        save_ply(culled, Path(cfg.save_culled) / "rec_culled.ply")
        save_ply(scorer.gt, Path(cfg.save_culled) / "gt_culled.ply")
    protocol = scorer.protocol
    result = {
        **metrics,
        "protocol": cfg.eval.protocol,
        "n_samples": cfg.eval.n_samples,
        "align": cfg.eval.align,
        "icp": None
        if found is None
        else {
            "transform": found.transform.round(6).tolist(),
            "fitness": found.fitness,
            "rmse_m": found.rmse,
            "iterations": found.iterations,
        },
        "mesh": str(cfg.mesh),
        "gt": str(cfg.gt) if cfg.gt is not None else f"{dataset.name} (built in)",
        "dataset": dataset.name,
        "frames": len(frames),
        "culling_frames": len(protocol.frames),
        "virtual_cameras": len(protocol.virtual_poses) if isinstance(protocol, CoSlamProtocol) else 0,
        "mesh_faces": len(rec.faces),
        "mesh_faces_scored": len(culled.faces),
        "gt_faces_scored": len(scorer.gt.faces),
        "wall_s": round(time.time() - start, 2),
        "config": asdict(cfg.eval),
    }
    if cfg.out is not None:
        Path(cfg.out).parent.mkdir(parents=True, exist_ok=True)
        Path(cfg.out).write_text(json.dumps(result, indent=2) + "\n")
    return result


def eval_command(
    mesh: Path = typer.Argument(..., help="Mesh file to score (PLY, OBJ, ...), from this project or any other system."),
    gt: Path = typer.Option(
        None, "--gt", help="Ground-truth mesh file (default: the dataset's own, e.g. synthetic-room's)."
    ),
    gt_culled: bool = typer.Option(
        False,
        "--gt-culled",
        help="The GT is culled already (e.g. neural_slam_eval's "
        "gt_mesh_cull_virt_cams.ply): score against it as it is.",
    ),
    dataset: str = typer.Option(
        "synthetic-room",
        "--dataset",
        "-d",
        help="Dataset whose poses and intrinsics cull: name in agents.toml, folder, or synthetic-room.",
    ),
    protocol: str = typer.Option(
        "coslam", "--protocol", help=f"Evaluation protocol: {', '.join(PROTOCOLS)} (docs/evaluation.md)."
    ),
    align: bool = typer.Option(
        False, "--align", help="ICP-align the culled mesh to the culled GT first (as eval_recon.py)."
    ),
    out: Path = typer.Option(None, "--out", "-o", help="Write the metrics as JSON to this file."),
    frames: str = typer.Option(None, "--frames", help="Frame range A:B of the trajectory to cull with (default: all)."),
    cull_stride: int = typer.Option(None, "--cull-stride", help="Every k-th frame culls (default: the protocol's)."),
    samples: int = typer.Option(200_000, "--samples", help="Surface samples per mesh."),
    virtual_cameras: Path = typer.Option(
        None,
        "--virtual-cameras",
        help="coslam: folder of <k>.txt camera-to-world "
        "poses (OpenCV), e.g. neural_slam_eval's; default: placed automatically.",
    ),
    save_culled: Path = typer.Option(None, "--save-culled", help="Write rec_culled.ply and gt_culled.ply here."),
    kind: str = typer.Option(None, "--kind", help="Layout of a dataset folder (default: detected)."),
    downscale: float = typer.Option(None, "--downscale", help="Shrink the dataset's images and intrinsics."),
    seed: int = typer.Option(0, "--seed", help="Surface-sampling seed."),
    config: Path = CONFIG_OPTION,
) -> None:
    """Score MESH against a GT mesh under a named protocol, culling with a dataset's poses; prints a table."""
    config_path = default_config_path(config)
    cfg = EvalRunConfig(
        mesh=str(mesh),
        gt=str(gt) if gt is not None else None,
        dataset=dataset,
        frames=frames,
        out=str(out) if out is not None else None,
        save_culled=str(save_culled) if save_culled else None,
        config_path=str(config_path) if config_path else None,
        kind=kind,
        downscale=downscale,
        eval=EvalConfig(
            protocol=protocol,
            n_samples=samples,
            cull_gt=not gt_culled,
            cull_stride=cull_stride,
            align=align,
            seed=seed,
            virtual_camera_dir=str(virtual_cameras) if virtual_cameras else None,
        ),
    )
    ds = open_dataset(dataset, config_path=config_path, kind=kind, downscale=downscale)
    result = run(cfg, ds)
    Console().print(
        metrics_rich_table(
            {mesh.name: result},
            name_header="Mesh",
            protocol=protocol,
            title=f"udon eval against {result['gt']}, {result['culling_frames']} culling frames of {ds.name}",
        )
    )
    Console().print(
        f"{result['mesh_faces_scored']} of {result['mesh_faces']} faces scored, "
        f"{result['n_samples']} samples per mesh, {result['wall_s']:.0f} s"
        + (f"\nmetrics: {out}" if out is not None else "")
    )


def register(app: typer.Typer) -> None:
    app.command("eval")(user_errors(eval_command))
