"""The key directory: one private key file per signing role and one public keyring.

    DIR/keyring.json    {"format": "sdnloop-keyring-1",
                         "keys": [{"id": 1, "role": "plant", "public": "<64 hex>"}, ...]}
    DIR/<role>.key      {"format": "sdnloop-key-1", "id": 1, "role": "plant", "seed": "<64 hex>"}
                        (mode 0600: the Ed25519 private key's 32-byte seed; a key file
                        open to group or others, or owned by another user, is refused)

A host gets ``keyring.json`` and the key file of each role it runs, nothing more: the actuator's host
never holds the controller's or the plant's private key. Rotating a role's key
(:func:`rotate_key`) writes a new key file with a new id and adds its public key to the ring while
the old one stays accepted; once every service runs with the new file, :func:`retire_key` removes
the old id. Keys come from a file, never from the log; no file holds more than it must.
"""

from __future__ import annotations

import contextlib
import json
import os
import shlex
import tempfile
from dataclasses import dataclass
from pathlib import Path

import nacl.signing

from sdnloop.errors import InputError
from sdnloop.wire.auth import SIGNING_ROLES, Identity, Keyring

KEYRING_FILE = "keyring.json"
KEYRING_FORMAT = "sdnloop-keyring-1"
KEY_FORMAT = "sdnloop-key-1"
#: Environment variable naming the key directory when no flag or scenario does.
KEYS_ENV_VAR = "SDNLOOP_KEYS"


@dataclass(frozen=True)
class KeyMaterial:
    """What one service holds: its own identity (None for the recorder, which signs nothing) and the
    ring of public keys it checks others against."""

    identity: Identity | None
    keyring: Keyring


def key_path(directory: Path, role: str) -> Path:
    return Path(directory) / f"{role}.key"


def _check_private(path: Path, st: os.stat_result) -> None:
    """Refuse a private key file others could read or change, as ssh does: group or other
    permission bits, or an owner other than this user (who could read or replace it at will)."""
    quoted = shlex.quote(str(path))
    if st.st_uid != os.geteuid():
        raise InputError(f"keys: {str(path)!r} is owned by uid {st.st_uid}, not by this user (uid "
                         f"{os.geteuid()}); a private key must be its user's own: chown {os.geteuid()} "
                         f"{quoted}, or run as its owner")
    if st.st_mode & 0o077:
        raise InputError(f"keys: {str(path)!r} is open to group or others (mode {st.st_mode & 0o777:04o}); "
                         f"a private key must be its owner's alone: chmod 600 {quoted}")


def _read_json(path: Path, what: str, *, private: bool = False) -> dict:
    try:
        with path.open("rb") as f:
            if private:  # the opened file's own status: no swap between a check and the read
                _check_private(path, os.fstat(f.fileno()))
            data = json.loads(f.read().decode("utf-8"))
    except FileNotFoundError:
        raise InputError(f"keys: no {what} {str(path)!r} (make one with 'sdnloop keys new DIR')") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"keys: {str(path)!r} is not a readable {what} ({exc})") from None
    if not isinstance(data, dict):
        raise InputError(f"keys: {str(path)!r} is not a {what}: expected a JSON object")
    return data


def _hex32(value, field: str, path: Path) -> bytes:
    try:
        raw = bytes.fromhex(value) if isinstance(value, str) else b""
    except ValueError:
        raw = b""
    if len(raw) != 32:
        raise InputError(f"keys: {field} in {str(path)!r}: expected 64 hex digits")
    return raw


