"""Fuzz a live udon-agent over Zenoh with bad messages; prints one JSON object.

Run: ``.venv/bin/python benchmarks/bench_fuzz.py --messages 10000`` (~155 s on 2 cores; --messages 300: ~30 s).

1. A tiny team in a run folder (agents.toml: 33 members, so that maps can come from 32 key senders, a 48 x 36
   synthetic room of 132 frames, 4 per agent, a 4096-entry grid, 64 rays, B = 2, rounds of at least 0.25 s, a team
   key file). A reference ``udon-agent --id 0 --rounds R`` (R: 3 a batch + 60) runs with no peers; at the same
   time (they never see each other: explicit loopback endpoints, multicast off) the same agent runs again with a
   fresh checkpoint folder, connected to this process's raw Zenoh session.
2. This process publishes ``--messages`` bad messages to it: on map/0/<k>, ack/0/<k> and ctl/link/<a>/<b>. Each
   starts from a real message (agent 1's map messages and snapshot, acks, link tables, status) and is truncated,
   bit-flipped, extended, re-signed with a wrong key, replaced by garbage, oversized, or changed and re-signed with
   the team key (forged sender, schema, team, kind, envelope fields, replays and older seq of accepted control
   messages, payload fields, shapes, dtypes, lattice steps, entry counts, zstd frames and bombs, NaN / Inf, index
   order and range, lattice codes). Key senders are ids the agent does not run: 1 (in the team) and 2..32 on map
   keys, so that one round can take one map of each.
3. The messages come from tests/procs/fuzz_messages.py: a shadow of the agent's receiving state (the same codec
   calls as AgentDaemon and Node) gives each its expected reason; a message it would accept is not sent. Pacing:
   a batch has at most one map per key sender (Network keeps only the newest map of each peer) and then waits
   until the agent's status message counts it, so no queue can drop anything (ZenohBus: 32 maps, 1024 acks).
4. Checks, each a field of the JSON: the agent's exit status 0 (``agent_exit``); the final checkpoint's theta and
   counters torch.equal to the reference's (``map_identical``); the agent's last status accounts for every message
   (``every_message_accounted``): ``rejections`` equal the expected ones per (peer, reason)
   (``counted_as_expected``), ``ignored`` the replayed or older link tables (transport.node.BENIGN, sent as a few
   probes), ``malformed_keys`` the probes on keys outside the layout, ``bad_parts`` the map messages cut to 0 bytes
   (a map part carries at least one byte, transport/parts.py, so these never reach the codec).

Exit status 0 when every message was sent, whatever the checks say; 1 when the fuzz could not run to its end (the
agent did not come up, or stopped before the fuzzer: ``agent_stopped_before_the_fuzzer``).
"""

from __future__ import annotations

import json
import queue
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

import torch
import typer
import zenoh

from transport import keys
from transport.codec import REASONS, Codec, Rejected, TeamSeal
from transport.config import TransportConfig
from transport.parts import Part, encode_part
from udon_mesh.agent.checkpoint import CheckpointMap, read_checkpoint_map
from udon_mesh.agent.config import TeamConfig, load_team_config
from udon_mesh.agent.status import read_events
from udon_mesh.agent.team_file import write_team_file
from udon_mesh.cli.common import user_errors
from udon_mesh.cli.options import ConfigOptions, Opt
from udon_mesh.data.registry import open_dataset
from udon_mesh.processes import endpoints, free_ports, signal_group, spawn, udon_agent

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
from procs.fuzz_messages import AGENT, PER_BATCH, STATUS_COUNTS, Forger, Msg  # noqa: E402

TEAM = "fuzz"
ROUNDS_PER_BATCH = 3  # 0.75 s of 0.25 s rounds ([daemon] round_period_s below); a batch took 0.26 s

