"""Per-run link keys: identities sign once, at the start; every control packet then carries a MAC.

    announcement(name) = Ed25519-Sign(sk_role, keys_context || loop, t0, run_id, epoch, name, pk_name)
    keys_context        = "sdnloop run" 0x00 loop 0x00 f64 t0 "keys" 0x00
    K_link              = BLAKE2b-256(X25519(sk_a, pk_b) || "sdnloop link" || run_id || loop || f64 t0
                                      || link || pk_producer || pk_receiver)
    tag                 = BLAKE2b-128(packet bytes before the tag, key = K_link)

Each process of a run makes a fresh X25519 key pair and announces its public half under each of its
names (``plant``, ``controller``, ``actuator``, ``pathsim-<i>`` per flow it shapes), signed with its
role's long-term Ed25519 identity (:mod:`sdnloop.wire.auth`) and bound to the loop, ``t0`` and the
run id, 16 random bytes the plant draws for each run and every other announcement repeats. A link is
one direction between two names (:func:`links_of`); both of its ends derive the same 32-byte key
from their Diffie-Hellman secret and the link's transcript, and nobody else can: a key per
producer *and* receiver, so that the pathsim process, which receives the controller's copies, cannot
forge one to the actuator (DDS-Security's receiver-specific MACs). A command copy carries two tags,
the controller's for the actuator (``command``) and one for its next hop: for the shaper on ``tx``
(``tx/<i>``), replaced by the shaper's own on ``rx`` (``rx/<i>``), which proves the copy went
through the shaper. A packet of another run, another loop, or a role that is not its link's
producer fails its tag (``bad_mac``).

Keyed BLAKE2b is in the standard library and costs about 1 us per packet here, against about
120 us for an Ed25519 signature and its check (``docs/security.md`` has the choice and the figures).
:class:`RunKeys` is the exchange's rule, sans-IO: it makes the announcements and takes the peers'
(bytes in, keys or a refusal reason out); ``sdnloop.service.key_exchange`` moves them over Zenoh.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import struct
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

import nacl.bindings
import nacl.public

from sdnloop.wire.auth import Identity, Keyring, run_context
from sdnloop.wire.keys import check_loop, role_of_source
from sdnloop.wire.packets import WireError, pack_announcement, unpack_announcement

TAG_BYTES = 16
RUN_ID_BYTES = 16
#: Why a receiver refuses a packet's tag (besides the ones in sdnloop.wire.auth.AUTH_REASONS).
MAC_REASONS = frozenset({"unsigned", "no_key", "bad_mac"})
#: Why an announcement is refused.
ANNOUNCEMENT_REASONS = frozenset({"malformed", "wrong_loop", "wrong_run", "stale_t0", "not_a_peer",
                                  "replayed", "unsigned", "unknown_key", "wrong_role", "bad_signature"})
_ZERO_TAG = bytes(TAG_BYTES)


def keys_context(loop: str, t0: float) -> bytes:
    """What an announcement is signed under: the run's context (loop and ``t0``) and ``keys``."""
    return run_context(loop, t0) + b"keys\0"


def links_of(names: Iterable[str], m: int) -> dict[str, tuple[str, str]]:
    """The links (``link -> (producer, receiver)``) that have one of ``names`` at an end, in a loop
    of ``m`` flows: ``state`` plant -> controller, ``command`` controller -> actuator, ``apply``
    actuator -> plant, ``tx/<i>`` controller -> pathsim-<i>, ``rx/<i>`` pathsim-<i> -> actuator."""
    every = {"state": ("plant", "controller"), "command": ("controller", "actuator"),
             "apply": ("actuator", "plant")}
    for i in range(1, m + 1):
        every[f"tx/{i}"] = ("controller", f"pathsim-{i}")
        every[f"rx/{i}"] = (f"pathsim-{i}", "actuator")
    mine = set(names)
    return {link: ends for link, ends in every.items() if mine & set(ends)}


