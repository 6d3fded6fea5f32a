"""Helpers of tests/test_agent_daemon.py: a tiny team config, spawning udon-agent, watching its status messages."""

from __future__ import annotations

from pathlib import Path

import torch

from procs.harness import Children, endpoint
from transport.bus import ZenohBus
from transport.codec import Codec, CodecConfig, Rejected, TeamSeal
from transport.config import TransportConfig
from udon_mesh.agent.status import read_events
from udon_mesh.agent.team_file import write_team_file
from udon_mesh.config import DecoderConfig, GridConfig
from udon_mesh.map.decoders import Decoders, save_decoders

KEY = "agent-test-team-key-0123456789abcdef"
WATCHER_ID = 900  # the test's own codec id (it only reads status messages)


def write_team(
    folder: Path,
    team: str,
    *,
    n_agents: int = 3,
    every: int = 5,
    period: float = 0.15,
    transport: dict | None = None,
    extra: dict | None = None,
) -> Path:
    """agents.toml of a tiny team (4096-entry grid, 128 rays, B = 2) and random decoders next to it; ``transport``:
    more [transport] keys (a key folder, encryption); ``extra`` sections are added (e.g. [live])."""
    grid = GridConfig()
    torch.manual_seed(0)
    save_decoders(
        Decoders(DecoderConfig(), grid.n_levels * grid.n_features),
        folder / "decoders.pt",
        meta={"note": "random decoders for tests"},
    )
    sections = {
        "transport": {"team": team, **(transport or {})},
        "team": {"n_agents": n_agents, "method": "udon", "seed": 3},
        "map": {"mapper": {"rays_per_step": 128}, "grid": {"log2_table_size": 12}, "decoder": {"path": "decoders.pt"}},
        "consensus": {"primal_steps": 2},
        "checkpoint": {"dir": "checkpoints", "every_rounds": every},
        "daemon": {
            "threads": 1,
            "round_period_s": period,
            "status_period_s": 0.2,
            "log_period_s": 0.5,
            "snapshot_every_rounds": 2,
        },
        "datasets": {"tiny": {"kind": "synthetic-room", "n_frames": 30, "width": 64, "height": 48}},
    }
    return Path(write_team_file(folder, {**sections, **(extra or {})}, key=False).file)


def start_agent(kids: Children, config: Path, agent: int, listen: str, *connect: str, extra: tuple[str, ...] = ()):
    """Spawn `udon-agent --id AGENT -d tiny --log-json` (its output goes to <logdir>/agent<AGENT>.log)."""
    args = [
        "--id",
        str(agent),
        "--dataset",
        "tiny",
        "--config",
        str(config),
        "--listen",
        listen,
        "--log-json",
        "--duration",
        "150",
    ]  # a hard upper bound on its life, whatever happens to the test
    for ep in connect:
        args += ["--connect", ep]
    return kids.start(f"agent{agent}", "agent_cli.py", *args, *extra)


def events(kids: Children, agent: int, name: str) -> list[dict]:
    """The JSON events named ``name`` in agent ``agent``'s log so far."""
    return read_events(kids.logdir / f"agent{agent}.log", name)


class StatusWatcher:
    """The test's observer on the team network: liveliness and the agents' signed status messages."""

    def __init__(self, team: str, port: int, transport: TransportConfig | None = None):
        """``transport``: the team's keys (a key folder, encryption); None: shared mode with KEY."""
        if transport is None:
            seal, keyring = TeamSeal(KEY.encode()), None
        else:
            seal, keyring = transport.team_seal(), transport.keyring(WATCHER_ID, sign=False)
        self.bus = ZenohBus(
            TransportConfig(team=team, listen=(endpoint(port),)), None, receive=("status",), seal=seal
        ).open()
        self.codec = Codec(CodecConfig(team=team), KEY.encode(), WATCHER_ID, keyring=keyring)
        self.status: dict[int, dict] = {}

    def poll(self, timeout: float) -> None:
        self.bus.wait(timeout)
        for item in self.bus.poll():
            try:
                self.status[item.sender] = self.codec.decode_control(
                    item.payload, sender=item.sender, kind="status"
                ).body
            except Rejected:
                pass

    def get(self, agent: int, key: str, default=None):
        return self.status.get(agent, {}).get(key, default)

    def round(self, agent: int) -> int:
        return self.get(agent, "round", -1)

    def applied(self, agent: int, peer: int | None = None) -> int:
        """Maps agent ``agent`` applied from ``peer`` (None: from everyone)."""
        got = self.get(agent, "maps_applied", {})
        return sum(got.values()) if peer is None else got.get(str(peer), 0)

    def edge(self, src: int, dst: int) -> dict:
        """Agent ``src``'s figures of its edge to ``dst`` (``edges_out`` of its status; {} before the first)."""
        return next((e for e in self.get(src, "edges_out", []) if e["dst"] == dst), {})

    def forget(self, agent: int) -> None:
        self.status.pop(agent, None)

    def close(self) -> None:
        self.bus.close()
