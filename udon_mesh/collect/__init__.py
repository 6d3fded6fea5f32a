"""udon-collect: fetch a team's maps (live snapshots over Zenoh, or checkpoints on disk), score them, report.

``sources`` gets the maps (a read-only observer of the team, or the checkpoint folder) and the status history;
``collector`` meshes and scores them and their fusion and writes meshes, metrics.json and report.md; ``job``
is one udon-collect invocation (its config over agents.toml's [collect], once or watching, the viewer).
"""

from udon_mesh.collect.collector import Collector, CollectResult, TeamView, initial_map
from udon_mesh.collect.job import CollectConfig, CollectSection, load_collect_section, observer_transport, run
from udon_mesh.collect.sources import AgentMap, CheckpointSource, LiveSource, NoAgentsError, StatusBook

__all__ = [
    "AgentMap",
    "CheckpointSource",
    "CollectConfig",
    "CollectResult",
    "CollectSection",
    "Collector",
    "LiveSource",
    "NoAgentsError",
    "StatusBook",
    "TeamView",
    "initial_map",
    "load_collect_section",
    "observer_transport",
    "run",
]