class LinkMacs:
    """The tags of one process's links: ``tag(link, data)`` and ``failure(link, data, tag)``.

    ``keys`` (link -> 32-byte key) is filled by the key exchange as the peers announce, and replaced
    whole for a link whose peer announces again (a restarted service): a dict's item is read and set
    atomically, so the cores read it without a lock. A tag made before a link has a key is all
    zeros, counted in ``untagged``; its receiver refuses it. Each key's keyed hasher is prepared
    once and copied per tag (a third cheaper than keying BLAKE2b per packet)."""

    __slots__ = ("_prepared", "keys", "untagged")

    def __init__(self, keys: dict[str, bytes] | None = None) -> None:
        self.keys: dict[str, bytes] = dict(keys or {})
        self._prepared: dict[str, tuple[bytes, Any]] = {}  # link -> (its key, BLAKE2b keyed with it)
        self.untagged = 0

    def _hasher(self, link: str, key: bytes) -> Any:
        """``link``'s hasher keyed with ``key``, prepared on first use or when the key changed."""
        prepared = (key, hashlib.blake2b(key=key, digest_size=TAG_BYTES))
        self._prepared[link] = prepared
        return prepared[1]

    # tag and failure inline the prepared hasher's lookup: they run about six times per copy
    def tag(self, link: str, data: bytes) -> bytes:
        key = self.keys.get(link)
        if key is None:
            self.untagged += 1
            return _ZERO_TAG
        prepared = self._prepared.get(link)
        h = (prepared[1] if prepared is not None and prepared[0] is key else self._hasher(link, key)).copy()
        h.update(data)
        return h.digest()

    def failure(self, link: str, data: bytes, tag: bytes | None) -> str | None:
        """None if ``tag`` is ``link``'s tag of ``data``, else why not (:data:`MAC_REASONS`)."""
        if tag is None:
            return "unsigned"
        key = self.keys.get(link)
        if key is None:
            return "no_key"
        prepared = self._prepared.get(link)
        h = (prepared[1] if prepared is not None and prepared[0] is key else self._hasher(link, key)).copy()
        h.update(data)
        return None if hmac.compare_digest(tag, h.digest()) else "bad_mac"


def mac_failure(macs: LinkMacs | None, link: str, data: bytes, tag: bytes | None) -> str | None:
    """Why a packet fails its tag on ``link``; None when it passes or authentication is off."""
    return None if macs is None else macs.failure(link, data, tag)