TEAM_SECTIONS = {
    "transport": {"team": TEAM},
    # 33 members (shared mode: ids 0..32 pass the bus's gate), so that fuzzed maps can come from 32 key senders
    "team": {"n_agents": 33, "method": "udon", "seed": 7},
    "map": {"mapper": {"rays_per_step": 64}, "grid": {"log2_table_size": 12}},
    "consensus": {"primal_steps": 2},
    "codec": {"max_message_bytes": 4194304},  # a dense snapshot of this map is ~1 MB; an oversize message 4 MiB
    "checkpoint": {"every_rounds": 0},  # only the final one
    # rounds of at least 0.25 s: the fuzzer must finish before the agent's rounds do, and beside an agent mapping
    # back to back it made a batch in 19 rounds (1.4 s); the status messages pace the batches
    "daemon": {"threads": 1, "round_period_s": 0.25, "status_period_s": 0.05, "log_period_s": 2.0},
    "datasets": {"tiny": {"kind": "synthetic-room", "n_frames": 132, "width": 48, "height": 36}},  # 4 per agent
    # version bounds that do not depend on the clock (the shadow has none), and no quarantine: every message is read
    "bounds": {"rounds_per_s": 1e-9, "quarantine_after": 0},
}


@dataclass(frozen=True)
class FuzzConfig:
    """One fuzz run."""

    messages: int = 10_000  # bad messages to publish, the probes (old link tables, bad keys) included
    out: Path | None = None  # run folder (agents.toml, key, logs, checkpoints); None: a new temporary one (kept)
    seed: int = 0  # the fuzzer's seed (the agents' seeds are in agents.toml)
    rounds: int | None = None  # agent rounds; None: ROUNDS_PER_BATCH per batch + 60
    probe_every: int = 2  # one probe (old link table or bad key) every this many batches (0: none)
    batch_timeout_s: float = 60.0  # longest wait for the agent to count one batch


OPTIONS = ConfigOptions(
    FuzzConfig,
    {
        "messages": Opt("--messages"),
        "out": Opt("--out"),
        "seed": Opt("--seed"),
        "rounds": Opt("--rounds"),
        "probe_every": Opt("--probe-every"),
    },
)


# -- the wire and the agents ----------------------------------------------------------------------------------------
class Wire:
    """This process's raw Zenoh session on the team's loopback network. It declares no liveliness token, so the
    agent never takes it for a peer; it publishes bad bytes, asks snapshot queries, reads agent 0's status."""

    def __init__(self, team: TeamConfig, key: bytes, listen: str):
        self.team = team.name
        self.session = zenoh.open(TransportConfig(team=self.team, listen=(listen,)).zenoh_config_object())
        self.alive = threading.Event()
        self.status: dict = {}  # the newest status body of agent 0
        self._inbox: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        self._codec = Codec(team.codec, key, 900)  # reads status messages only
        self._seal = TeamSeal(key)  # the fuzzer holds the team key: every payload passes the gate's seal check
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._parts: dict[str, int] = {}  # map key -> the number of the last message sent on it
        self._declared = [
            self.session.declare_subscriber(keys.status(self.team, AGENT), self._on_status),
            self.session.liveliness().declare_subscriber(keys.alive(self.team, AGENT), self._on_alive, history=True),
        ]

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            self._inbox.put(self._seal.open(str(sample.key_expr), sample.payload.to_bytes()))
        except Rejected:
            pass

    def _on_alive(self, sample: zenoh.Sample) -> None:
        (self.alive.set if sample.kind == zenoh.SampleKind.PUT else self.alive.clear)()

    def send(self, msg: Msg) -> None:
        pub = self._pubs.get(msg.key)
        if pub is None:  # reliable and BLOCK: nothing is lost on our side
            pub = self._pubs[msg.key] = self.session.declare_publisher(
                msg.key, reliability=zenoh.Reliability.RELIABLE, congestion_control=zenoh.CongestionControl.BLOCK
            )
        payload = msg.payload
        if msg.channel == "map":  # maps travel in parts (transport/parts.py): each bad message is one whole part
            number = self._parts[msg.key] = self._parts.get(msg.key, 0) + 1
            payload = encode_part(Part(stream=1, message=number, offset=0, total=len(payload), data=payload))
        pub.put(self._seal.seal(msg.key, payload))

    def poll(self, timeout: float) -> None:
        """Wait up to ``timeout`` seconds for status messages; keep the newest."""
        try:
            items = [self._inbox.get(timeout=timeout)]
        except queue.Empty:
            return
        while not self._inbox.empty():
            items.append(self._inbox.get_nowait())
        for data in items:
            try:
                self.status = self._codec.decode_control(data, sender=AGENT, kind="status").body
            except Rejected:
                pass  # older than one already read (status goes with congestion control DROP)

    def counted(self, field: str = "rejections") -> Counter:
        """(peer, reason) -> messages, as the newest status message reports them under ``field``
        (``rejections``: Node.rejections; ``ignored``: Node.ignored)."""
        return Counter(
            {(int(p), r): n for p, reasons in self.status.get(field, {}).items() for r, n in reasons.items()}
        )

    def accounted(self) -> int:
        """Messages the newest status books anywhere: rejected, ignored, on a malformed key or in a bad part."""
        return (
            sum(self.counted().values())
            + sum(self.counted("ignored").values())
            + sum(int(self.status.get(field, 0)) for field in STATUS_COUNTS.values())
        )

    def close(self) -> None:
        for pub in self._pubs.values():
            pub.undeclare()
        for item in reversed(self._declared):
            item.undeclare()
        self.session.close()


