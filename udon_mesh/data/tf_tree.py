"""A tf tree recorded over time (``/tf``, ``/tf_static``): the pose of one frame in another at given times.

Each edge parent -> child holds timestamped [4, 4] poses of the child in the parent (p_parent = T @ p_child).
The chain from a frame to another is the path between them in the tree, walked edge by edge (an edge walked
from child to parent contributes its inverse), and the poses along it are composed. A static edge (from
``/tf_static``, or one whose every sample is the same transform, as ROS 1 bags republish static transforms on
``/tf``) holds at all times; a moving edge is sampled at its nearest stamp, which must lie within the tolerance
(the TUM pairing rule, :func:`udon_mesh.data.tum.nearest_index`). Frame names are compared without a leading
"/" (tf2 drops it; ROS 1 bags keep it). No I/O.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from udon_mesh.data.tum import nearest_index

STATIC_ATOL = 1e-12  # samples of an edge that differ by no more than this are the same transform


def frame_name(name: str) -> str:
    """A tf frame id without its leading "/" ("/world" and "world" are one frame)."""
    return name.lstrip("/")


@dataclass
class _Edge:
    times: list[float] = field(default_factory=list)  # seconds, in arrival order
    poses: list[np.ndarray] = field(default_factory=list)  # [4, 4] each
    from_static: bool = False  # published on /tf_static

    def is_static(self) -> bool:
        if self.from_static:
            return True
        return len(self.poses) > 1 and all(np.abs(p - self.poses[0]).max() <= STATIC_ATOL for p in self.poses)


class TfTree:
    """Transforms between frames over time (see the module docstring)."""

    def __init__(self) -> None:
        self._edges: dict[tuple[str, str], _Edge] = {}

    def add(self, parent: str, child: str, time_s: float, pose: np.ndarray, static: bool = False) -> None:
        """Record the [4, 4] pose of ``child`` in ``parent`` at ``time_s`` (``static``: from /tf_static)."""
        edge = self._edges.setdefault((frame_name(parent), frame_name(child)), _Edge())
        edge.times.append(float(time_s))
        edge.poses.append(np.asarray(pose, dtype=np.float64))
        edge.from_static |= static

    @property
    def frames(self) -> list[str]:
        """Every frame the tree names, sorted."""
        return sorted({f for edge in self._edges for f in edge})

    def describe(self) -> str:
        """ "parent -> child" of every edge, for messages."""
        return ", ".join(f"{p} -> {c}" for p, c in sorted(self._edges)) or "no transforms"

    def path(self, source: str, target: str) -> list[tuple[str, str, bool]]:
        """The edges (parent, child, walked parent-to-child) from ``source`` to ``target``; ValueError if none."""
        source, target = frame_name(source), frame_name(target)
        for name in (source, target):
            if name not in self.frames:
                raise ValueError(f"frame {name!r} is not in the tf tree (it has {', '.join(self.frames) or 'none'})")
        neighbours: dict[str, list[tuple[str, tuple[str, str, bool]]]] = {}
        for parent, child in self._edges:
            neighbours.setdefault(parent, []).append((child, (parent, child, True)))
            neighbours.setdefault(child, []).append((parent, (parent, child, False)))
        came: dict[str, tuple[str, tuple[str, str, bool]] | None] = {source: None}
        queue = deque([source])
        while queue and target not in came:
            here = queue.popleft()
            for there, step in neighbours.get(here, []):
                if there not in came:
                    came[there] = (here, step)
                    queue.append(there)
        if target not in came:
            raise ValueError(f"no chain of transforms links {source!r} to {target!r} (the tree has {self.describe()})")
        steps = []
        node = target
        while came[node] is not None:
            node, step = came[node]
            steps.append(step)
        return steps[::-1]

    def lookup(self, source: str, target: str, times: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
        """Pose of ``target`` in ``source`` at each of ``times`` [n] seconds -> (poses [n, 4, 4], ok [n] bool).

        ``ok`` is False where a moving edge of the chain has no sample within ``tolerance`` seconds.
        """
        times = np.asarray(times, dtype=np.float64)
        poses = np.tile(np.eye(4), (len(times), 1, 1))  # [n, 4, 4]
        ok = np.ones(len(times), dtype=bool)
        for parent, child, forward in self.path(source, target):
            edge = self._edges[(parent, child)]
            if edge.is_static():
                step = np.broadcast_to(edge.poses[-1], poses.shape)  # [n, 4, 4]
            else:
                order = np.argsort(edge.times, kind="stable")
                t = np.asarray(edge.times)[order]  # [m] sorted
                k = nearest_index(t, times)  # [n]
                ok &= np.abs(t[k] - times) <= tolerance
                step = np.stack(edge.poses)[order][k]  # [n, 4, 4]
            poses = poses @ (step if forward else np.linalg.inv(step))
        return poses, ok

    def span(self, source: str, target: str) -> tuple[float, float] | None:
        """(first, last) stamp, seconds, at which every moving edge of the chain has samples; None if all static."""
        spans = [
            (min(e.times), max(e.times))
            for p, c, _ in self.path(source, target)
            if not (e := self._edges[(p, c)]).is_static()
        ]
        if not spans:
            return None
        return max(s[0] for s in spans), min(s[1] for s in spans)
