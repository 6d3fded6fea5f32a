"""Transport configuration (the ``[transport]`` table of agents.toml) and the Zenoh config built from it."""

from __future__ import annotations

import dataclasses
import json
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import zenoh

from transport import keys
from transport.codec import Keyring, TeamSeal, load_team_key
from transport.codec.identity import TEAM_KEY_FILE
from transport.link import LinkTable, parse_size
from transport.parts import PartConfig
from udon_common.conf import parse_dataclass
from udon_common.errors import ConfigError

DEFAULT_LISTEN = "tcp/127.0.0.1:0"  # loopback, any free port: nothing leaves the machine unless configured


@dataclass(frozen=True)
class TransportConfig:
    """How an agent (or udon-link) joins its team's Zenoh network."""

    team: str = "udon"  # team name; every key starts with udon/<team>/ (letters, digits, '-', '_')
    mode: str = "peer"  # "peer" (agents talk directly, no server) or "client" (through a Zenoh router)
    listen: tuple[str, ...] = ()  # endpoints to listen on, e.g. "tcp/0.0.0.0:7447"; () = tcp/127.0.0.1:0
    connect: tuple[str, ...] = ()  # endpoints of other agents or routers, e.g. "tcp/192.168.1.12:7447"
    multicast_scouting: bool = False  # UDP multicast discovery on the LAN (off: explicit endpoints only)
    gossip: bool = True  # peers tell each other the endpoints they know (one connect endpoint is enough)
    zenoh_config: str | None = None  # JSON5 Zenoh config merged first (TLS, user/password, routers, ...)
    # folder written by `udon keys init`: team.key, roster.toml and this robot's agent_<id>.key (udon-link:
    # operator.key). Unset: shared mode, every robot's key derived from the team key (docs/security.md)
    keys: str | None = None
    key_file: str | None = None  # file holding the team key (default with `keys`: <keys>/team.key)
    key_env: str = "UDON_TEAM_KEY"  # environment variable holding the team key when neither is set
    # seal every Zenoh payload with ChaCha20-Poly1305 under the team key instead of HMAC-SHA256: nobody without the
    # team key reads maps, snapshots, statuses or link tables (docs/security.md); every member must agree
    encrypt: bool = False
    # Zenoh's shared-memory transport between processes of one machine. Off: every byte crosses the network stack
    # (TCP), as between robots, so local tests and benchmarks measure what a radio carries (docs/network.md)
    shared_memory: bool = False
    # seconds without hearing a peer after which Zenoh closes its link and its liveliness token goes (departure
    # detection of a peer that vanished without closing its sockets); keep-alives go every lease_s / 4.
    # Zenoh's default is 10 s; measured departures with 5 s: docs/network.md
    lease_s: float = 5.0
    part_bytes: int = PartConfig.part_bytes  # map messages travel in parts of this many bytes (transport/parts.py)
    target_delay_s: float = PartConfig.target_delay_s  # queueing delay each edge's send window aims at (LEDBAT)
    # bytes per map message on every edge, e.g. "64kB", the most useful entries first (per edge: [links] budget_bytes);
    # unset: 80 % of what the edge's declared rate carries in a round, else unlimited until the edge falls behind,
    # then 80 % of the rate its receiver confirms (docs/network.md, "Map budget")
    map_budget: str | None = None

    def __post_init__(self) -> None:
        keys.check_team(self.team)
        if self.map_budget is not None:
            try:
                parse_size(self.map_budget)
            except ConfigError as err:
                raise ValueError(f"map_budget: {err}") from None
        if self.mode not in ("peer", "client"):
            raise ValueError(f"mode must be 'peer' or 'client', got {self.mode!r}")
        if self.mode == "client" and not self.connect and self.zenoh_config is None:
            raise ValueError("mode 'client' needs the router's endpoint in 'connect' (or a zenoh_config file)")
        if not 1.0 <= self.lease_s <= 600.0:
            raise ValueError(f"lease_s must be in [1, 600] seconds, got {self.lease_s}")
        self.parts()  # the part settings are checked there

    def parts(self) -> PartConfig:
        """How map messages are cut into parts and paced (transport.parts)."""
        return PartConfig(part_bytes=self.part_bytes, target_delay_s=self.target_delay_s)

    @property
    def map_budget_bytes(self) -> int | None:
        """``map_budget`` in bytes (None: unset)."""
        return None if self.map_budget is None else parse_size(self.map_budget)

    def with_endpoints(
        self, listen: Sequence[str] | None = None, connect: Sequence[str] | None = None, team: str | None = None
    ) -> TransportConfig:
        """A copy with command-line overrides applied (None keeps the configured value)."""
        return dataclasses.replace(
            self,
            listen=self.listen if listen is None else tuple(listen),
            connect=self.connect if connect is None else tuple(connect),
            team=self.team if team is None else team,
        )

    def zenoh_config_object(self, *, max_message_bytes: int | None = None) -> zenoh.Config:
        """The :class:`zenoh.Config`: the JSON5 file (if any), then this config's fields on top.

        ``listen`` / ``connect`` override the file's endpoints only when non-empty; with neither set the session
        listens on loopback only. Scouting, mode, shared memory and the lease always come from here;
        ``max_message_bytes``: the longest message Zenoh itself reassembles (its default is 1 GiB), from the bus's
        limits.
        """
        if self.zenoh_config is not None:
            path = Path(self.zenoh_config)
            if not path.is_file():
                raise ConfigError(f"zenoh_config file {path} does not exist; fix transport.zenoh_config")
            try:
                conf = zenoh.Config.from_file(str(path))
            except zenoh.ZError as err:
                raise ConfigError(f"{path}: not a valid Zenoh JSON5 config: {short_zenoh_error(err)}") from None
        else:
            conf = zenoh.Config()
        listen = list(self.listen)
        if not listen and not _file_sets(conf, "listen/endpoints"):
            listen = [DEFAULT_LISTEN]
        _insert(conf, "mode", self.mode)
        if listen:
            _insert(conf, "listen/endpoints", listen, what="listen endpoint")
        if self.connect:
            _insert(conf, "connect/endpoints", list(self.connect), what="connect endpoint")
        _insert(conf, "scouting/multicast/enabled", self.multicast_scouting)
        _insert(conf, "scouting/gossip/enabled", self.gossip)
        _insert(conf, "transport/shared_memory/enabled", self.shared_memory)
        _insert(conf, "transport/link/tx/lease", int(round(self.lease_s * 1000)))
        _insert(conf, "transport/link/tx/keep_alive", 4)
        if max_message_bytes is not None:
            _insert(conf, "transport/link/rx/max_message_size", int(max_message_bytes))
        return conf

    def team_key(self) -> bytes:
        """The team key that seals every payload: the bytes of ``key_file`` if set, else of ``<keys>/team.key``,
        else of ``key_env``."""
        key_file = self.key_file or (str(Path(self.keys) / TEAM_KEY_FILE) if self.keys else None)
        return load_team_key(key_file, None if key_file else self.key_env)

    def team_seal(self) -> TeamSeal:
        """The outer layer of every Zenoh payload of the team (HMAC, or with ``encrypt`` ChaCha20-Poly1305)."""
        return TeamSeal(self.team_key(), encrypt=self.encrypt)

    def keyring(self, agent_id: int, *, sign: bool = True) -> Keyring:
        """What ``agent_id`` signs with and the team's public keys: from the ``keys`` folder, else derived from
        the team key (shared mode). ``sign=False``: a reader (udon-collect), no private key needed."""
        if self.keys is None:
            return Keyring.shared(self.team_key(), self.team, agent_id)
        return Keyring.from_folder(Path(self.keys), self.team, agent_id, sign=sign)