class AgentProcess:
    """``udon-agent ARGS`` as its own process group (udon_mesh.processes.spawn), its output in
    ``<folder>/<name>.log``; SIGTERM, then SIGKILL after 15 s, if still running at the end of the block."""

    def __init__(self, folder: Path, name: str, args: list[str]):
        self.log = folder / f"{name}.log"
        self.proc = spawn(udon_agent(*args), self.log, folder)

    def __enter__(self) -> AgentProcess:
        return self

    def __exit__(self, *exc) -> None:
        if self.proc.poll() is None:
            signal_group(self.proc, signal.SIGTERM)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                signal_group(self.proc, signal.SIGKILL)
                self.proc.wait()

    def events(self, name: str) -> list[dict]:
        return read_events(self.log, name)

    def tail(self, n: int = 3000) -> str:
        return self.log.read_text(errors="replace")[-n:]


def free_endpoint() -> str:
    return endpoints(free_ports(1))[0]


def write_team(folder: Path) -> Path:
    return Path(write_team_file(folder, TEAM_SECTIONS).file)


# -- the run --------------------------------------------------------------------------------------------------------
def fuzz_agent(wire: Wire, forger: Forger, agent: AgentProcess, cfg: FuzzConfig) -> dict:
    """Wait for the agent, publish the primers, then the batches, each once the agent counted the one before."""
    deadline = time.monotonic() + 300
    while not (wire.alive.is_set() and wire.status.get("round", 0) >= 1):
        if agent.proc.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"the fuzzed agent did not come up (exit {agent.proc.poll()}):\n{agent.tail()}")
        wire.poll(0.2)
    expected: Counter = Counter()  # (peer, reason) the agent must count
    ignored, labels, channels = Counter(), Counter(), Counter()  # (peer, reason) of old link tables
    for msg in (primers := forger.make_primers()):
        wire.send(msg)
        if msg.outcome.startswith("ignored:"):  # the link-table primer: the agent's own table again
            ignored[(msg.peer, msg.outcome.split(":", 1)[1])] += 1
    plain: Counter = Counter()  # STATUS_COUNTS outcome -> messages: probes on keys outside the layout, empty maps
    sent, batches, stalls, stopped_early = 0, 0, [], False
    began, first_round = time.monotonic(), wire.status["round"]
    for batch in forger.batches(cfg.messages, cfg.probe_every):
        for msg in batch:
            wire.send(msg)
            sent += 1
            labels[f"{msg.channel}:{msg.label}"] += 1
            channels[msg.channel] += 1
            if msg.outcome.startswith("ignored:"):
                ignored[(msg.peer, msg.outcome.split(":", 1)[1])] += 1
            elif msg.outcome in STATUS_COUNTS:
                plain[msg.outcome] += 1
            else:
                expected[(msg.peer, msg.outcome)] += 1
        batches += 1
        want = sum(expected.values()) + sum(ignored.values()) + sum(plain.values())
        limit = time.monotonic() + cfg.batch_timeout_s
        while wire.accounted() < want:
            if agent.proc.poll() is not None:
                stopped_early = True
                break
            if time.monotonic() > limit:
                stalls.append(batches)
                break
            wire.poll(0.1)
        if stopped_early:
            break
    return {
        "sent": sent,
        "expected": expected,
        "ignored": ignored,
        "malformed": plain["malformed"],
        "bad_parts": plain["bad_part"],
        "labels": labels,
        "channels": channels,
        "batches": batches,
        "stalls": stalls,
        "stopped_early": stopped_early,
        "primers": len(primers),
        "primers_ignored": sum(m.outcome.startswith("ignored:") for m in primers),
        "fuzz_s": time.monotonic() - began,
        "agent_rounds": (first_round, wire.status["round"]),
    }