def load_keyring(directory: str | os.PathLike[str]) -> Keyring:
    path = Path(directory) / KEYRING_FILE
    data = _read_json(path, "keyring")
    if data.get("format") != KEYRING_FORMAT or not isinstance(data.get("keys"), list):
        raise InputError(f"keys: {str(path)!r}: expected format {KEYRING_FORMAT!r} with a list 'keys'")
    keys: dict[int, tuple[str, nacl.signing.VerifyKey]] = {}
    for entry in data["keys"]:
        key_id, role = (entry.get("id"), entry.get("role")) if isinstance(entry, dict) else (None, None)
        if not isinstance(key_id, int) or isinstance(key_id, bool) or not 1 <= key_id <= 255:
            raise InputError(f"keys: a key id in {str(path)!r}: expected an integer 1..255, got {key_id!r}")
        if role not in SIGNING_ROLES:
            raise InputError(f"keys: key {key_id} in {str(path)!r}: expected a role among "
                             f"{', '.join(SIGNING_ROLES)}, got {role!r}")
        if key_id in keys:
            raise InputError(f"keys: key id {key_id} appears twice in {str(path)!r}")
        public = _hex32(entry.get("public"), f"key {key_id} public", path)
        keys[key_id] = (role, nacl.signing.VerifyKey(public))
    return Keyring(keys)


def load_identity(directory: str | os.PathLike[str], role: str, ring: Keyring | None = None) -> Identity:
    """``role``'s private key from ``DIR/<role>.key``; it must match its entry in the keyring."""
    path = key_path(Path(directory), role)
    data = _read_json(path, f"{role} key file", private=True)
    if data.get("format") != KEY_FORMAT or data.get("role") != role:
        raise InputError(f"keys: {str(path)!r}: expected format {KEY_FORMAT!r} for role {role!r}")
    key_id = data.get("id")
    if not isinstance(key_id, int) or isinstance(key_id, bool) or not 1 <= key_id <= 255:
        raise InputError(f"keys: id in {str(path)!r}: expected an integer 1..255, got {key_id!r}")
    identity = Identity(role, key_id, nacl.signing.SigningKey(_hex32(data.get("seed"), "seed", path)))
    ring = ring if ring is not None else load_keyring(directory)
    entry = ring.keys.get(key_id)
    if entry is None or entry[0] != role or bytes(entry[1]) != bytes(identity.key.verify_key):
        raise InputError(f"keys: {str(path)!r} (id {key_id}) does not match its entry in {KEYRING_FILE}; "
                         "the consumers would refuse everything it signs")
    return identity


def load_keys(directory: str | os.PathLike[str], role: str | None) -> KeyMaterial:
    """The keyring of ``directory`` and, unless ``role`` is None, that role's own key."""
    ring = load_keyring(directory)
    return KeyMaterial(load_identity(directory, role, ring) if role else None, ring)


def _write_atomic(path: Path, data: dict, mode: int) -> None:
    """``data`` as JSON in ``path``, whole or not at all, never written through a symlink.

    The text goes to a new file of a random name in the same directory, created by ``mkstemp``
    (``O_CREAT | O_EXCL``: a file or symlink already there is never opened, unlike one planted at a
    fixed ``.tmp`` name), and is then renamed over ``path``; a rename replaces a symlink at ``path``
    itself rather than follow it.
    """
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            os.fchmod(f.fileno(), mode)
            json.dump(data, f, indent=1)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())  # the rename never makes a file visible whose text is not on disk
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _write_private(path: Path, data: dict) -> None:
    _write_atomic(path, data, 0o600)


def _write_ring(directory: Path, keys: list[dict]) -> None:
    _write_atomic(directory / KEYRING_FILE,
                  {"format": KEYRING_FORMAT, "keys": sorted(keys, key=lambda e: e["id"])}, 0o644)


def _new_key(directory: Path, role: str, key_id: int) -> dict:
    key = nacl.signing.SigningKey.generate()
    _write_private(key_path(directory, role),
                   {"format": KEY_FORMAT, "id": key_id, "role": role, "seed": bytes(key).hex()})
    return {"id": key_id, "role": role, "public": bytes(key.verify_key).hex()}


