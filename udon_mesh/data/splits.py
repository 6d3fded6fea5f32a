"""How one trajectory is divided among N agents, and a lazy view of one agent's frames.

Agent ids are 0-based: agent i of N, i in [0, N).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from udon_mesh.data.frame import Frame, Intrinsics, RGBDDataset, SceneBounds
from udon_mesh.errors import ConfigError, DataError

SPLIT_MODES = ("chunks", "ranges")


@dataclass(frozen=True)
class SplitConfig:
    """Which frames each agent reads."""

    mode: str = "chunks"  # "chunks": agent i gets frames [i*n/N, (i+1)*n/N) (RAMEN/UDON); "ranges": `ranges`
    ranges: tuple[tuple[int, int], ...] = ()  # mode "ranges": [start, end) frame indices, one pair per agent
    stride: int = 1  # an agent keeps every stride-th frame of its chunk or range, starting at its first

    def __post_init__(self) -> None:
        if self.mode not in SPLIT_MODES:
            raise ValueError(f"unknown split mode {self.mode!r}; use one of: {', '.join(SPLIT_MODES)}")
        if self.stride < 1:
            raise ValueError(f"split stride must be >= 1, got {self.stride}")
        if self.mode == "chunks" and self.ranges:
            raise ValueError('`ranges` needs mode = "ranges" (mode "chunks" splits the trajectory evenly)')
        if self.mode == "ranges" and not self.ranges:
            raise ValueError('mode "ranges" needs `ranges = [[start, end], ...]`, one [start, end) per agent')
        for agent, (start, end) in enumerate(self.ranges):
            if start < 0 or end <= start:
                raise ValueError(
                    f"range [{start}, {end}) of agent {agent} is empty or negative; give [start, end) with "
                    "0 <= start < end"
                )


def agent_frames(n_frames: int, n_agents: int, agent: int, cfg: SplitConfig) -> list[int]:
    """Frame indices (into the whole trajectory of ``n_frames``) that ``agent`` of ``n_agents`` reads."""
    if n_agents < 1:
        raise ConfigError(f"the number of agents must be at least 1, got {n_agents}")
    if not 0 <= agent < n_agents:
        raise ConfigError(f"agent id {agent} is out of range for {n_agents} agents (ids are 0..{n_agents - 1})")
    if cfg.mode == "chunks":
        start, end = agent * n_frames // n_agents, (agent + 1) * n_frames // n_agents
        if end <= start:
            raise DataError(
                f"the dataset has {n_frames} frames, too few to give each of {n_agents} agents a chunk; "
                "use fewer agents or a longer sequence"
            )
    else:
        if len(cfg.ranges) != n_agents:
            raise ConfigError(
                f"split `ranges` gives {len(cfg.ranges)} ranges but there are {n_agents} agents; give one "
                "[start, end) per agent"
            )
        start, end = cfg.ranges[agent]
        if end > n_frames:
            raise ConfigError(
                f"range [{start}, {end}) of agent {agent} ends after the last frame (the dataset has {n_frames} "
                f"frames, indices 0..{n_frames - 1}); lower `end` to at most {n_frames}"
            )
    return list(range(start, end, cfg.stride))


def all_agent_frames(n_frames: int, n_agents: int, cfg: SplitConfig) -> list[list[int]]:
    """:func:`agent_frames` of every agent, agent 0 first."""
    return [agent_frames(n_frames, n_agents, a, cfg) for a in range(n_agents)]


def parse_ranges(text: str) -> tuple[tuple[int, int], ...]:
    """A command-line ranges option "0:300,300:600" -> ((0, 300), (300, 600)) ([start, end) per agent)."""
    out = []
    for part in text.split(","):
        try:
            start, end = (int(x) for x in part.split(":"))
        except ValueError:
            raise ConfigError(
                f"cannot read the range {part.strip()!r} in {text!r}; write START:END per agent, comma-separated, "
                "e.g. 0:300,300:600"
            ) from None
        out.append((start, end))
    return tuple(out)


class FrameSubset(RGBDDataset):
    """The frames ``indices`` of ``parent``, read lazily from it; e.g. one agent's share of a trajectory.

    ``subset[k]`` is ``parent[indices[k]]``: the returned :class:`Frame` keeps the parent's ``index``, so frame
    numbers stay comparable across agents. Bounds and the ground-truth mesh are the parent's.
    """

    def __init__(self, parent: RGBDDataset, indices: Sequence[int], name: str | None = None) -> None:
        n = len(parent)
        bad = [i for i in indices if not 0 <= i < n]
        if bad:
            raise DataError(f"frame index {bad[0]} is out of range for dataset '{parent.name}' with {n} frames")
        self.parent = parent
        self.indices = [int(i) for i in indices]
        self.name = name or parent.name

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> Frame:
        return self.parent[self.indices[i]]  # IndexError past the end ends iteration

    @property
    def intrinsics(self) -> Intrinsics:
        return self.parent.intrinsics

    def poses(self) -> np.ndarray:
        return self.parent.poses()[self.indices]  # [len(self), 4, 4]

    @property
    def bounds(self) -> SceneBounds:
        return self.parent.bounds

    def gt_mesh(self):
        return self.parent.gt_mesh()


def agent_view(dataset: RGBDDataset, n_agents: int, agent: int, cfg: SplitConfig) -> FrameSubset:
    """The frames of ``agent`` (0-based) of ``n_agents``, as a lazy dataset named e.g. "room0/agent1"."""
    return FrameSubset(dataset, agent_frames(len(dataset), n_agents, agent, cfg), name=f"{dataset.name}/agent{agent}")
