"""The live viewer: a web page of the team's map, served by the collector with viser (nerfstudio's viewer).

The page shows the fused map and each agent's map (one checkbox per layer), every agent's trajectory with a
camera frustum at its newest pose, the per-edge link table (delivered, bytes, last contact, from the status
messages) and the metrics table when the dataset has a ground-truth mesh. :meth:`MapViewer.show` replaces
everything with a new :class:`CollectResult`; the browser redraws as it arrives. The viewer reads only what the
collector already fetched, so the agents do no work for it (the collector itself is a read-only observer).

Why viser rather than rerun's web viewer: viser is a pip-installed Python package whose wheel carries the built
web client, so one process serves the page, its 3D scene and its controls (checkboxes, markdown tables) with no
web build, no separate viewer binary and no network access beyond the port (a robot's closed network, CI); the
collector pushes a mesh and gets it drawn. rerun's strength, a recorded time series of logged entities, is
what the collector's report and status.jsonl already keep; we need a live scene and a small control panel.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import trimesh
import viser
from scipy.spatial.transform import Rotation

from udon_mesh.data.bounds import up_axis
from udon_mesh.errors import ConfigError, UdonError
from udon_mesh.evaluation.protocols import protocol_caption
from udon_mesh.evaluation.report import FUSED

if TYPE_CHECKING:  # the collector opens the viewer: a run-time import would be circular
    from udon_mesh.collect.collector import CollectResult

TRAJECTORIES = "trajectories"
AGENT_COLOURS = ((230, 25, 75), (60, 180, 75), (0, 130, 200), (245, 130, 48), (145, 30, 180), (70, 240, 240))
FRUSTUM_FOV = 1.0  # radians, the drawn camera frustums' vertical field of view (only a marker)
WARM_UP = "/warm_up"  # specks of every kind of node the maps use, shown until the first map: MapViewer.__init__
METRIC_LABELS = {"artifacts_cm": "artifacts cm", "holes_cm": "holes cm", "completion_ratio": "completion %"}


@dataclass(frozen=True)
class ViewerConfig:
    """Where the viewer page is served and how often the collector refreshes it."""

    host: str = "127.0.0.1"  # interface to serve on; "0.0.0.0" lets other machines open the page
    port: int = 8080  # HTTP and websocket port of the page (viser's default)
    refresh_s: float = 5.0  # seconds between collections while the viewer is open (when --watch is not given)

    def __post_init__(self) -> None:
        if not 0 < self.port < 65536:
            raise ConfigError(f"--viewer-port must be a TCP port (1..65535), got {self.port}")
        if not self.refresh_s > 0:
            raise ConfigError(f"the viewer's refresh period must be > 0 seconds, got {self.refresh_s}")


class MapViewer:
    """The viewer's web server and scene (see the module docstring). Use in a ``with`` block (the server stops)."""

    def __init__(self, cfg: ViewerConfig, title: str = "udon-mesh"):
        try:
            self.server = viser.ViserServer(host=cfg.host, port=cfg.port, label=title, verbose=False)
        except OSError as err:
            raise UdonError(
                f"cannot serve the viewer on {cfg.host}:{cfg.port} ({err}); pick another --viewer-port"
            ) from None
        gui = self.server.gui
        self._status = gui.add_markdown(f"**{title}**: waiting for the first snapshot")
        self._folder = gui.add_folder("Layers")  # a checkbox per map (and the trajectories) as they arrive
        self._toggles: dict[str, Any] = {}  # layer name -> its checkbox
        self._nodes: dict[str, list[Any]] = {}  # layer name -> its scene handles
        with gui.add_folder("Links"):
            self._links = gui.add_markdown("no status message yet")
        with gui.add_folder("Metrics"):
            self._metrics = gui.add_markdown("")
        self.shown = 0  # results shown so far
        # The browser compiles the shaders of a kind of node (a lit vertex-coloured mesh, lines, a frustum) when it
        # first draws one: 17 s for the mesh in software WebGL on a busy machine (headless Chromium, a laptop
        # without a GPU). Drawing a speck of each kind while the page waits for the first snapshot moves that
        # pause there: a mesh then appears about 2 s after it is shown, not 20.
        speck = trimesh.creation.icosphere(subdivisions=1, radius=1e-3)
        speck.visual.vertex_colors = np.full((len(speck.vertices), 4), 255, dtype=np.uint8)
        scene = self.server.scene
        self._warm_up = [
            scene.add_mesh_trimesh(f"{WARM_UP}/mesh", speck, cast_shadow=False, receive_shadow=False),
            scene.add_line_segments(
                f"{WARM_UP}/lines", np.array([[[0, 0, 0], [1e-3, 0, 0]]]), (255, 255, 255), thickness=1e-4
            ),
            scene.add_camera_frustum(f"{WARM_UP}/frustum", FRUSTUM_FOV, 4 / 3, scale=1e-3),
        ]

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.server.get_port()}"

    def __enter__(self) -> MapViewer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.server.stop()

    def show(self, result: CollectResult) -> None:
        """Replace the scene and the tables with ``result`` (meshes, trajectories, link counters, metrics)."""
        meshes = result.surfaces
        if self.shown == 0:
            self._place_camera(result)
            for node in self._warm_up:
                node.remove()
        with self.server.atomic():
            for name, mesh in meshes.items():
                self._layer(name, default=name == FUSED or len(meshes) == 1)
                self._set_nodes(
                    name,
                    [
                        self.server.scene.add_mesh_trimesh(
                            f"/maps/{name.replace(' ', '_')}", mesh, cast_shadow=False, receive_shadow=False
                        )
                    ],
                )
            self._layer(TRAJECTORIES, default=True)
            self._set_nodes(TRAJECTORIES, self._trajectory_nodes(result.trajectories))
        m = result.metrics
        self._status.content = (
            f"**team {m['team']}** ({m['method']}, {len(result.trajectories)} of "
            f"{m['n_agents']} agents; {m['source']}), refreshed {time.strftime('%H:%M:%S')}"
        )
        self._links.content = links_markdown(m.get("edges") or [])
        self._metrics.content = metrics_markdown(
            result.rows, m.get("has_ground_truth", False), result.notes, m["protocol"]
        )
        self.shown += 1

    def set_visible(self, layer: str, visible: bool) -> None:
        """Tick or untick a layer's checkbox (what a click does), showing or hiding its scene nodes."""
        self._toggles[layer].value = visible
        for node in self._nodes.get(layer, []):
            node.visible = visible

    # -- internals -----------------------------------------------------------------------------------------------
    def _layer(self, name: str, default: bool) -> None:
        """The checkbox of layer ``name`` (made on first use, under "Layers")."""
        if name in self._toggles:
            return
        with self._folder:
            box = self.server.gui.add_checkbox(name, default)
        self._toggles[name] = box
        box.on_update(lambda _event, layer=name: self.set_visible(layer, self._toggles[layer].value))

    def _set_nodes(self, layer: str, nodes: list[Any]) -> None:
        names = {n.name for n in nodes}
        for old in self._nodes.get(layer, []):
            if old.name not in names:  # a node of the same name was replaced by its new one already
                old.remove()
        visible = self._toggles[layer].value
        for node in nodes:
            node.visible = visible
        self._nodes[layer] = nodes

    def _trajectory_nodes(self, trajectories: dict[int, np.ndarray]) -> list[Any]:
        nodes = []
        scene = self.server.scene
        for agent, poses in sorted(trajectories.items()):
            colour = AGENT_COLOURS[agent % len(AGENT_COLOURS)]
            centres = poses[:, :3, 3]  # [n, 3]
            if len(centres) > 1:
                segments = np.stack([centres[:-1], centres[1:]], axis=1)  # [n - 1, 2, 3]
                nodes.append(scene.add_line_segments(f"/trajectories/agent_{agent}", segments, colour, thickness=0.01))
            last = poses[-1]
            wxyz = np.roll(Rotation.from_matrix(last[:3, :3]).as_quat(), 1)  # scipy x, y, z, w -> w, x, y, z
            nodes.append(
                scene.add_camera_frustum(
                    f"/trajectories/agent_{agent}_now",
                    FRUSTUM_FOV,
                    4 / 3,
                    scale=0.15,
                    color=colour,
                    wxyz=wxyz,
                    position=last[:3, 3],
                )
            )  # OpenCV axes
        return nodes

    def _place_camera(self, result: CollectResult) -> None:
        """Up is the cameras' up; the first view looks at the scene box from above one corner."""
        poses = np.concatenate(list(result.trajectories.values())) if result.trajectories else np.eye(4)[None]
        axis, sign = up_axis(poses)
        up = np.zeros(3)
        up[axis] = sign
        self.server.scene.set_up_direction(tuple(up))
        lo, hi = result.bounds.as_array()
        centre, size = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
        side = np.ones(3) - np.abs(up)  # the two horizontal axes
        self.server.initial_camera.look_at = tuple(centre)
        self.server.initial_camera.up = tuple(up)
        self.server.initial_camera.position = tuple(centre + 0.55 * size * (side / np.linalg.norm(side) + up))


