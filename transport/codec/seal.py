"""The team seal: the outer layer of every Zenoh payload, made and checked with the team key.

``seal(key_expr, inner)`` binds a payload to the key it travels on, with either

* ``mac``:  ``inner ‖ HMAC-SHA256(K_mac, DOMAIN ‖ key_expr ‖ 0x00 ‖ inner)`` (32 bytes more), or
* ``aead``: ``nonce ‖ ChaCha20-Poly1305(K_aead, nonce, inner, aad = DOMAIN ‖ key_expr)`` (12 + 16 bytes more;
  ``[transport] encrypt = true``): nobody without the team key reads what the team sends.

The bus checks it in the Zenoh callback, before anything is queued, so traffic of whoever lacks the team key costs
one MAC and never reaches a queue or a parser. It says only "a team member sent this on this key"; *which* member
is the inner signature's job (transport/codec/envelope.py). Layout and keys: docs/wire-format.md, "Team seal".
"""

from __future__ import annotations

import hashlib
import hmac
import os
import time

from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305

from transport.codec.errors import Rejected

DOMAIN = b"udon-seal/3\x00"
MAC_BYTES, NONCE_BYTES, AEAD_TAG_BYTES = 32, 12, 16


class TeamSeal:
    """Seals and opens payloads with the team key (``encrypt``: ChaCha20-Poly1305, else HMAC-SHA256). Thread-safe.

    After a key rotation (:meth:`rotated`) it seals with the new key and still opens what the previous key sealed
    until ``previous_until`` (``time.monotonic()``), so that peers that have not switched yet are heard meanwhile."""

    def __init__(
        self, team_key: bytes, *, encrypt: bool = False, previous: TeamSeal | None = None, previous_until: float = 0.0
    ):
        if not isinstance(team_key, bytes) or len(team_key) < 16:
            raise ValueError("the team key must be at least 16 bytes (see load_team_key)")
        self.encrypt = encrypt
        self._key = team_key
        self._mac_key = hmac.new(team_key, b"udon-seal-mac/3", hashlib.sha256).digest()
        self._aead = ChaCha20Poly1305(hmac.new(team_key, b"udon-seal-aead/3", hashlib.sha256).digest())
        self.overhead = NONCE_BYTES + AEAD_TAG_BYTES if encrypt else MAC_BYTES
        self.previous = None if previous is None else previous.alone()  # the seal of the key before (one back)
        self._previous_until = previous_until

    def alone(self) -> TeamSeal:
        """This key's seal without a previous one."""
        return self if self.previous is None else TeamSeal(self._key, encrypt=self.encrypt)

    def rotated(self, team_key: bytes, grace_s: float) -> TeamSeal:
        """The seal of ``team_key`` that also opens this key's payloads for ``grace_s`` seconds."""
        if team_key == self._key:
            return self
        return TeamSeal(team_key, encrypt=self.encrypt, previous=self, previous_until=time.monotonic() + grace_s)

    def holds(self, team_key: bytes) -> bool:
        return team_key == self._key

    def seal(self, key_expr: str, inner: bytes) -> bytes:
        """``inner`` sealed for key expression ``key_expr`` (the concrete key it is put on or replied with)."""
        if self.encrypt:
            nonce = os.urandom(NONCE_BYTES)
            return nonce + self._aead.encrypt(nonce, bytes(inner), DOMAIN + key_expr.encode())
        return bytes(inner) + self._mac(key_expr, inner)

    def open(self, key_expr: str, payload: bytes) -> bytes:
        """The inner bytes of ``payload`` received on ``key_expr``; :class:`Rejected` (``truncated``, ``bad_tag``)
        when it was not sealed with our team key (or, in the grace period, the previous one) for that key."""
        try:
            return self._open(key_expr, payload)
        except Rejected as err:
            if err.reason_code != "bad_tag" or self.previous is None or time.monotonic() > self._previous_until:
                raise
            return self.previous._open(key_expr, payload)

    def _open(self, key_expr: str, payload: bytes) -> bytes:
        if len(payload) <= self.overhead:
            raise Rejected("truncated", f"{len(payload)} bytes hold no sealed payload ({self.overhead} bytes of seal)")
        if self.encrypt:
            nonce = bytes(payload[:NONCE_BYTES])
            try:
                return self._aead.decrypt(nonce, bytes(payload[NONCE_BYTES:]), DOMAIN + key_expr.encode())
            except InvalidTag:
                raise Rejected(
                    "bad_tag",
                    f"{len(payload)}-byte payload on {key_expr[:80]} is not sealed with the "
                    "team key (ChaCha20-Poly1305)",
                ) from None
        view = memoryview(payload)
        inner, tag = view[:-MAC_BYTES], view[-MAC_BYTES:]
        if not hmac.compare_digest(self._mac(key_expr, inner), tag):
            raise Rejected(
                "bad_tag",
                f"{len(payload)}-byte payload on {key_expr[:80]} is not sealed with the team key (HMAC-SHA256)",
            )
        return bytes(inner)

    def _mac(self, key_expr: str, inner: bytes | memoryview) -> bytes:
        h = hmac.new(self._mac_key, DOMAIN + key_expr.encode() + b"\x00", hashlib.sha256)
        h.update(inner)
        return h.digest()