def new_keys(directory: str | os.PathLike[str], *, force: bool = False) -> dict[str, int]:
    """A fresh signing key per role in ``directory`` (``<role>.key``, private, 0600) and the keyring
    of their public keys (``keyring.json``): ``sdnloop keys new``.

    Parameters
    ----------
    directory : path
        The key directory, made if need be (``sdnloop.run_live(keys=)`` signs with it,
        ``sdnloop.check_log(keyring=)`` verifies with it).
    force : bool, default False
        Replace the keys of a directory that has a keyring already.

    Returns
    -------
    dict of str to int
        Each role's key id.

    Raises
    ------
    InputError
        The directory has a keyring and ``force`` is not set.
    """
    d = Path(directory)
    if (d / KEYRING_FILE).exists() and not force:
        raise InputError(f"keys: {str(d / KEYRING_FILE)!r} exists; rotate a role's key instead, "
                         "or pass --force to replace every key")
    d.mkdir(parents=True, exist_ok=True)
    entries = [_new_key(d, role, i) for i, role in enumerate(SIGNING_ROLES, start=1)]
    _write_ring(d, entries)
    return {e["role"]: e["id"] for e in entries}


def _ring_entries(d: Path) -> list[dict]:
    load_keyring(d)  # validated first
    return list(json.loads((d / KEYRING_FILE).read_text())["keys"])


def rotate_key(directory: str | os.PathLike[str], role: str) -> int:
    """A new key for ``role`` under a new id, added to the keyring; the old id stays accepted
    until :func:`retire_key`: ``sdnloop keys rotate DIR ROLE``.

    Parameters
    ----------
    directory : path
        A key directory made by :func:`new_keys`.
    role : str
        The role whose key is replaced (``plant``, ``controller``, ...: one of the signing roles).

    Returns
    -------
    int
        The new key's id (its ``<role>.key`` now holds it; services started after this sign with it).

    Raises
    ------
    InputError
        Not a signing role, no valid keyring in ``directory``, or every key id in use.
    """
    if role not in SIGNING_ROLES:
        raise InputError(f"role: expected one of {', '.join(SIGNING_ROLES)}, got {role!r}")
    d = Path(directory)
    entries = _ring_entries(d)
    used = {e["id"] for e in entries}
    free = [i for i in range(1, 256) if i not in used]
    if not free:
        raise InputError("keys: all 255 key ids are in use; retire old ones first")
    new_id = max(used, default=0) + 1 if max(used, default=0) < 255 else free[0]
    entries.append(_new_key(d, role, new_id))
    _write_ring(d, entries)
    return new_id


def retire_key(directory: str | os.PathLike[str], key_id: int) -> str:
    """Remove key ``key_id`` from the keyring, so that nothing it signs verifies any more:
    ``sdnloop keys retire DIR ID``.

    Parameters
    ----------
    directory : path
        A key directory made by :func:`new_keys`.
    key_id : int
        The id to retire (1..255), an old one: a role's current key is refused.

    Returns
    -------
    str
        The role the retired key belonged to.

    Raises
    ------
    InputError
        Not a key id, no such id in the keyring, or the role's current key (rotate first).
    """
    if isinstance(key_id, bool) or not isinstance(key_id, int) or not 1 <= key_id <= 255:
        raise InputError(f"key_id: expected a key id 1..255, got {key_id!r}")
    d = Path(directory)
    entries = _ring_entries(d)
    gone = [e for e in entries if e["id"] == key_id]
    if not gone:
        raise InputError(f"keys: no key id {key_id} in {str(d / KEYRING_FILE)!r}")
    role = gone[0]["role"]
    try:
        current = json.loads(key_path(d, role).read_text()).get("id")
    except (OSError, ValueError):
        current = None
    if current == key_id:
        raise InputError(f"keys: key {key_id} is {role}'s current key ({role}.key); rotate first")
    _write_ring(d, [e for e in entries if e["id"] != key_id])
    return role
