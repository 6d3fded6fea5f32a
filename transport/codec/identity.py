"""Who may sign what: Ed25519 keys of the robots and the operator, the team's roster of public keys, key files.

Every agent signs its messages with its own private key and the operator (udon-link) with the operator key; every
reader holds the *roster*, the team's public keys signed by the operator (``roster.toml``, written by ``udon keys``),
so one robot's key cannot speak for another robot or for the operator (docs/security.md). A :class:`Keyring` is
what a codec holds: the private key it signs with (none for a reader such as udon-collect) and the public key of
every sender it accepts.

Without a key folder a team runs in *shared* mode: each id's key is derived from the team key (HMAC-SHA256), so
anyone holding the team key can sign as anyone. That is the simulator's and the tests' mode; the daemons log a
warning in it.

Files of a key folder (``udon keys init``): ``team.key`` (the team secret: the seal of every Zenoh message),
``operator.key``, ``agent_<id>.key`` (PEM PKCS#8 Ed25519 private keys) and ``roster.toml``. Private files are
written 0600 and refused when group or others may read them.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import stat
import tomllib
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from pathlib import Path

import tomli_w
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from udon_common.errors import ConfigError

OPERATOR_ID = 10**9 - 1  # as transport.keys.OPERATOR_ID: the id udon-link signs with
MAX_AGENT_ID = OPERATOR_ID - 1
SIGNATURE_BYTES = 64
PUBLIC_BYTES = 32
TEAM_KEY_FILE, OPERATOR_FILE, ROSTER_FILE = "team.key", "operator.key", "roster.toml"
ROSTER_DOMAIN = b"udon-roster/1\x00"  # prefix of the bytes the operator signs (Roster.signed_bytes)
SHARED_DOMAIN = b"udon-shared-identity/1\x00"  # HMAC message prefix of a shared-mode identity seed
SHARED_CACHE = 4096  # shared mode: derived public keys kept (senders are unauthenticated ids)


def agent_key_file(agent_id: int) -> str:
    """The private key file name of agent ``agent_id`` (the operator's: ``operator.key``)."""
    return OPERATOR_FILE if agent_id == OPERATOR_ID else f"agent_{int(agent_id)}.key"


# -- private files -------------------------------------------------------------------------------------------------
def check_private_mode(path: Path, what: str) -> None:
    """ConfigError when group or others have any access to ``path`` (a key must be 0600, like an ssh key)."""
    mode = stat.S_IMODE(path.stat().st_mode)
    if mode & 0o077:
        raise ConfigError(
            f"{what} {str(path)!r} is open to group or others (mode {mode:04o}); a key file must be "
            f"private: run `chmod 600 {path}`"
        )


def write_private(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` with mode 0600 (also when the file existed with another mode)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, data)
    finally:
        os.close(fd)


def read_private(path: Path, what: str, fix: str) -> bytes:
    """The bytes of private file ``path`` after the mode check; ConfigError naming ``fix`` when it is missing."""
    try:
        check_private_mode(path, what)
        return path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"{what} {str(path)!r} does not exist; {fix}") from None
    except OSError as err:
        raise ConfigError(f"cannot read {what} {str(path)!r}: {err.strerror}") from None


def new_private_key() -> Ed25519PrivateKey:
    return Ed25519PrivateKey.generate()


def private_pem(key: Ed25519PrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def load_private_key(path: Path, what: str = "private key file") -> Ed25519PrivateKey:
    """An Ed25519 private key from a PEM file written by ``udon keys`` (mode 0600 required)."""
    data = read_private(path, what, "create the team's keys with `udon keys init` (docs/keys.md)")
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as err:
        raise ConfigError(f"{what} {str(path)!r} is not a PEM private key ({err})") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise ConfigError(f"{what} {str(path)!r} holds a {type(key).__name__}, not an Ed25519 key")
    return key


def public_bytes(key: Ed25519PrivateKey) -> bytes:
    return key.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


# -- the roster ----------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Roster:
    """The team's public keys (32 raw bytes each) as the operator signed them; ``version`` grows with every change
    (a revocation). Revoked ids have no key: their messages are refused (``unknown_signer``)."""

    team: str
    version: int
    operator: bytes  # the operator's public key (udon-link, and the roster's signer)
    agents: dict[int, bytes] = field(default_factory=dict)  # agent id -> public key
    revoked: frozenset[int] = frozenset()  # ids revoked in this or an earlier version
    signature: bytes = b""  # Ed25519 signature of signed_bytes() by the operator key
    key_epoch: int = 0  # team key rotations so far (udon keys rotate; transport/codec/team_key.py)
    team_keys: dict[int, bytes] = field(default_factory=dict)  # agent id -> the epoch's team key sealed to its key

    def public_key(self, agent_id: int) -> bytes | None:
        """The key ``agent_id`` signs with (the operator's for OPERATOR_ID); None when unknown or revoked."""
        if agent_id == OPERATOR_ID:
            return self.operator
        return None if agent_id in self.revoked else self.agents.get(agent_id)

    def signed_bytes(self) -> bytes:
        """What the operator signs: ROSTER_DOMAIN then compact JSON with sorted keys (docs/keys.md)."""
        doc = {
            "team": self.team,
            "version": self.version,
            "operator": self.operator.hex(),
            "agents": {str(a): k.hex() for a, k in sorted(self.agents.items())},
            "revoked": sorted(self.revoked),
            **self._rotation(),
        }
        return ROSTER_DOMAIN + json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()

    def _rotation(self) -> dict:
        """The rotation fields, only once the team key was rotated (a roster of epoch 0 signs as before)."""
        if not self.key_epoch:
            return {}
        return {"key_epoch": self.key_epoch, "team_keys": {str(a): k.hex() for a, k in sorted(self.team_keys.items())}}

    def signed(self, operator_key: Ed25519PrivateKey) -> Roster:
        if public_bytes(operator_key) != self.operator:
            raise ConfigError("the operator key does not match the roster's operator; sign with its operator.key")
        return replace(self, signature=operator_key.sign(self.signed_bytes()))

    def check(self, where: str) -> Roster:
        """``self`` if the operator's signature holds, else ConfigError."""
        try:
            Ed25519PublicKey.from_public_bytes(self.operator).verify(self.signature, self.signed_bytes())
        except (InvalidSignature, ValueError):
            raise ConfigError(
                f"{where}: the operator's signature does not match the roster (edited by hand, or "
                "damaged); write it again with `udon keys`"
            ) from None
        return self

    def to_toml(self) -> str:
        doc = {
            "team": self.team,
            "version": self.version,
            "operator": self.operator.hex(),
            "revoked": sorted(self.revoked),
            "signature": self.signature.hex(),
            "agents": {str(a): k.hex() for a, k in sorted(self.agents.items())},
            **self._rotation(),
        }
        return (
            f"# The public keys of team {self.team!r}, signed by its operator (written by `udon keys`).\n"
            "# Every robot and udon-link needs this file; it holds no secret.\n" + tomli_w.dumps(doc)
        )

    def to_body(self) -> dict:
        """The body of a ``roster`` control message (its version goes in the envelope)."""
        return {
            "team": self.team,
            "operator": self.operator,
            "agents": {str(a): k for a, k in sorted(self.agents.items())},
            "revoked": sorted(self.revoked),
            "signature": self.signature,
            "key_epoch": self.key_epoch,
            "team_keys": {str(a): k for a, k in sorted(self.team_keys.items())},
        }

    @classmethod
    def from_body(cls, body: dict, version: int) -> Roster:
        """The roster a checked ``roster`` message carries (its own signature is not checked here: :meth:`check`)."""
        return cls(
            team=body["team"],
            version=int(version),
            operator=bytes(body["operator"]),
            agents={int(a): bytes(k) for a, k in body["agents"].items()},
            revoked=frozenset(int(a) for a in body["revoked"]),
            signature=bytes(body["signature"]),
            key_epoch=int(body.get("key_epoch", 0)),
            team_keys={int(a): bytes(k) for a, k in body.get("team_keys", {}).items()},
        )

    def succeeds(self, current: Roster) -> str | None:
        """None when this roster may replace ``current``: the same team and operator, a higher version, and every
        id revoked there still revoked here; else why not."""
        if self.team != current.team:
            return f"it is the roster of team {self.team!r}, not {current.team!r}"
        if self.operator != current.operator:
            return "it names another operator key (the operator key cannot change while the team runs)"
        if self.version <= current.version:
            return f"version {self.version} is not newer than {current.version}"
        if not current.revoked <= self.revoked:
            return f"it lifts the revocation of {sorted(current.revoked - self.revoked)}"
        if self.key_epoch < current.key_epoch:
            return f"it goes back to team key epoch {self.key_epoch} from {current.key_epoch}"
        return None

    @classmethod
    def load(cls, path: Path) -> Roster:
        """Read and check ``roster.toml``; ConfigError naming the file and the field on anything wrong."""
        try:
            doc = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise ConfigError(
                f"roster {str(path)!r} does not exist; create the team's keys with `udon keys init`"
            ) from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
            raise ConfigError(f"roster {str(path)!r} is not valid TOML: {err}") from None
        where = f"roster {str(path)!r}"
        try:
            agents = {_agent_id(a): _public(k) for a, k in doc["agents"].items()}
            roster = cls(
                team=str(doc["team"]),
                version=int(doc["version"]),
                operator=_public(doc["operator"]),
                agents=agents,
                revoked=frozenset(_agent_id(a) for a in doc["revoked"]),
                signature=bytes.fromhex(doc["signature"]),
                key_epoch=int(doc.get("key_epoch", 0)),
                team_keys={_agent_id(a): bytes.fromhex(k) for a, k in doc.get("team_keys", {}).items()},
            )
        except KeyError as err:
            raise ConfigError(f"{where} lacks the field {err.args[0]!r}; write it again with `udon keys`") from None
        except (ValueError, TypeError, AttributeError) as err:
            raise ConfigError(f"{where} holds a malformed field ({err}); write it again with `udon keys`") from None
        return roster.check(where)


def _agent_id(text: object) -> int:
    value = int(text)  # type: ignore[arg-type]
    if not 0 <= value <= MAX_AGENT_ID:
        raise ValueError(f"agent id {value} outside 0..{MAX_AGENT_ID}")
    return value


def _public(text: object) -> bytes:
    raw = bytes.fromhex(str(text))
    if len(raw) != PUBLIC_BYTES:
        raise ValueError(f"a public key is {PUBLIC_BYTES} bytes, got {len(raw)}")
    return raw


# -- what a codec holds --------------------------------------------------------------------------------------------
class Keyring:
    """The private key one id signs with (None: verify only) and the public keys of the senders it accepts.

    Not thread-safe (its cache): one per codec, like the codec itself."""

    def __init__(
        self,
        agent_id: int,
        private: Ed25519PrivateKey | None,
        *,
        roster: Roster | None = None,
        shared_key: bytes | None = None,
        team: str = "",
    ):
        if (roster is None) == (shared_key is None):
            raise ValueError("a Keyring needs exactly one of roster (per-robot keys) or shared_key (shared mode)")
        self.agent_id = agent_id
        self._private = private
        self._shared_key, self._team = shared_key, team
        # the roster and its key cache, swapped as one (adopt() may run on another thread than verify())
        self._state: tuple[Roster | None, OrderedDict[int, Ed25519PublicKey | None]] = (roster, OrderedDict())

    @property
    def roster(self) -> Roster | None:
        """The roster in force (None: shared mode)."""
        return self._state[0]

    def adopt(self, roster: Roster) -> None:
        """Replace the roster by ``roster`` (checked by the caller: signed by the operator, :meth:`Roster.succeeds`):
        from the next message on, its keys are the ones accepted."""
        if self.roster is None:
            raise ValueError("a shared-mode keyring has no roster to replace")
        self._state = (roster, OrderedDict())

    @classmethod
    def shared(cls, team_key: bytes, team: str, agent_id: int) -> Keyring:
        """Shared mode: every id's key derived from the team key (whoever holds it can sign as anyone)."""
        return cls(agent_id, _derive(team_key, team, agent_id), shared_key=team_key, team=team)

    @classmethod
    def from_folder(cls, folder: Path, team: str, agent_id: int, *, sign: bool = True) -> Keyring:
        """Per-robot keys from a key folder: ``roster.toml`` and (``sign``) this id's private key file."""
        roster = Roster.load(folder / ROSTER_FILE)
        if roster.team != team:
            raise ConfigError(f"{folder / ROSTER_FILE} is the roster of team {roster.team!r}, this is team {team!r}")
        private = None
        if sign:
            path = folder / agent_key_file(agent_id)
            private = load_private_key(path)
            if roster.public_key(agent_id) != public_bytes(private):
                state = (
                    "revoked"
                    if agent_id in roster.revoked
                    else "listed with another key"
                    if agent_id in roster.agents or agent_id == OPERATOR_ID
                    else "not listed"
                )
                raise ConfigError(
                    f"{path} does not match {folder / ROSTER_FILE} (version {roster.version}): id "
                    f"{agent_id} is {state} there; use this robot's own key file, or add it with "
                    "`udon keys add`"
                )
        return cls(agent_id, private, roster=roster)

    def members(self, n_agents: int) -> frozenset[int]:
        """The team's agent ids: the roster's, or in shared mode 0 .. n_agents - 1."""
        return frozenset(range(n_agents) if self.roster is None else self.roster.agents)

    @property
    def shared_mode(self) -> bool:
        return self.roster is None

    @property
    def signing_key(self) -> Ed25519PrivateKey | None:
        """The private key this id signs with (None: a reader); it also opens the team key a rotation seals to it."""
        return self._private

    @property
    def can_sign(self) -> bool:
        return self._private is not None

    def sign(self, data: bytes) -> bytes:
        if self._private is None:
            raise ValueError(f"id {self.agent_id} holds no private key here; it can only read")
        return self._private.sign(data)

    def knows(self, agent_id: int) -> bool:
        """Whether ``agent_id`` has a public key (shared mode: every valid id)."""
        return self._public(agent_id) is not None

    def verify(self, agent_id: int, signature: bytes, data: bytes) -> bool:
        key = self._public(agent_id)
        if key is None:
            return False
        try:
            key.verify(signature, data)
        except InvalidSignature:
            return False
        return True

    def _public(self, agent_id: int) -> Ed25519PublicKey | None:
        roster, cache = self._state
        if agent_id in cache:
            cache.move_to_end(agent_id)
            return cache[agent_id]
        if not 0 <= agent_id <= OPERATOR_ID:
            return None
        if roster is not None:
            raw = roster.public_key(agent_id)
            key = None if raw is None else Ed25519PublicKey.from_public_bytes(raw)
        else:
            assert self._shared_key is not None
            key = _derive(self._shared_key, self._team, agent_id).public_key()
        cache[agent_id] = key
        if len(cache) > SHARED_CACHE:
            cache.popitem(last=False)
        return key


def _derive(team_key: bytes, team: str, agent_id: int) -> Ed25519PrivateKey:
    seed = hmac.new(team_key, SHARED_DOMAIN + f"{team}\x00{agent_id}".encode(), hashlib.sha256).digest()
    return Ed25519PrivateKey.from_private_bytes(seed)


# -- writing a key folder (udon keys) ------------------------------------------------------------------------------
def init_folder(folder: Path, team: str, agents: list[int]) -> Roster:
    """A new key folder: team key, operator key, one key per agent, and the signed roster (version 1). Refuses a
    folder that already holds a roster (``udon keys add`` / ``revoke`` change one)."""
    folder.mkdir(parents=True, exist_ok=True)
    if (folder / ROSTER_FILE).exists():
        raise ConfigError(
            f"{folder / ROSTER_FILE} exists; change that team with `udon keys add` / `udon keys "
            "revoke`, or choose another --out folder"
        )
    write_private(folder / TEAM_KEY_FILE, (os.urandom(32).hex() + "\n").encode())
    operator = new_private_key()
    write_private(folder / OPERATOR_FILE, private_pem(operator))
    roster = Roster(team, 1, public_bytes(operator))
    return add_agents(folder, agents, roster=roster, operator=operator)


def add_agents(
    folder: Path, agents: list[int], *, roster: Roster | None = None, operator: Ed25519PrivateKey | None = None
) -> Roster:
    """New keys for ``agents`` (refused when one is listed or revoked), and the roster one version up (the first
    call of a new folder keeps version 1)."""
    fresh = roster is not None
    roster = roster or Roster.load(folder / ROSTER_FILE)
    operator = operator or load_private_key(folder / OPERATOR_FILE, "operator key file")
    taken = sorted(set(agents) & (set(roster.agents) | roster.revoked))
    if taken:
        raise ConfigError(
            f"agent ids {taken} are already listed or revoked in {folder / ROSTER_FILE}; revoked ids "
            "are never reused (choose new ones)"
        )
    keys = dict(roster.agents)
    for agent in agents:
        private = new_private_key()
        write_private(folder / agent_key_file(agent), private_pem(private))
        keys[agent] = public_bytes(private)
    return write_roster(folder, replace(roster, version=roster.version + (0 if fresh else 1), agents=keys), operator)


def revoke_agents(folder: Path, agents: list[int]) -> Roster:
    """The roster one version up without ``agents``' keys: their messages are refused by every reader of it."""
    roster = Roster.load(folder / ROSTER_FILE)
    unknown = sorted(set(agents) - set(roster.agents))
    if unknown:
        raise ConfigError(f"agent ids {unknown} are not listed in {folder / ROSTER_FILE}")
    operator = load_private_key(folder / OPERATOR_FILE, "operator key file")
    keys = {a: k for a, k in roster.agents.items() if a not in agents}
    return write_roster(
        folder, replace(roster, version=roster.version + 1, agents=keys, revoked=roster.revoked | set(agents)), operator
    )


def write_roster(folder: Path, roster: Roster, operator: Ed25519PrivateKey) -> Roster:
    roster = roster.signed(operator)
    tmp = folder / f".{ROSTER_FILE}.tmp"
    tmp.write_text(roster.to_toml())
    os.replace(tmp, folder / ROSTER_FILE)
    return roster
