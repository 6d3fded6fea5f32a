"""Agent splits (chunks, ranges, stride) and the lazy FrameSubset view."""

from __future__ import annotations

import numpy as np
import pytest

from udon_common.conf import parse_dataclass
from udon_mesh.data.frame import Frame, Intrinsics, RGBDDataset, SceneBounds
from udon_mesh.data.splits import FrameSubset, SplitConfig, agent_frames, agent_view, all_agent_frames, parse_ranges
from udon_mesh.errors import ConfigError, DataError

CHUNKS = SplitConfig()


class CountingDataset(RGBDDataset):
    """A real (tiny) dataset whose frames are computed on demand; it counts how many it produced."""

    name = "counting"

    def __init__(self, n: int) -> None:
        self.n = n
        self.reads: list[int] = []
        self._intr = Intrinsics(4.0, 4.0, 1.5, 1.5, 4, 4)

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> Frame:
        if not 0 <= i < self.n:
            raise IndexError(i)
        self.reads.append(i)
        c2w = np.eye(4)
        c2w[0, 3] = i
        return Frame(
            i, np.full((4, 4, 3), i / self.n, np.float32), np.full((4, 4), 1.0 + i, np.float32), c2w, self._intr
        )

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intr

    def poses(self) -> np.ndarray:
        out = np.tile(np.eye(4), (self.n, 1, 1))
        out[:, 0, 3] = np.arange(self.n)
        return out

    @property
    def bounds(self) -> SceneBounds:
        return SceneBounds((-1.0, -1.0, -1.0), (float(self.n), 1.0, 1.0))


def test_chunks_follow_the_ramen_udon_formula():
    n, agents = 10, 3
    got = all_agent_frames(n, agents, CHUNKS)
    assert got == [[0, 1, 2], [3, 4, 5], [6, 7, 8, 9]]  # [i*n//N, (i+1)*n//N)
    for i in range(agents):
        assert got[i] == list(range(i * n // agents, (i + 1) * n // agents))


@pytest.mark.parametrize(("n", "agents"), [(150, 3), (2000, 4), (7, 7), (1001, 6)])
def test_chunks_cover_every_frame_once(n, agents):
    got = all_agent_frames(n, agents, CHUNKS)
    assert sorted(i for chunk in got for i in chunk) == list(range(n))
    assert max(map(len, got)) - min(map(len, got)) <= 1


def test_stride_keeps_every_kth_frame_from_the_start_of_each_share():
    got = all_agent_frames(12, 2, SplitConfig(stride=4))
    assert got == [[0, 4], [6, 10]]
    ranges = SplitConfig(mode="ranges", ranges=((1, 8), (5, 12)), stride=3)
    assert all_agent_frames(12, 2, ranges) == [[1, 4, 7], [5, 8, 11]]


def test_explicit_ranges_may_overlap():
    cfg = SplitConfig(mode="ranges", ranges=((0, 6), (4, 10)))
    assert agent_frames(10, 2, 1, cfg) == [4, 5, 6, 7, 8, 9]


def test_agent_out_of_range():
    with pytest.raises(ConfigError, match=r"agent id 3 is out of range for 3 agents \(ids are 0\.\.2\)"):
        agent_frames(100, 3, 3, CHUNKS)
    with pytest.raises(ConfigError, match="agent id -1"):
        agent_frames(100, 3, -1, CHUNKS)
    with pytest.raises(ConfigError, match="at least 1"):
        agent_frames(100, 0, 0, CHUNKS)


def test_too_few_frames_for_the_agents():
    with pytest.raises(DataError, match="2 frames, too few to give each of 3 agents a chunk"):
        agent_frames(2, 3, 0, CHUNKS)


def test_bad_ranges():
    with pytest.raises(ConfigError, match="gives 2 ranges but there are 3 agents"):
        agent_frames(10, 3, 0, SplitConfig(mode="ranges", ranges=((0, 5), (5, 10))))
    with pytest.raises(ConfigError, match=r"range \[5, 12\) of agent 1 ends after the last frame"):
        agent_frames(10, 2, 1, SplitConfig(mode="ranges", ranges=((0, 5), (5, 12))))


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"mode": "ranges", "ranges": [[0, 5], [7, 7]]}, r"range \[7, 7\) of agent 1 is empty"),
        ({"mode": "ranges"}, 'mode "ranges" needs `ranges = '),
        ({"ranges": [[0, 5]]}, 'needs mode = "ranges"'),
        ({"mode": "blocks"}, "unknown split mode 'blocks'"),
        ({"stride": 0}, "stride must be >= 1"),
        ({"stride": 1, "strid": 2}, "unknown key 'split.strid'"),
    ],
)
def test_split_config_errors_from_toml(data, message):
    with pytest.raises(ConfigError, match=message):
        parse_dataclass(SplitConfig, data, where="split", file="agents.toml")


def test_parse_ranges_option():
    assert parse_ranges("0:300,300:600") == ((0, 300), (300, 600))
    with pytest.raises(ConfigError, match="START:END"):
        parse_ranges("0-300")


def test_frame_subset_is_lazy_and_reads_only_its_frames():
    parent = CountingDataset(10)
    view = agent_view(parent, 3, 1, SplitConfig(stride=2))
    assert parent.reads == []  # building the view reads nothing
    assert view.name == "counting/agent1" and len(view) == 2
    frames = list(view)
    assert parent.reads == [3, 5]
    assert [f.index for f in frames] == [3, 5]  # the parent's frame numbers
    np.testing.assert_array_equal(view.poses()[:, 0, 3], [3, 5])
    assert view.bounds == parent.bounds and view.intrinsics == parent.intrinsics
    assert view[-1].index == 5


def test_frame_subset_rejects_indices_outside_the_parent():
    with pytest.raises(DataError, match="frame index 10 is out of range"):
        FrameSubset(CountingDataset(10), [0, 10])
