"""Agent checkpoints: one file per agent, written atomically, read back whole (resume) or map-only (collector).

File ``<checkpoint_dir>/agent_<id>.ckpt``: ``torch.save`` of a dict whose TOP-LEVEL keys any reader can rely on
without knowing the rest (:data:`HEADER_KEYS`)::

    format "udon-agent-checkpoint", version 2, agent_id, team, method, dataset, round, frames_mapped,
    written_at (unix time), theta (float32 [P, F] cpu), counters (int32 [P, F] cpu), config (plain dict)

followed by the daemon's own keys ("agent": ConsensusAgent.state_dict(), "protocol": codec / receiver state,
"cursor": frames consumed, ...). Version 2 stores each peer's map once, in the receiver's state as lattice codes
(transport/codec/stored.py), where version 1 stored float32 copies beside the agent's; both are read.

Writes go to a temporary file in the same folder, are fsync'ed and renamed over the old file (then the folder is
fsync'ed), so a crash at any moment leaves either the old or the new checkpoint, never a torn one. Reads use
``weights_only`` unpickling (tensors and plain values only).
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from udon_mesh.errors import CheckpointError

FORMAT = "udon-agent-checkpoint"
VERSION = 2
READABLE = (1, 2)  # versions this code resumes from (the header is the same in both)
HEADER_KEYS: dict[str, type | tuple[type, ...]] = {  # top-level key -> type every checkpoint carries
    "format": str,
    "version": int,
    "agent_id": int,
    "team": str,
    "method": str,
    "dataset": str,
    "round": int,
    "frames_mapped": int,
    "written_at": (int, float),
    "theta": torch.Tensor,
    "counters": torch.Tensor,
    "config": dict,
}
ZIP_MAGIC = b"PK\x03\x04"  # torch.save writes a zip archive
EXPECTABLE = ("agent_id", "team", "method", "dataset", "shape")  # keys load_checkpoint(expect=...) compares


@dataclass(frozen=True)
class CheckpointMap:
    """What a checkpoint says about the map, for readers that do not resume (udon-collect)."""

    agent_id: int
    team: str
    method: str  # consensus method, one of udon_mesh.consensus.factory.METHODS
    dataset: str  # dataset name as given to udon-agent --dataset
    round: int  # consensus rounds completed when it was written
    frames_mapped: int  # frames of the agent's share consumed so far
    written_at: float  # time.time() of the write
    theta: torch.Tensor  # float32 [P, F] cpu, the hash-grid table Theta_i
    counters: torch.Tensor  # int32 [P, F] cpu, the uncertainty counters u_i (Eq. 4)
    config: dict  # plain dict of the map and team config (AgentConfig.describe())


def checkpoint_path(checkpoint_dir: str | Path, agent_id: int) -> Path:
    """``<checkpoint_dir>/agent_<id>.ckpt``."""
    return Path(checkpoint_dir) / f"agent_{int(agent_id)}.ckpt"


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> int:
    """Write ``payload`` atomically (temp + fsync + rename + fsync of the folder); returns the file size.

    ``payload`` must carry :data:`HEADER_KEYS` ("format" and "version" are filled in when absent); ValueError
    otherwise, so that nothing unreadable by the collector is ever written.
    """
    path = Path(path)
    payload = {"format": FORMAT, "version": VERSION, **payload}
    problem = _header_problem(payload)
    if problem:
        raise ValueError(f"refusing to write checkpoint {path}: {problem}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
            size = f.tell()
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)
    return size


def load_checkpoint(path: str | Path, *, expect: dict[str, Any]) -> dict[str, Any]:
    """The whole checkpoint at ``path``, after checking its format, version and header, and that each of
    ``expect`` (keys of :data:`EXPECTABLE`; "shape" is theta's [P, F]) matches. Raises
    :class:`CheckpointError` naming the reason (FileNotFoundError passes through: no checkpoint yet)."""
    bad = sorted(set(expect) - set(EXPECTABLE))
    if bad:
        raise ValueError(f"cannot expect {bad}; expectable keys are {EXPECTABLE}")
    data = _read(Path(path))
    for key, want in expect.items():
        have = tuple(data["theta"].shape) if key == "shape" else data[key]
        want = tuple(want) if key == "shape" else want
        if have != want:
            raise CheckpointError(
                f"checkpoint {path} was written with {key} = {_show(have)}, this agent runs {key} = {_show(want)}"
            )
    return data


def read_checkpoint_map(path: str | Path) -> CheckpointMap:
    """The header of the checkpoint at ``path`` (map, counters, config, progress); CheckpointError if it is
    corrupt or not an agent checkpoint. Loads the file memory-mapped, copying only theta and counters."""
    data = _read(Path(path), mmap=True)
    return CheckpointMap(
        agent_id=data["agent_id"],
        team=data["team"],
        method=data["method"],
        dataset=data["dataset"],
        round=data["round"],
        frames_mapped=data["frames_mapped"],
        written_at=float(data["written_at"]),
        theta=data["theta"].clone(),
        counters=data["counters"].clone(),
        config=data["config"],
    )


def set_aside(path: str | Path) -> Path:
    """Rename a bad checkpoint to ``<name>.corrupt-<unix time>`` (kept for inspection, never read again)."""
    path = Path(path)
    target = path.with_name(f"{path.name}.corrupt-{int(time.time())}")
    n = 1
    while target.exists():
        target = path.with_name(f"{path.name}.corrupt-{int(time.time())}-{n}")
        n += 1
    os.replace(path, target)
    return target


# -- internals ---------------------------------------------------------------------------------------------
def _read(path: Path, *, mmap: bool = False) -> dict[str, Any]:
    with open(path, "rb") as f:  # FileNotFoundError passes through: no checkpoint yet
        magic = f.read(4)
    if magic != ZIP_MAGIC:
        raise CheckpointError(
            f"checkpoint {path} is unreadable (not a torch.save archive: empty, truncated or overwritten)"
        )
    try:
        data = torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
    except FileNotFoundError:
        raise
    except Exception as err:  # torch/zipfile/pickle raise many types on a torn or foreign file
        reason = str(err).strip().splitlines()[0][:200] if str(err).strip() else type(err).__name__
        raise CheckpointError(f"checkpoint {path} is unreadable ({type(err).__name__}: {reason})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        what = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise CheckpointError(f"{path} is not an udon-agent checkpoint (format {what!r}, expected {FORMAT!r})")
    if data.get("version") not in READABLE:
        raise CheckpointError(
            f"checkpoint {path} has version {data.get('version')!r}; this udon-agent reads "
            f"versions {', '.join(map(str, READABLE))}"
        )
    problem = _header_problem(data)
    if problem:
        raise CheckpointError(f"checkpoint {path} is damaged: {problem}")
    return data


def _header_problem(data: dict[str, Any]) -> str | None:
    """What is wrong with the header keys of ``data`` (None: all fine)."""
    for key, typ in HEADER_KEYS.items():
        if key not in data:
            return f"missing key {key!r}"
        value = data[key]
        if not isinstance(value, typ) or (typ is int and isinstance(value, bool)):
            return f"key {key!r} holds a {type(value).__name__}"
    theta, counters = data["theta"], data["counters"]
    if theta.dtype != torch.float32 or counters.dtype != torch.int32:
        return f"theta must be float32 and counters int32, got {theta.dtype} and {counters.dtype}"
    if theta.dim() != 2 or theta.shape != counters.shape:
        return f"theta {list(theta.shape)} and counters {list(counters.shape)} must be the same [P, F] shape"
    if theta.device.type != "cpu" or counters.device.type != "cpu":
        return "theta and counters must be cpu tensors"
    if not math.isfinite(float(data["written_at"])) or data["round"] < 0 or data["frames_mapped"] < 0:
        return "round, frames_mapped and written_at must be non-negative finite numbers"
    if not bool(torch.isfinite(theta).all()):
        return "theta holds NaN or Inf"
    return None


def _show(value: Any) -> str:
    return str(list(value)) if isinstance(value, tuple) else repr(value)


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return  # some file systems do not open folders; the rename is still atomic
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
