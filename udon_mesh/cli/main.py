"""`udon`: the main command line (map one agent, simulate a team, run the paper's experiments, demo, data)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from udon_mesh.cli import bench as bench_cli
from udon_mesh.cli import data as data_cli
from udon_mesh.cli import demo as demo_cli
from udon_mesh.cli import eval as eval_cli
from udon_mesh.cli import sim as sim_cli
from udon_mesh.cli.common import CONFIG_OPTION, default_config_path, user_errors
from udon_mesh.cli.map import MapRunConfig, run as run_map
from udon_mesh.config import map_config_with
from udon_mesh.data.registry import open_dataset
from udon_mesh.evaluation.evaluate import EvalConfig

app = typer.Typer(
    help="udon-mesh: multi-robot neural implicit mapping (UDON) over lossy, low-bandwidth links.",
    no_args_is_help=True,
    add_completion=False,
)
app.add_typer(data_cli.app, name="data")
sim_cli.register(app)
bench_cli.register(app)
demo_cli.register(app)
eval_cli.register(app)


@app.command("map")
@user_errors
def map_command(
    dataset: str = typer.Option("synthetic-room", "--dataset", "-d", help="Dataset name (agents.toml), folder, or synthetic-room."),
    out: Path = typer.Option(Path("runs/map"), "--out", "-o", help="Output folder for mesh.ply and metrics.json."),
    frames: str = typer.Option(None, "--frames", help="Frame range A:B (B exclusive). Default: every frame."),
    stride: int = typer.Option(1, "--stride", help="Use every k-th frame of the range."),
    steps_per_frame: int = typer.Option(10, "--steps-per-frame", help="Primal steps per streamed frame."),
    final_steps: int = typer.Option(0, "--final-steps", help="Extra steps over the keyframe rays at the end."),
    rays: int = typer.Option(None, "--rays", help="Rays per step (default 2048, Co-SLAM)."),
    protocol: str = typer.Option("coslam", "--protocol", help="Evaluation protocol: coslam, nice-slam or fast."),
    mesh_voxel: float = typer.Option(None, "--mesh-voxel", help="Marching-cubes voxel size in metres (default: the protocol's)."),
    no_cull: bool = typer.Option(False, "--no-cull", help="Score against the whole GT mesh (no frustum/occlusion culling)."),
    kind: str = typer.Option(None, "--kind", help="Layout of a dataset folder (default: detected)."),
    downscale: float = typer.Option(None, "--downscale", help="Shrink images and intrinsics (e.g. 4 for real data on CPU)."),
    decoders: Path = typer.Option(None, "--decoders", help="Decoder file (default: the packaged pretrained decoders)."),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda."),
    threads: int = typer.Option(2, "--threads", help="torch CPU threads."),
    seed: int = typer.Option(0, "--seed", help="Seed of grid initialisation and ray sampling."),
    config: Path = CONFIG_OPTION,
) -> None:
    """Train one agent's map (the centralized reference when given every frame); write mesh.ply and metrics.json."""
    config_path = default_config_path(config)
    map_cfg = map_config_with(str(decoders) if decoders else None, rays, device=device, seed=seed)
    cfg = MapRunConfig(
        dataset=dataset, out=str(out), frames=frames, stride=stride, steps_per_frame=steps_per_frame,
        final_steps=final_steps, threads=threads, config_path=str(config_path) if config_path else None, kind=kind,
        downscale=downscale, map=map_cfg, eval=EvalConfig(protocol=protocol, mesh_voxel=mesh_voxel, cull_gt=not no_cull),
    )
    ds = open_dataset(dataset, config_path=config_path, kind=kind, downscale=downscale)
    result = run_map(cfg, ds)
    console = Console()
    if result["has_ground_truth"]:
        console.print(
            f"artifacts {result['artifacts_cm']:.2f} cm | holes {result['holes_cm']:.2f} cm | "
            f"completion {result['completion_ratio']:.1f} % ({protocol} protocol) | {result['iterations']} iterations in {result['wall_s']:.0f} s"
        )
    else:
        console.print(f"no ground-truth mesh for {dataset}: wrote the mesh only ({result['iterations']} iterations)")
    console.print(f"mesh: {out / 'mesh.ply'}\nmetrics: {out / 'metrics.json'}")


def entrypoint() -> None:
    app()


if __name__ == "__main__":
    entrypoint()
