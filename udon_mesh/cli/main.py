"""`udon`: the main command line (map one agent, simulate a team, run the paper's experiments, demo, data)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import typer
from rich.console import Console

from udon_mesh.cli import bench as bench_cli
from udon_mesh.cli import data as data_cli
from udon_mesh.cli import demo as demo_cli
from udon_mesh.cli import eval as eval_cli
from udon_mesh.cli import keys as keys_cli
from udon_mesh.cli import sim as sim_cli
from udon_mesh.cli.common import CONFIG_OPTION, default_config_path, user_errors
from udon_mesh.cli.map import MapRunConfig
from udon_mesh.cli.map import run as run_map
from udon_mesh.cli.options import ConfigOptions, Opt
from udon_mesh.data.registry import open_dataset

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
keys_cli.register(app)


MAP_OPTIONS = ConfigOptions(
    MapRunConfig,
    {
        "dataset": Opt("--dataset", "-d"),
        "out": Opt("--out", "-o"),
        "frames": Opt("--frames"),
        "stride": Opt("--stride"),
        "steps_per_frame": Opt("--steps-per-frame"),
        "final_steps": Opt("--final-steps"),
        "map.mapper.rays_per_step": Opt("--rays"),
        "eval.protocol": Opt("--protocol"),
        "eval.mesh_voxel": Opt("--mesh-voxel"),
        "kind": Opt("--kind"),
        "downscale": Opt("--downscale"),
        "map.decoder.path": Opt("--decoders"),
        "map.mapper.device": Opt("--device"),
        "threads": Opt("--threads"),
        "map.mapper.seed": Opt("--seed", help="Seed of grid initialisation and ray sampling."),
    },
)


@app.command("map")
@user_errors
@MAP_OPTIONS.command
def map_command(
    cfg: MapRunConfig,
    no_cull: bool = typer.Option(
        False, "--no-cull", help="Score against the whole GT mesh (no frustum/occlusion culling)."
    ),
    config: Path = CONFIG_OPTION,
) -> None:
    """Train one agent's map (the centralized reference when given every frame); write mesh.ply and metrics.json."""
    config_path = default_config_path(config)
    cfg = replace(
        cfg,
        config_path=str(config_path) if config_path else None,
        eval=replace(cfg.eval, cull_gt=cfg.eval.cull_gt and not no_cull),
    )
    dataset, out = cfg.dataset, Path(cfg.out)
    ds = open_dataset(dataset, config_path=config_path, kind=cfg.kind, downscale=cfg.downscale)
    result = run_map(cfg, ds)
    console = Console()
    if result["has_ground_truth"]:
        console.print(
            f"artifacts {result['artifacts_cm']:.2f} cm | holes {result['holes_cm']:.2f} cm | "
            f"completion {result['completion_ratio']:.1f} % ({cfg.eval.protocol} protocol) | {result['iterations']} "
            f"iterations in {result['wall_s']:.0f} s"
        )
    else:
        console.print(f"no ground-truth mesh for {dataset}: wrote the mesh only ({result['iterations']} iterations)")
    console.print(f"mesh: {out / 'mesh.ply'}\nmetrics: {out / 'metrics.json'}")


def entrypoint() -> None:
    app()


if __name__ == "__main__":
    entrypoint()
