"""agents.toml parsing into the team config (udon_mesh/agent/config.py) and the checkpoint format (checkpoint.py)."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import pytest
import torch

from udon_mesh.agent.checkpoint import (
    FORMAT,
    VERSION,
    CheckpointMap,
    checkpoint_path,
    load_checkpoint,
    read_checkpoint_map,
    save_checkpoint,
    set_aside,
)
from udon_mesh.agent.config import TeamConfig, daemon_config, load_team_config
from udon_mesh.config import MapConfig
from udon_mesh.errors import CheckpointError, ConfigError

REPO = Path(__file__).resolve().parents[1]

FULL = """\
[team]
name = "lab"
n_agents = 4
method = "ramen"
seed = 7
split = { mode = "chunks", stride = 2 }

[map.mapper]
rays_per_step = 512
lr = 0.005

[map.decoder]
path = "models/decoders.pt"

[map.grid]
log2_table_size = 14

[consensus]
primal_steps = 4
rho = 2e-4

[codec]
quantize = "fp16"

[checkpoint]
dir = "ckpt"
every_rounds = 10

[daemon]
threads = 1
round_period_s = 0.5
rounds = 300

[[agents]]
id = 0
listen = ["tcp/0.0.0.0:7447"]

[[agents]]
id = 2
connect = ["tcp/192.168.1.11:7447"]
device = "cuda:0"
frame_rate = 5.0

[links]
default = { success = 0.5 }

