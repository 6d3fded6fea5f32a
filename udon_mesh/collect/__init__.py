"""udon-collect: fetch a team's maps (live snapshots over Zenoh, or checkpoints on disk), score them, report.

``sources`` gets the maps (a read-only observer of the team, or the checkpoint folder) and the status history;
``collector`` meshes and scores them and their fusion and writes meshes, metrics.json and report.md.
"""

from udon_mesh.collect.collector import (
    CollectConfig,
    Collector,
    CollectResult,
    CollectSection,
    TeamView,
    initial_map,
    load_collect_section,
    observer_transport,
    run,
)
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
