"""Authenticating the loop's packets: HMAC-SHA256 over a packet's own bytes, keys from a file or
the environment (never from the log).

A signed packet ends with ``HMAC-SHA256(key, everything before it)`` (:mod:`sdnloop.wire.packets`):
one call over the bytes as sent, covering every field (``seq`` included), the packet's kind,
version and loop id. :func:`verify` compares with :func:`hmac.compare_digest`.
"""

from __future__ import annotations

import hmac
import os
import struct
from pathlib import Path

from sdnloop.errors import InputError
from sdnloop.wire.packets import CommandCopy, mac_message

#: Environment variable :func:`load_key` reads when given no source.
KEY_ENV_VAR = "SDNLOOP_HMAC_KEY"


def check_key(key: bytes) -> bytes:
    if not isinstance(key, bytes | bytearray) or not key:
        raise InputError("key: expected non-empty bytes")
    return bytes(key)


def compute_mac(copy: CommandCopy, key: bytes) -> str:
    """HMAC-SHA256 of :func:`~sdnloop.wire.packets.mac_message` under ``key``, lowercase hex."""
    return hmac.digest(check_key(key), mac_message(copy), "sha256").hex()  # one-shot: the fast C path


def sign(copy: CommandCopy, key: bytes) -> CommandCopy:
    """A copy of ``copy`` with ``mac`` set (any previous mac is replaced)."""
    return copy.model_copy(update={"mac": compute_mac(copy, key)})


def verify(copy: CommandCopy, key: bytes) -> bool:
    """True iff ``copy.mac`` is the HMAC of the signed packet under ``key``."""
    if copy.mac is None:
        return False
    return hmac.compare_digest(compute_mac(copy, key), copy.mac)


def verify_bytes(signed: bytes, mac: bytes | None, key: bytes) -> bool:
    """True iff ``mac`` is the HMAC of ``signed`` under ``key`` (the services' path: no model)."""
    return mac is not None and hmac.compare_digest(hmac.digest(key, signed, "sha256"), mac)


def mac_failure(signed: bytes, mac: bytes | None, key: bytes | None) -> str | None:
    """Why a packet fails its MAC check under ``key``: ``"unsigned"`` (no MAC) or ``"bad_mac"``;
    None when it passes, or when no key is configured (authentication off). Every consumer of a
    control packet asks this one question."""
    if key is None:
        return None
    if mac is None:
        return "unsigned"
    return None if verify_bytes(signed, mac, key) else "bad_mac"


def run_key(key: bytes, loop: str, t0: float) -> bytes:
    """The key one run's state, command and apply packets are signed with:
    ``HMAC-SHA256(key, "sdnloop run" | loop | t0)``. Binding every packet to its run this way costs
    nothing per packet, and a packet recorded in another run (another ``t0``) or for another loop
    does not verify in this one, however well it was signed there."""
    context = b"sdnloop run\0" + loop.encode("ascii") + b"\0" + struct.pack(">d", t0)
    return hmac.digest(check_key(key), context, "sha256")


def load_key(source: str | os.PathLike[str] | None = None) -> bytes:
    """The HMAC key from ``env:NAME`` (an environment variable), a file path, or (None) $SDNLOOP_HMAC_KEY.

    A file's bytes are the key with surrounding whitespace removed (so ``openssl rand -hex 32 > key``
    works); an environment variable's value is taken as UTF-8. Missing or empty -> :class:`InputError`.
    """
    if source is None:
        source = f"env:{KEY_ENV_VAR}"
    text = os.fspath(source)
    if text.startswith("env:"):
        name = text[4:]
        value = os.environ.get(name)
        if value is None:
            raise InputError(f"key: environment variable {name} is not set")
        key = value.strip().encode("utf-8")
        if not key:
            raise InputError(f"key: environment variable {name} is empty")
        return key
    path = Path(text.removeprefix("file:"))
    try:
        key = path.read_bytes().strip()
    except FileNotFoundError:
        raise InputError(f"key: no such file {str(path)!r}") from None
    except IsADirectoryError:
        raise InputError(f"key: {str(path)!r} is a directory, expected a key file") from None
    except OSError as exc:
        raise InputError(f"key: cannot read {str(path)!r} ({exc.strerror})") from None
    if not key:
        raise InputError(f"key: file {str(path)!r} is empty")
    return key