def final_map(checkpoint_dir: Path) -> CheckpointMap | None:
    """The map in agent 0's final checkpoint under ``checkpoint_dir`` (None: it wrote none)."""
    try:
        return read_checkpoint_map(checkpoint_dir / f"agent_{AGENT}.ckpt")
    except FileNotFoundError:
        return None


def by_reason(counts: Counter) -> dict[str, int]:
    out: Counter = Counter()
    for (_, reason), n in counts.items():
        out[reason] += n
    return dict(sorted(out.items()))


def run(cfg: FuzzConfig) -> dict:
    """Reference run and fuzzed run of agent 0 (concurrently: they never meet), then the checks (module doc)."""
    began = time.monotonic()
    folder = Path(cfg.out) if cfg.out else Path(tempfile.mkdtemp(prefix="bench_fuzz_"))
    folder.mkdir(parents=True, exist_ok=True)
    team = load_team_config(write_team(folder))
    n_batches = -(-cfg.messages // sum(PER_BATCH.values()))
    rounds = cfg.rounds or ROUNDS_PER_BATCH * n_batches + 60
    wire, fuzzed, stats = fuzz_run(cfg, folder, team, rounds)
    return {**checks(wire, stats, folder), **details(began, stats, fuzzed, folder)}


def fuzz_run(cfg: FuzzConfig, folder: Path, team: TeamConfig, rounds: int) -> tuple[Wire, AgentProcess, dict]:
    """Both agents for ``rounds`` rounds, the fuzzed one under the bad messages; (the wire, with the fuzzed agent's
    last status, the fuzzed agent, the fuzzer's counts with both agents' exit statuses and the rounds)."""
    key = team.transport.team_key()
    lifetime = 120 + rounds  # --duration (s): a hard bound on each agent's life (a round takes ~0.05 s)
    wire_ep = free_endpoint()
    common = [
        "--id",
        str(AGENT),
        "--dataset",
        "tiny",
        "--config",
        str(team.file),
        "--rounds",
        str(rounds),
        "--log-json",
        "--duration",
        str(lifetime),
    ]
    with ExitStack() as stack:  # the agents are stopped and the session closed, whatever happens
        wire = Wire(team, key, wire_ep)
        stack.callback(wire.close)
        ref = stack.enter_context(
            AgentProcess(
                folder,
                "reference",
                common + ["--listen", free_endpoint(), "--checkpoint-dir", str(folder / "reference")],
            )
        )
        fuzzed = stack.enter_context(
            AgentProcess(
                folder,
                "fuzzed",
                common
                + ["--listen", free_endpoint(), "--connect", wire_ep, "--checkpoint-dir", str(folder / "fuzzed")],
            )
        )
        dataset = open_dataset("tiny", config_path=team.file)
        forger = Forger(team, key, team.initial_map(dataset.bounds), cfg.seed)
        stats = fuzz_agent(wire, forger, fuzzed, cfg)
        deadline = time.monotonic() + lifetime
        while fuzzed.proc.poll() is None and time.monotonic() < deadline:
            wire.poll(0.2)  # its last status (sent as it stops) has the final counters
        wire.poll(1.0)
        stats["agent_exit"] = fuzzed.proc.poll()
        stats["reference_exit"] = ref.proc.wait(timeout=max(1.0, deadline - time.monotonic()))
        stats["made_but_not_sent"] = dict(sorted(forger.filtered.items()))
        stats["rounds"] = rounds
    return wire, fuzzed, stats


def checks(wire: Wire, stats: dict, folder: Path) -> dict:
    """What the agent's last status counted against what the fuzzer sent, and its final map against the
    reference's."""
    counted = wire.counted()
    ref_map, fuz_map = (final_map(folder / run_name) for run_name in ("reference", "fuzzed"))
    identical = (
        ref_map is not None
        and fuz_map is not None
        and ref_map.round == fuz_map.round
        and torch.equal(ref_map.theta, fuz_map.theta)
        and torch.equal(ref_map.counters, fuz_map.counters)
    )
    ignored, malformed = wire.counted("ignored"), int(wire.status.get("malformed_keys", 0))
    bad_parts = int(wire.status.get("bad_parts", 0))
    # queue drops: maps replaced by a newer one of the same peer before the agent took them (Network.superseded)
    # and items a full ZenohBus queue let go (status "queue_overflow")
    dropped = int(wire.status.get("maps_superseded", 0)) + sum(wire.status.get("queue_overflow", {}).values())
    rejected = sum(counted.values())
    return {
        "sent": stats["sent"],
        "rejected": rejected,
        "ignored": sum(ignored.values()),
        "malformed_keys": malformed,
        "bad_parts": bad_parts,
        "dropped_by_queue": dropped,
        "every_message_accounted": (
            rejected + sum(ignored.values()) + malformed + bad_parts + dropped
            == stats["sent"] + stats["primers_ignored"]
        ),
        "counted_as_expected": counted == stats["expected"],
        "ignored_as_expected": ignored == stats["ignored"],
        "malformed_as_expected": malformed == stats["malformed"],
        "bad_parts_as_expected": bad_parts == stats["bad_parts"],
        "count_mismatches": {
            f"{p}/{r}": counted[(p, r)] - stats["expected"][(p, r)]  # peer/reason: counted - expected
            for p, r in sorted(set(counted) | set(stats["expected"]))
            if counted[(p, r)] != stats["expected"][(p, r)]
        },
        "by_reason": by_reason(counted),
        "expected_by_reason": by_reason(stats["expected"]),
        "reasons_never_seen": sorted(set(REASONS) - set(by_reason(counted))),
        "map_identical": identical,
        "agent_exit": stats["agent_exit"],
        "reference_exit": stats["reference_exit"],
        "rounds": stats["rounds"],
        "final_round": {"reference": ref_map and ref_map.round, "fuzzed": fuz_map and fuz_map.round},
    }


def details(began: float, stats: dict, fuzzed: AgentProcess, folder: Path) -> dict:
    """How the run went: times, batches, what was sent by channel and mutation, the agent's log."""
    return {
        "wall_s": round(time.monotonic() - began, 1),
        "fuzz_s": round(stats["fuzz_s"], 1),
        "batches": stats["batches"],
        "agent_rounds_while_fuzzing": stats["agent_rounds"][1] - stats["agent_rounds"][0],
        "stalled_batches": stats["stalls"],
        "agent_stopped_before_the_fuzzer": stats["stopped_early"],
        "primers_accepted": stats["primers"],
        "sent_by_channel": dict(sorted(stats["channels"].items())),
        "sent_by_mutation": dict(sorted(stats["labels"].items())),
        "made_but_not_sent": stats["made_but_not_sent"],
        "agent_log": {
            "rejected_events": sorted({e["reason"] for e in fuzzed.events("rejected")}),
            "stop": [e.get("reason") for e in fuzzed.events("stop")],
            "traceback": "Traceback" in fuzzed.log.read_text(errors="replace"),
        },
        "run_folder": str(folder),
    }


@OPTIONS.command
def main(cfg: FuzzConfig) -> None:
    """Fuzz a live udon-agent over Zenoh with bad messages (module doc)."""
    torch.set_num_threads(1)  # the agents have the cores
    try:
        res = run(cfg)
    except RuntimeError as err:  # the fuzzed agent did not come up
        raise SystemExit(f"bench_fuzz: {err}") from None
    print(json.dumps({"command": " ".join(["python", *sys.argv]), **res}, indent=2))
    if res["agent_stopped_before_the_fuzzer"]:
        raise SystemExit(f"bench_fuzz: the agent stopped (exit {res['agent_exit']}) before every message was sent")


if __name__ == "__main__":
    typer.run(user_errors(main))