def links_markdown(edges: list[dict]) -> str:
    """The per-edge table: delivered of offered, dropped, replaced (by a newer map before the link took them),
    bytes delivered, seconds since the last contact."""
    if not edges:
        return "no link counters (checkpoints carry none; live, they come with the agents' status messages)"
    rows = ["| edge | delivered | dropped | replaced | bytes | last contact |", "|---|---|---|---|---|---|"]
    for e in edges:
        last = "—" if e.get("last_contact_s") is None else f"{e['last_contact_s']:.0f} s ago"
        rows.append(
            f"| {e['src']} → {e['dst']} | {_count(e.get('delivered'))} / {_count(e.get('offered'))} | "
            f"{_count(e.get('dropped'))} | {_count(e.get('replaced'))} | {_bytes(e.get('bytes'))} | {last} |"
        )
    return "\n".join(rows)


def metrics_markdown(rows: dict[str, dict], has_ground_truth: bool, notes: list[str], protocol: str) -> str:
    """The metrics table (artifacts and holes in cm, completion in %) and the protocol that scored it, or why
    there is none."""
    if not has_ground_truth:
        return "no ground-truth mesh for this dataset: no metrics"
    lines = ["| map | " + " | ".join(METRIC_LABELS.values()) + " |", "|---" * (len(METRIC_LABELS) + 1) + "|"]
    for name, row in rows.items():
        lines.append(f"| {name} | " + " | ".join(_metric(row.get(k)) for k in METRIC_LABELS) + " |")
    return "\n".join(lines + [f"\n{protocol_caption(protocol)}"] + [f"\n{n}" for n in notes])


def _metric(value: Any) -> str:
    if value is None:
        return "—"
    mean = getattr(value, "mean", value)  # mean ± std rows (tables.mean_std) or plain numbers
    return f"{mean:.2f}"


def _count(value: Any) -> str:
    return "—" if value is None else str(value)


def _bytes(value: Any) -> str:
    if value is None:
        return "—"
    return f"{value / 1e6:.2f} MB" if value >= 1e6 else f"{value / 1e3:.1f} kB"