class RunKeys:
    """One process's side of a run's key agreement (sans-IO).

    ``names``: what it announces itself as (none: it only listens, as the recorder does);
    ``identity`` signs its announcements; ``keyring`` checks the peers'. The plant draws the run id;
    every other process takes it from the plant's announcement (announcements of others that come
    first wait for it). ``t0`` None: the process learns ``t0`` too from the plant's announcement,
    signed by the plant's identity for that ``t0``, if ``accept_t0(t0)`` (a service refuses a run
    that is over, or begun when it may not join: an announcement replayed from an earlier run).
    :meth:`on_announcement` returns None when an announcement was taken (a peer's links have keys
    in :attr:`macs`), else the reason it was refused."""

    def __init__(self, loop: str, t0: float | None, names: Iterable[str], m: int, identity: Identity | None,
                 keyring: Keyring, accept_t0: Callable[[float], bool] | None = None) -> None:
        self.loop = check_loop(loop)
        self.t0: float | None = None if t0 is None else float(t0)
        self.accept_t0 = accept_t0
        self.names = list(names)
        self.links = links_of(self.names, m)
        self.peers = sorted({end for ends in self.links.values() for end in ends} - set(self.names))
        self.identity, self.keyring = identity, keyring
        self._private = nacl.public.PrivateKey.generate()
        self.public = self._private.public_key.encode()
        # when this key pair was made (Unix ns): a peer takes a name's newest announcement only, so
        # one replayed from a process that has since restarted does not bring its old key back
        self.epoch = time.time_ns()
        self._epochs: dict[str, int] = {}  # peer name -> the epoch of the announcement taken
        if "plant" in self.names and self.t0 is None:
            raise ValueError("the plant fixes t0: it cannot learn it")
        self.run_id: bytes | None = os.urandom(RUN_ID_BYTES) if "plant" in self.names else None
        self.macs = LinkMacs()
        self.announced: dict[str, bytes] = {}  # peer name -> its public key, as taken
        self._pending: dict[str, bytes] = {}  # announcements that came before the plant's
        self._lock = threading.Lock()  # announcements may come on several Zenoh threads
        self.refused: dict[str, int] = {}

    @property
    def needs_plant(self) -> bool:
        """Whether the run id is still to come (from the plant's announcement)."""
        return self.run_id is None

    def announcement(self, name: str) -> bytes:
        """This process's signed announcement as ``name`` (the run id must be known)."""
        if name not in self.names or self.run_id is None or self.t0 is None or self.identity is None:
            raise ValueError(f"cannot announce {name!r}: not one of {self.names}, or the run id is unknown")
        signer = self.identity.signer(keys_context(self.loop, self.t0))
        return pack_announcement(self.loop, self.t0, self.run_id, self.epoch, name, self.public, signer)

    def missing(self) -> list[str]:
        """The peers whose announcement has not been taken yet."""
        return [p for p in self.peers if p not in self.announced]

    def on_announcement(self, payload: bytes) -> str | None:
        with self._lock:
            reason = self._take(payload)
            if reason is not None:
                self.refused[reason] = self.refused.get(reason, 0) + 1
            return reason

    def _take(self, payload: bytes) -> str | None:
        try:
            ann, sig, signed = unpack_announcement(payload)
        except WireError:
            return "malformed"
        if ann.loop != self.loop:
            return "wrong_loop"
        if ann.name in self.names and ann.public == self.public:
            return None  # its own, back from the bus
        if ann.name not in self.peers and not (ann.name == "plant" and self.needs_plant):
            return "not_a_peer"
        if self.t0 is None and ann.name != "plant":
            self._pending[ann.name] = payload  # checked once the plant's gave t0 and the run id
            return None
        if self.t0 is not None and ann.t0 != self.t0:
            return "wrong_run"
        role = role_of_source(ann.name)
        failure = self.keyring.verifier(role, keys_context(self.loop, ann.t0)).failure(
            signed[4] if len(signed) > 4 else 0, signed, sig)
        if failure is not None:
            return failure
        if self.t0 is None:  # the plant's, signed for the t0 it names
            if self.accept_t0 is not None and not self.accept_t0(ann.t0):
                return "stale_t0"
            self.t0 = ann.t0
        if self.run_id is None:
            if ann.name != "plant":
                self._pending[ann.name] = payload  # checked again once the run id is known
                return None
            self.run_id = ann.run_id
        elif ann.run_id != self.run_id:
            return "wrong_run"
        if ann.name in self.peers:
            newest = self._epochs.get(ann.name)
            if newest is not None and ann.epoch <= newest:  # the same one again is no news
                same = ann.epoch == newest and self.announced.get(ann.name) == ann.public
                return None if same else "replayed"
            self._epochs[ann.name] = ann.epoch
            self._derive(ann.name, ann.public)
        pending, self._pending = self._pending, {}
        for held in pending.values():  # those that came before the plant's, now that the run id is known
            reason = self._take(held)
            if reason is not None:
                self.refused[reason] = self.refused.get(reason, 0) + 1
        return None

    def _derive(self, peer: str, public: bytes) -> None:
        shared = nacl.bindings.crypto_scalarmult(self._private.encode(), public)
        assert self.run_id is not None and self.t0 is not None
        for link, (producer, receiver) in self.links.items():
            if peer not in (producer, receiver):
                continue
            pk_p, pk_r = (self.public, public) if peer == receiver else (public, self.public)
            self.macs.keys[link] = link_key(shared, self.run_id, self.loop, self.t0, link, pk_p, pk_r)
        self.announced[peer] = public


def agree(processes: Iterable[RunKeys]) -> None:
    """Carry out a run's key agreement between ``processes`` in memory (one process, a test, a
    benchmark): each takes every other's announcements, the plant's first."""
    runs = sorted(processes, key=lambda r: "plant" not in r.names)
    announcements = [(run, run.announcement(name)) for run in runs[:1] for name in run.names]
    for run in runs[1:]:
        for _, payload in announcements:
            run.on_announcement(payload)
    for run in runs:
        for name in run.names:
            payload = run.announcement(name)
            for other in runs:
                if other is not run:
                    other.on_announcement(payload)


def link_key(shared: bytes, run_id: bytes, loop: str, t0: float, link: str, pk_producer: bytes,
             pk_receiver: bytes) -> bytes:
    """``K_link`` (the module's docstring) from the X25519 secret of the link's two ends."""
    transcript = (b"sdnloop link\0" + run_id + loop.encode("ascii") + b"\0" + struct.pack(">d", t0)
                  + link.encode("ascii") + b"\0" + pk_producer + pk_receiver)
    return hashlib.blake2b(shared + transcript, digest_size=32).digest()
