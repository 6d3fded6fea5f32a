"""Team key rotation: a new team key (the seal of every Zenoh payload), delivered inside the roster to the listed
robots only (docs/security.md, "Team key rotation").

``udon keys rotate`` draws a new key, seals it to each listed robot's own Ed25519 public key (converted to X25519:
libsodium's sealed box, pynacl) and writes the roster one version and one ``key_epoch`` up with those boxes
(``Roster.team_keys``, signed by the operator like the rest). The folder keeps the key before as
``team.key.prev``: ``udon keys push`` sends the update under both keys, since the agents hold only the old one
until they adopt it, and agents pass it on under both to peers that join. An
agent that adopts the roster opens its own box with its private key and seals with the new key from then on
(``TeamSeal.rotated``); a revoked robot gets no box, so once every agent has switched it can neither read an
encrypted team's traffic nor pass the seal.
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from nacl.bindings import crypto_sign_ed25519_pk_to_curve25519, crypto_sign_ed25519_sk_to_curve25519
from nacl.exceptions import CryptoError
from nacl.public import PrivateKey, PublicKey, SealedBox

from transport.codec.identity import (
    OPERATOR_FILE,
    ROSTER_FILE,
    TEAM_KEY_FILE,
    Roster,
    load_private_key,
    public_bytes,
    read_private,
    write_private,
    write_roster,
)

PREVIOUS_KEY_FILE = TEAM_KEY_FILE + ".prev"  # the key before the last rotation (udon keys push also seals with it)


def seal_to(public: bytes, secret: bytes) -> bytes:
    """``secret`` readable only by the holder of the Ed25519 key ``public`` (a sealed box to its X25519 form)."""
    return SealedBox(PublicKey(crypto_sign_ed25519_pk_to_curve25519(public))).encrypt(secret)


def open_box(private: Ed25519PrivateKey, box: bytes) -> bytes | None:
    """What :func:`seal_to` sealed to ``private``'s public key; None when it was sealed to another key."""
    seed = private.private_bytes(
        serialization.Encoding.Raw, serialization.PrivateFormat.Raw, serialization.NoEncryption()
    )
    try:
        return SealedBox(PrivateKey(crypto_sign_ed25519_sk_to_curve25519(seed + public_bytes(private)))).decrypt(box)
    except (CryptoError, ValueError, TypeError):
        return None


def rotate_team_key(folder: Path) -> Roster:
    """A new team key in ``folder`` (the old one kept as team.key.prev) and the roster one version and key epoch up,
    carrying the new key sealed to each listed robot."""
    roster = Roster.load(folder / ROSTER_FILE)
    operator = load_private_key(folder / OPERATOR_FILE, "operator key file")
    old = read_private(folder / TEAM_KEY_FILE, "team key file", "create the folder with `udon keys init`")
    new = os.urandom(32).hex().encode()
    boxes = {a: seal_to(k, new) for a, k in sorted(roster.agents.items())}
    write_private(folder / PREVIOUS_KEY_FILE, old)
    write_private(folder / TEAM_KEY_FILE, new + b"\n")
    rotated = replace(roster, version=roster.version + 1, key_epoch=roster.key_epoch + 1, team_keys=boxes)
    return write_roster(folder, rotated, operator)


def team_key_of(roster: Roster, agent_id: int, private: Ed25519PrivateKey | None) -> bytes | None:
    """The team key ``roster`` delivers to ``agent_id`` (None: it names no rotation, or none for this agent)."""
    box = roster.team_keys.get(agent_id)
    if not roster.key_epoch or box is None or private is None:
        return None
    return open_box(private, box)
