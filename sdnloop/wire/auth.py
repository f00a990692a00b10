"""The roles' identities: an Ed25519 key pair per role, and what each signs.

    sig = Ed25519-Sign(sk_role, context || message without sig)
    context = "sdnloop run" 0x00 loop 0x00 f64 t0 "keys" 0x00            a key announcement
              "sdnloop run" 0x00 loop 0x00 f64 t0 "log" 0x00 source       a log batch of source

Each signing role (:data:`SIGNING_ROLES`) holds its own private key; every consumer holds only the
public keyring, and accepts a message only when it is signed by a key of the role that produces it
(an announcement by the role of the name it announces, a log batch by its source's). An identity
signs its process's key announcement once per run (the control packets then carry a MAC under the
run's link keys: :mod:`sdnloop.wire.run_keys`) and its log batches. So holding the actuator's key
lets its holder take the actuator's part and sign its log records, nothing else. The key id
(one byte of the header) names the key, so a role can roll over to a new key while the old one is
still accepted (:mod:`sdnloop.wire.keyfiles`).

The context is not sent: both ends know the loop and the run's ``t0``, and a message signed for
another run or another loop does not verify here.

Ed25519 through PyNaCl (libsodium): HMAC is in the standard library, public-key signatures are not,
and hand-written ones are a classic way to get them wrong (the choice and its cost:
``docs/security.md``).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import nacl.exceptions
import nacl.signing

from sdnloop.errors import InputError
from sdnloop.wire.keys import check_loop

#: What each role signs (the recorder signs nothing: it writes the log itself).
SIGNING_ROLES: dict[str, tuple[str, ...]] = {  # and the links each tags (sdnloop.wire.run_keys)
    "plant": ("keys", "log"),
    "controller": ("keys", "log"),
    "pathsim": ("keys", "log"),
    "actuator": ("keys", "log"),
}
SIGNATURE_BYTES = 64
#: Reasons a signed-channel consumer refuses a message that parsed.
AUTH_REASONS = frozenset({"unsigned", "unknown_key", "wrong_role", "bad_signature"})


def run_context(loop: str, t0: float) -> bytes:
    """What every packet and log batch of one run is signed under, besides its own bytes."""
    return b"sdnloop run\0" + check_loop(loop).encode("ascii") + b"\0" + struct.pack(">d", t0)


def log_context(loop: str, t0: float, source: str) -> bytes:
    """What the log batches of ``source`` in one run are signed under: a batch re-put under another
    source's key (``log/plant-1`` for ``log/plant``) does not verify there."""
    return run_context(loop, t0) + b"log\0" + check_loop(source, "source").encode("ascii")


@dataclass(frozen=True)
class Identity:
    """One role's private key and its key id (1..255, the byte on the wire)."""

    role: str
    key_id: int
    key: nacl.signing.SigningKey

    def __post_init__(self) -> None:
        if self.role not in SIGNING_ROLES:
            raise InputError(f"role: expected one of {', '.join(SIGNING_ROLES)}, got {self.role!r}")
        if not 1 <= self.key_id <= 255:
            raise InputError(f"key id: expected 1..255, got {self.key_id}")

    def signer(self, context: bytes) -> Signer:
        return Signer(self.key_id, self.key, context)


class Signer:
    """Signs messages of one context (a run, or one start query) with one identity."""

    __slots__ = ("_context", "_sign", "key_id")

    def __init__(self, key_id: int, key: nacl.signing.SigningKey, context: bytes) -> None:
        self.key_id = key_id
        self._sign = key.sign
        self._context = context

    def __call__(self, body: bytes) -> bytes:
        """The 64-byte signature of ``body`` under this signer's context."""
        return self._sign(self._context + body).signature


class Keyring:
    """The public keys a service accepts: key id -> (role, key)."""

    def __init__(self, keys: dict[int, tuple[str, nacl.signing.VerifyKey]]) -> None:
        for key_id, (role, _) in keys.items():
            if not 1 <= key_id <= 255 or role not in SIGNING_ROLES:
                raise InputError(f"keyring: key {key_id} of role {role!r} is not a key id 1..255 of a "
                                 f"signing role ({', '.join(SIGNING_ROLES)})")
        self.keys = dict(keys)

    def ids_of(self, role: str) -> list[int]:
        return sorted(i for i, (r, _) in self.keys.items() if r == role)

    def verifier(self, role: str, context: bytes) -> Verifier:
        """Checks messages of ``context`` that ``role`` must have signed."""
        return Verifier(self, role, context)


class Verifier:
    """Answers "does this message carry a valid signature of the expected role" for one context
    (a log batch or a key announcement: each is signed once and never repeats, so nothing is
    remembered between checks)."""

    __slots__ = ("_context", "_keys", "role")

    def __init__(self, ring: Keyring, role: str, context: bytes) -> None:
        if role not in SIGNING_ROLES:
            raise InputError(f"role: expected one of {', '.join(SIGNING_ROLES)}, got {role!r}")
        self.role = role
        self._keys = ring.keys
        self._context = context

    def failure(self, key_id: int, signed: bytes, sig: bytes | None) -> str | None:
        """None if ``sig`` is ``role``'s signature of ``signed``, else the reason (:data:`AUTH_REASONS`)."""
        if sig is None or key_id == 0:
            return "unsigned"
        entry = self._keys.get(key_id)
        if entry is None:
            return "unknown_key"
        role, key = entry
        if role != self.role:
            return "wrong_role"  # a valid key of another role: it may not speak on this channel
        try:
            key.verify(self._context + signed, sig)
        except (nacl.exceptions.BadSignatureError, ValueError):
            return "bad_signature"
        return None


def signature_failure(signed: bytes, sig: bytes | None, verifier: Verifier | None) -> str | None:
    """Why a packet fails its signature check: a reason of :data:`AUTH_REASONS`; None when it
    passes, or when no verifier is configured (authentication off). Every consumer of a signed
    packet asks this one question; the key id is the packet's fifth byte (its header)."""
    if verifier is None:
        return None
    return verifier.failure(signed[4] if len(signed) > 4 else 0, signed, sig)