[datasets.tiny]
kind = "synthetic-room"
n_frames = 30
"""


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "agents.toml"
    path.write_text(text)
    return path


# -- config ------------------------------------------------------------------------------------------------------
def test_full_file_parses_into_typed_sections(tmp_path):
    cfg = load_team_config(write(tmp_path, FULL))
    assert cfg.name == "lab" and cfg.transport.team == "lab" and cfg.codec.team == "lab"
    assert (cfg.team.n_agents, cfg.team.method, cfg.team.seed, cfg.team.split.stride) == (4, "ramen", 7, 2)
    assert cfg.codec.quantize == "fp16" and cfg.links.default.success == 0.5
    assert cfg.checkpoint_dir() == tmp_path / "ckpt" and cfg.checkpoint.every_rounds == 10
    assert cfg.map.decoder.path == str(tmp_path / "models" / "decoders.pt")
    assert cfg.datasets["tiny"].n_frames == 30
    m = cfg.map_config(2, "cuda:0")
    assert (m.mapper.rays_per_step, m.mapper.lr, m.mapper.seed, m.mapper.device) == (512, 0.005, 7002, "cuda:0")
    assert m.grid.log2_table_size == 14 and m.decoder.path == cfg.map.decoder.path
    c = cfg.consensus_config()
    assert (c.rho, c.primal_steps) == (2e-4, 4) and c.weight_bounds == pytest.approx((2e-7, 2e-4))
    assert cfg.entry(2).frame_rate == 5.0 and cfg.entry(1).device == "cpu"  # agent 1 has no entry: defaults
    desc = cfg.describe(2)
    assert desc["team"]["name"] == "lab" and desc["map"]["grid"]["log2_table_size"] == 14


def test_defaults_without_a_file_match_the_map_and_consensus_defaults():
    cfg = load_team_config(None)
    assert cfg == TeamConfig()
    base = MapConfig()
    m = cfg.map_config(1)
    assert m.grid == base.grid and m.mapper.rays_per_step == base.mapper.rays_per_step and m.mapper.seed == 1
    assert cfg.consensus_config().rho == 1e-4 and cfg.consensus_config().primal_steps == 10
    assert cfg.checkpoint_dir() == Path("runs/udon/checkpoints")


def test_the_repository_agents_toml_and_its_team_example_parse(tmp_path):
    cfg = load_team_config(REPO / "agents.toml")
    assert "synthetic-room" in cfg.datasets
    team_part = (REPO / "agents.toml").read_text().split("# The team (udon-agent")[1]
    example = [line[4:] for line in team_part.splitlines() if line.startswith("#   ")]
    cfg = load_team_config(write(tmp_path, "\n".join(example) + "\n"))
    assert cfg.name == "lab" and cfg.entry(0).frame_rate == 5.0 and cfg.map.grid.log2_table_size == 16


def test_daemon_config_command_line_beats_agents_toml(tmp_path):
    cfg = load_team_config(write(tmp_path, FULL))
    d = daemon_config(cfg, 2, "tiny")
    assert d.transport.connect == ("tcp/192.168.1.11:7447",) and d.device == "cuda:0" and d.frame_rate == 5.0
    assert d.rounds == 300 and d.checkpoint_path == tmp_path / "ckpt" / "agent_2.ckpt"
    d = daemon_config(
        cfg,
        2,
        "tiny",
        listen=["tcp/127.0.0.1:9000"],
        connect=["tcp/127.0.0.1:9001"],
        device="cpu",
        frame_rate=1.0,
        rounds=5,
        checkpoint_dir="elsewhere",
    )
    assert d.transport.listen == ("tcp/127.0.0.1:9000",) and d.transport.connect == ("tcp/127.0.0.1:9001",)
    assert (d.device, d.frame_rate, d.rounds, d.checkpoint_path) == ("cpu", 1.0, 5, Path("elsewhere/agent_2.ckpt"))
    assert daemon_config(cfg, 0, "tiny").transport.listen == ("tcp/0.0.0.0:7447",)
    with pytest.raises(ConfigError, match=r"agent id 4 is out of range: the team has 4 agents \(ids 0..3"):
        daemon_config(cfg, 4, "tiny")
    with pytest.raises(ConfigError, match="device 'gpu' is not supported"):
        daemon_config(cfg, 1, "tiny", device="gpu")


@pytest.mark.parametrize(
    "text, match",
    [
        ("[mappnig]\n", r"unknown section \[mappnig\]"),
        ("[team]\nn_agent = 3\n", r"unknown key 'team.n_agent'; known keys are: method, n_agents"),
        ('[team]\nmethod = "admm"\n', r"'team': unknown method 'admm'; choose one of: udon"),
        ('[team]\nn_agents = "3"\n', r"'team.n_agents' must be an integer"),
        ('[team]\nname = "a/b"\n', r"team name 'a/b' must be 1-64 letters"),
        ("[consensus]\nrho = -1.0\n", r"'consensus': rho must be a positive finite number"),
        ("[consensus]\nprimal_steps = 1.5\n", r"'consensus.primal_steps' must be an integer"),
        ("[map.grid]\nlog2_table_sise = 12\n", r"unknown key 'map.grid.log2_table_sise'"),
        ("[map.mapper]\nlr = 0.0\n", r"'map.mapper': lr must be > 0"),
        ("[map.mapper]\nseed = 3\n", r"'map.mapper.seed' is not a setting of the file: the ray seed is team.seed"),
        ("[mapping]\nrho = 1e-4\n", r"\[mapping\] is now \[map.mapper\]"),
        ('[codec]\nteam = "x"\n', r"'codec.team' is not a setting"),
        ('[codec]\nquantize = "int8"\n', r"'codec': quantize must be one of"),
        ("[checkpoint]\nevery_rounds = -1\n", r"'checkpoint': every_rounds must be >= 0"),
        ("[daemon]\nthreads = 0\n", r"'daemon': threads must be >= 1"),
        ("agents = 3\n", r"'agents' must be an array of tables"),
        ("[[agents]]\nlisten = []\n", r"'agents\[0\]'.*id"),
        ('[[agents]]\nid = 1\ndevice = "tpu"\n', r"'agents\[0\]': device 'tpu' is not supported"),
        ("[[agents]]\nid = 1\n[[agents]]\nid = 1\n", r"'agents\[1\].id' = 1 appears twice"),
        ("[[agents]]\nid = 5\n", r"'agents\[0\].id' = 5 is out of range for team.n_agents = 3"),
        ("[[agents]]\nid = 0\nframe_rate = 0.0\n", r"frame_rate must be > 0"),
        ('[team]\nname = "a"\n[transport]\nteam = "b"\n', r"team.name = 'a' but transport.team = 'b'"),
        ('[transport]\nmode = "router"\n', r"'transport': mode must be 'peer' or 'client'"),
        ("[links]\ndefault = { success = 2.0 }\n", r"success must be a probability"),
        ('[datasets.x]\nkind = "replica"\n', r"'datasets.x': kind = 'replica' needs `path`"),
        ("[team\n", r"is not valid TOML"),
    ],
)
def test_mistakes_name_the_key_and_the_file(tmp_path, text, match):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError, match=match) as err:
        load_team_config(path)
    assert str(path) in str(err.value)


def test_team_name_alone_names_the_transport_team(tmp_path):
    cfg = load_team_config(write(tmp_path, '[team]\nname = "alpha"\n[transport]\nconnect = ["tcp/127.0.0.1:1"]\n'))
    assert cfg.transport.team == "alpha" and cfg.checkpoint_dir() == Path("runs/alpha/checkpoints")
    assert load_team_config(write(tmp_path, '[transport]\nteam = "beta"\n')).name == "beta"


def test_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_team_config(tmp_path / "nope.toml")


# -- checkpoint format -------------------------------------------------------------------------------------------
def header(**over) -> dict:
    theta = torch.randn(64, 2)
    base = dict(
        agent_id=2,
        team="lab",
        method="udon",
        dataset="tiny",
        round=40,
        frames_mapped=12,
        written_at=time.time(),
        theta=theta,
        counters=torch.arange(128, dtype=torch.int32).reshape(64, 2),
        config={"map": {"grid": {"log2_table_size": 12}}, "betas": (0.9, 0.99)},
    )
    return {**base, **over}


def test_checkpoint_round_trip_and_map_view(tmp_path):
    path = checkpoint_path(tmp_path / "ck", 2)
    assert path == tmp_path / "ck" / "agent_2.ckpt"
    payload = header(agent={"round": 40, "duals": {1: torch.ones(64, 2)}}, codec={"seq": 5})
    size = save_checkpoint(path, payload)
    assert size == path.stat().st_size and not list(path.parent.glob(".*tmp*"))  # no temporary file left
    data = load_checkpoint(
        path, expect={"agent_id": 2, "team": "lab", "method": "udon", "dataset": "tiny", "shape": (64, 2)}
    )
    assert data["format"] == FORMAT and data["version"] == VERSION
    assert torch.equal(data["theta"], payload["theta"]) and torch.equal(data["agent"]["duals"][1], torch.ones(64, 2))
    view = read_checkpoint_map(path)
    assert isinstance(view, CheckpointMap)
    assert (view.agent_id, view.team, view.method, view.dataset, view.round, view.frames_mapped) == (
        2,
        "lab",
        "udon",
        "tiny",
        40,
        12,
    )
    assert torch.equal(view.theta, payload["theta"]) and view.counters.dtype == torch.int32
    assert view.config["betas"] == (0.9, 0.99) and view.written_at == payload["written_at"]


@pytest.mark.parametrize(
    "key, value", [("agent_id", 3), ("team", "other"), ("method", "ramen"), ("dataset", "room1"), ("shape", (65, 2))]
)
def test_checkpoint_mismatch_is_named(tmp_path, key, value):
    path = tmp_path / "agent_2.ckpt"
    save_checkpoint(path, header())
    with pytest.raises(CheckpointError, match=f"written with {key} = .* this agent runs {key} = "):
        load_checkpoint(path, expect={key: value})


def test_damaged_or_foreign_checkpoints_are_refused(tmp_path):
    path = tmp_path / "agent_2.ckpt"
    with pytest.raises(FileNotFoundError):
        load_checkpoint(path, expect={})
    path.write_bytes(b"")
    with pytest.raises(CheckpointError, match="not a torch.save archive"):
        read_checkpoint_map(path)
    save_checkpoint(path, header())
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])  # torn write (what rename prevents)
    with pytest.raises(CheckpointError, match="unreadable"):
        load_checkpoint(path, expect={})
    torch.save({"format": "udon-decoders"}, path)
    with pytest.raises(CheckpointError, match="not an udon-agent checkpoint"):
        read_checkpoint_map(path)
    torch.save({**header(), "format": FORMAT, "version": VERSION + 1}, path)
    with pytest.raises(CheckpointError, match=f"version {VERSION + 1}"):
        read_checkpoint_map(path)
    torch.save({**header(counters=torch.zeros(64, 2)), "format": FORMAT, "version": VERSION}, path)
    with pytest.raises(CheckpointError, match="damaged: theta must be float32 and counters int32"):
        read_checkpoint_map(path)
    aside = set_aside(path)
    assert not path.exists() and aside.name.startswith("agent_2.ckpt.corrupt-")


def test_save_refuses_what_the_collector_could_not_read(tmp_path):
    for broken in (
        header(round="40"),
        {k: v for k, v in header().items() if k != "config"},
        header(theta=torch.full((64, 2), float("nan"))),
    ):
        with pytest.raises(ValueError, match="refusing to write checkpoint"):
            save_checkpoint(tmp_path / "agent_2.ckpt", broken)
    assert not list(tmp_path.iterdir())


def test_docs_agents_toml_is_generated_from_the_config_dataclasses():
    """docs/agents-toml.md is what `python -m udon_mesh.agent.reference` prints (docs true to the code), and every
    key a section accepts has a row."""
    from udon_mesh.agent.reference import SECTIONS, reference

    doc = (REPO / "docs" / "agents-toml.md").read_text()
    assert doc == reference(), "regenerate it: python -m udon_mesh.agent.reference > docs/agents-toml.md"
    for _, cls, hidden in SECTIONS:
        missing = [f.name for f in dataclasses.fields(cls) if f.name not in hidden and f"| `{f.name}` |" not in doc]
        assert not missing, f"{cls.__name__} keys missing from docs/agents-toml.md: {missing}"


def test_every_key_of_agents_toml_has_a_one_line_doc():
    """Each field's doc is the comment at the end of its line (udon_common.conf.field_docs); a default the formatter
    wrapped onto its own line loses it, and the reference would show an empty cell."""
    from udon_common.conf import field_docs
    from udon_mesh.agent.reference import SECTIONS

    undocumented = [
        f"{table} {f.name}"
        for table, cls, hidden in SECTIONS
        for f in dataclasses.fields(cls)
        if f.name not in hidden and not field_docs(cls).get(f.name)
    ]
    assert not undocumented, undocumented
