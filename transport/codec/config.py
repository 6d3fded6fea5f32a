"""The codec's typed configuration and the team key it signs with."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

from transport.codec.identity import read_private
from udon_common.errors import ConfigError

SCHEMA_VERSIONS = (5,)  # envelope schema versions this codec speaks (docs/wire-format.md)
QUANTIZE_MODES = ("none", "fp16", "lattice")
MAX_LATTICE_CODE = 2**21  # |theta - theta0| / lattice_step beyond this cannot be sent on the lattice (wire-format.md)
MIN_KEY_BYTES = 16  # HMAC-SHA256 keys shorter than this are refused (RFC 2104 advises >= the 32-byte output)

PENDING_ENTRY_BYTES = 12  # an unacknowledged entry as the sender keeps it: uint32 index, value code, counter code


@dataclass(frozen=True)
class CodecConfig:
    """How one team encodes its messages; every agent of a team must use the same values."""

    team: str = "udon"  # team name, in every envelope; messages of other teams are rejected
    schema_version: int = 5  # envelope schema written (and the only one read); see SCHEMA_VERSIONS
    # map values on the wire: "lattice" (theta rounded to Theta_initial + lattice_step x integer: error <=
    # lattice_step / 2, never accumulating), "fp16" (float16 of theta - Theta_initial) or "none" (exact float32)
    quantize: str = "lattice"
    lattice_step: float = 0.2  # lattice theta spacing (docs/results.md: the completion it costs)
    counter_step: int = 32  # lattice mode: counters sent as multiples of this (error <= counter_step / 2)
    # longest accepted message (a full float32 snapshot of a dense 1.9M x 2 map compresses to ~13 MB)
    max_message_bytes: int = 32 * 2**20
    max_decompressed_bytes: int = 64 * 2**20  # longest accepted decompressed payload (a dense map needs <= ~40 MB)
    # longest accepted control message (ack, status, link table): a table of 4096 edges is ~0.5 MB, a status ~50 kB
    max_control_bytes: int = 2**20
    zstd_level: int = 1  # same ratio as level 3 on the byte-planed sections (bench_codec), about twice as fast
    pending_versions: int = 64  # per peer, unacknowledged messages kept to learn from its acks (older: re-sent)
    # ... as long as they hold at most this many maps' worth of entries (PENDING_ENTRY_BYTES each): memory per peer
    pending_maps: float = 2.0

    def pending_cap(self, elements: int) -> int:
        """Bytes a sender keeps of unacknowledged messages per peer, for a map of ``elements`` (P * F) values."""
        return int(self.pending_maps * elements * PENDING_ENTRY_BYTES)

    def __post_init__(self) -> None:
        if not self.team or not self.team.isascii() or "/" in self.team:
            raise ValueError(f"team must be a non-empty ASCII name without '/', got {self.team!r}")
        if self.schema_version not in SCHEMA_VERSIONS:
            raise ValueError(f"schema_version {self.schema_version} is unknown; this codec speaks {SCHEMA_VERSIONS}")
        if self.quantize not in QUANTIZE_MODES:
            raise ValueError(f"quantize must be one of {QUANTIZE_MODES}, got {self.quantize!r}")
        if not (math.isfinite(self.lattice_step) and 2**-60 <= self.lattice_step <= 1.0):
            raise ValueError(f"lattice_step must be a finite number in [2**-60, 1], got {self.lattice_step}")
        if not 1 <= self.counter_step <= 2**20:
            raise ValueError(f"counter_step must be in [1, 2**20], got {self.counter_step}")
        if min(self.max_message_bytes, self.max_decompressed_bytes, self.max_control_bytes) < 1024:
            raise ValueError("max_message_bytes, max_decompressed_bytes and max_control_bytes must be at least 1024")
        if not 1 <= self.zstd_level <= 19:  # 20..22 need windows beyond what receivers accept
            raise ValueError(f"zstd_level must be in 1..19, got {self.zstd_level}")
        if not 1 <= self.pending_versions <= 64:
            raise ValueError(f"pending_versions must be in 1..64, got {self.pending_versions}")
        if not (math.isfinite(self.pending_maps) and self.pending_maps >= 0):
            raise ValueError(f"pending_maps must be a finite number >= 0, got {self.pending_maps}")


def load_team_key(key_file: str | None, key_env: str | None) -> bytes:
    """The team key (the seal of every Zenoh payload, docs/security.md): the bytes of ``key_file``, or of environment variable ``key_env`` (UTF-8).

    Exactly one source must be named (agents.toml ``key_file`` / ``key_env``). Leading and trailing ASCII
    whitespace is stripped; at least 16 bytes must remain. A file must be private (mode 0600; ``udon keys init``
    writes one), else ConfigError saying how to fix its mode.
    """
    if key_file and key_env:
        raise ConfigError(
            f"both a team key file ({key_file!r}) and a variable ({key_env!r}) are named; keep only one in agents.toml"
        )
    if key_file:
        path = Path(key_file).expanduser()
        key = read_private(path, "team key file", "create it with `udon keys init` or fix transport.key_file").strip()
        where = f"team key file {str(path)!r}"
    elif key_env:
        value = os.environ.get(key_env)
        if value is None:
            raise ConfigError(f"environment variable {key_env!r} (transport.key_env) is not set; export the team key")
        key = value.encode("utf-8").strip()
        where = f"environment variable {key_env!r}"
    else:
        raise ConfigError(
            "no team key: set transport.keys (a folder made by `udon keys init`), transport.key_file or "
            "transport.key_env in agents.toml; every agent of the team needs the same key"
        )
    if len(key) < MIN_KEY_BYTES:
        raise ConfigError(
            f"{where} holds {len(key)} bytes; a team key needs at least {MIN_KEY_BYTES} "
            "(`udon keys init` writes one of 32 random bytes)"
        )
    return key