def load_transport_config(path: str | Path | None) -> TransportConfig:
    """The ``[transport]`` table of an agents.toml (defaults when ``path`` is None or the table is absent).

    Relative ``zenoh_config`` / ``key_file`` / ``keys`` paths are resolved against the file's folder. When the file names
    its team only in ``[team] name`` (as ``udon demo`` writes it), that is the transport team too.
    """
    if path is None:
        return TransportConfig()
    doc = _read_toml(path)
    table = dict(doc.get("transport", {}))
    team_name = doc.get("team", {}).get("name") if isinstance(doc.get("team"), dict) else None
    if "team" not in table and isinstance(team_name, str):
        table["team"] = team_name
    return transport_config_from_dict(table, file=path)


def load_link_table(path: str | Path | None) -> LinkTable:
    """The initial link table: the ``[links]`` table of an agents.toml (``default`` policy, ``edges`` array,
    see LinkTable.from_dict); a perfect default link when ``path`` is None or the table is absent."""
    if path is None:
        return LinkTable()
    try:
        return LinkTable.from_dict(_read_toml(path).get("links", {}), where="links")
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None


def load_team_agents(path: str | Path | None) -> frozenset[int]:
    """The agent ids ``[team] n_agents`` of an agents.toml declares (0 .. n_agents-1); empty when ``path`` is None
    or the key is absent (then only agents seen alive are known)."""
    if path is None:
        return frozenset()
    team = _read_toml(path).get("team", {})
    n = team.get("n_agents") if isinstance(team, dict) else None
    if n is None:
        return frozenset()
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= keys.MAX_AGENT_ID + 1:
        raise ConfigError(f"{path}: 'team.n_agents' = {n!r} must be a positive integer")
    return frozenset(range(n))


def _read_toml(path: str | Path) -> dict:
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist; pass --config PATH to an agents.toml") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML: {err}") from None


def transport_config_from_dict(data: dict, *, file: str | Path | None = None) -> TransportConfig:
    """Strict parse of a ``[transport]`` table (for a caller that has read the TOML already)."""
    cfg = parse_dataclass(TransportConfig, data, where="transport", file=file)
    if file is None:
        return cfg
    base = Path(file).parent
    return dataclasses.replace(
        cfg,
        zenoh_config=None if cfg.zenoh_config is None else str(base / cfg.zenoh_config),
        key_file=None if cfg.key_file is None else str(base / cfg.key_file),
        keys=None if cfg.keys is None else str(base / cfg.keys),
    )


def _file_sets(conf: zenoh.Config, key: str) -> bool:
    value = json.loads(conf.get_json(key))  # get_json returns JSON text
    if isinstance(value, dict):  # per-mode form {"peer": [...], "router": [...]}: the zenoh default
        return False
    return bool(value)


def _insert(conf: zenoh.Config, key: str, value: object, *, what: str | None = None) -> None:
    try:
        conf.insert_json5(key, json.dumps(value))
    except zenoh.ZError as err:
        if what is None:
            raise ConfigError(f"cannot set Zenoh option {key}={value!r}: {short_zenoh_error(err)}") from None
        raise ConfigError(
            f"bad {what} in {value!r}: {short_zenoh_error(err)}; write <protocol>/<address>:<port>, "
            "e.g. tcp/127.0.0.1:7447 or tcp/[::1]:7447"
        ) from None


def short_zenoh_error(err: Exception) -> str:
    """A Zenoh error without its Rust source locations."""
    text = str(err)
    for marker in (" at /", " at src/"):
        text = text.split(marker)[0]
    return text.replace('Json5Err(Message { msg: "', "").strip()
