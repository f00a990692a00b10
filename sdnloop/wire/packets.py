"""The loop's packets on the wire: one compact binary codec per packet.

The paper's loop (Section III-A, Fig. 2): the sensor sends ``x_k`` to the decision-maker at ``kh``,
the decision-maker sends ``m`` copies of ``u_k``, copy ``i`` over flow ``i``, and the actuator
applies the first copy that arrived by ``kh + dh`` (or zero) and tells the plant. Three packets:

- :class:`StateSample` ``(loop, k, seq, t, x)``: plant -> controller;
- :class:`CommandCopy` ``(loop, k, flow, seq, t_send, u)``: controller -> shaper -> actuator (the
  shaper forwards the same bytes);
- :class:`ApplyPacket` ``(loop, k, seq, t_deadline, t_applied, applied, flow, u)``: actuator -> plant;
- the start answer ``(loop, t0)``: plant -> a service asking for the run's ``t0``;
- a log batch ``(loop, batch, final, prev, records)``: a service -> the recorder, one link of the
  source's hash chain (:func:`log_chain_hash`), each record framed as ``(topic, log_ns, bytes)``.

Layout, every integer unsigned big-endian, every float IEEE-754 binary64 big-endian::

    header   "SL" | u8 version = 3 | u8 kind | u8 key_id | u8 len(loop) | loop (ASCII)
    state    kind 1:  u64 k | u64 seq | f64 t | u16 n | f64 x[n]
    command  kind 2:  u64 k | u16 flow | u64 seq | f64 t_send | u16 q | f64 u[q]
                      signed only: | u16 m | m x (u16 flow_j | 16 bytes c_j) | 16 bytes nonce
    apply    kind 3:  u64 k | u64 seq | f64 t_deadline | f64 t_applied | u8 applied | u16 flow (0: none)
                      | u16 q | f64 u[q]
    start    kind 4:  f64 t0
    log      kind 5:  u64 batch | u8 flags (bit 0: final) | 32 bytes prev | u32 count
                      | count x (u8 len(topic) | topic (ASCII) | u64 log_ns | u32 len | len bytes)
    sig      64 bytes, the Ed25519 signature by key ``key_id`` of the context and everything
             before it (:mod:`sdnloop.wire.auth`); present exactly when key_id != 0 (0: unsigned)

so a packet is authenticated in one call over its own bytes, the signature covers every field a
consumer acts on (``seq`` included), and the header binds it to its kind, its version and its
loop. The ``m`` copies of a command share one signature, so the controller signs once per ``k`` and
a consumer verifies once per ``k`` (a signature it has verified over the same bytes is not verified
again: :class:`sdnloop.wire.auth.Verifier`); each copy's flow is bound by a hash commitment under
that signature (:func:`pack_copies`): the signed table holds, per flow ``j``, ``c_j = BLAKE2b-128(
nonce_j)`` for a fresh random ``nonce_j``, and copy ``j`` alone reveals ``nonce_j``. The signature
covers the copy with its ``flow`` and ``nonce`` zeroed; a decoder requires the copy's nonce to open
its flow's commitment (``bad_flow`` otherwise). A copy moved to another flow therefore fails unless
it is that flow's own genuine copy: as binding as a signature per copy, at one hash per copy.

Decoding never trusts the sender: a packet that is not exactly one of these raises
:class:`WireError` with one short ``reason`` (see :data:`REASONS`) and a message naming the field.
Each packet is one typed struct (:class:`StateSample`, :class:`CommandCopy`, :class:`ApplyPacket`,
:class:`StartAnswer`, :class:`LogBatchPacket`), what ``unpack_*`` return with the signature and the
bytes it covers; ``pack_*`` take the fields (the services' hot path builds no struct to send).

State, command, apply and log packets are signed under the run's context (loop and ``t0``), so a
packet of another run does not verify; the start answer, which a service needs before it knows
``t0``, under the nonce of the query it answers, so an old answer cannot be replayed.
"""

from __future__ import annotations

import hashlib
import math
import os
import struct
from functools import cache
from typing import Any, NamedTuple

from sdnloop.errors import SdnloopError
from sdnloop.wire.auth import SIGNATURE_BYTES, Signer
from sdnloop.wire.keys import check_loop

MAGIC = b"SL"
VERSION = 3
KIND_STATE, KIND_COMMAND, KIND_APPLY, KIND_START, KIND_LOG = 1, 2, 3, 4, 5
KINDS = {KIND_STATE: "state", KIND_COMMAND: "command", KIND_APPLY: "apply", KIND_START: "start",
         KIND_LOG: "log"}
SIG_BYTES = SIGNATURE_BYTES
#: Largest control packet a decoder accepts; a command with q = 1024 inputs is about 8 kB.
MAX_PAYLOAD_BYTES = 64 * 1024
#: Largest log batch: a service sends at most 1 MiB of records per batch
#: (sdnloop.service.log_stream.BATCH_BYTES) and one record is at most a few tens of kB (vectors of
#: 1024 numbers), so 2 MiB is ample.
MAX_LOG_BYTES = 2 * 1024 * 1024
#: Largest vector (``x`` or ``u``) a packet may carry.
MAX_VECTOR_LENGTH = 1024
#: Largest ``k`` or ``seq`` (exact in a double, and in every JSON library's integers, for the log).
MAX_COUNTER = 2**53

REASONS = frozenset({"wrong_type", "oversized", "truncated", "bad_magic", "bad_version", "wrong_kind",
                     "bad_loop", "out_of_range", "non_finite", "wrong_length",
                     "trailing_bytes", "bad_flow"})
#: Most copies a command may be sent as (entries in a signed copy's flow table).
MAX_FLOWS = 64
NONCE_BYTES = 16

_HEAD = struct.Struct(">2sBBBB")
_STATE = struct.Struct(">QQdH")
_COMMAND = struct.Struct(">QHQdH")
_K_FLOW = struct.Struct(">QH")  # the head of a command's body: k and the flow the copy goes on
_COMMAND_REST = struct.Struct(">QdH")
_APPLY = struct.Struct(">QQddBHH")
_START = struct.Struct(">d")
_LOG = struct.Struct(">QB32sI")  # batch, flags, prev, count
_LOG_RECORD = struct.Struct(">QI")  # a record's log time and length, after its topic
_FLOW_COUNT = struct.Struct(">H")
_FLOW_ENTRY = struct.Struct(f">H{NONCE_BYTES}s")
_ZERO_NONCE = bytes(NONCE_BYTES)


class WireError(SdnloopError, ValueError):
    """A payload that is not a valid packet; ``reason`` is a short code, the message says why."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)


# One typed struct per packet (a named tuple: a field by name, immutable, a tuple's cost to build,
# which matters on the hot path where every copy is unpacked). ``unpack_*`` return the packet with
# its signature and the bytes the signature covers: ``(packet, sig, signed)``. Vectors are tuples;
# a packet built with a list holds it as a tuple, so a packet built by hand equals its round trip.

class _StateFields(NamedTuple):
    loop: str
    k: int
    seq: int
    t: float
    x: tuple[float, ...]


class StateSample(_StateFields):
    """Sample ``x_k`` of loop ``loop`` taken at model time ``t`` (= ``kh`` for an exact sampler)."""

    __slots__ = ()

    def __new__(cls, loop: str, k: int, seq: int, t: float, x) -> StateSample:
        return super().__new__(cls, loop, k, seq, t, tuple(x))


class _CommandFields(NamedTuple):
    loop: str
    k: int
    flow: int
    seq: int
    t_send: float
    u: tuple[float, ...]


class CommandCopy(_CommandFields):
    """Copy ``flow`` (1..m) of command ``u_k``, sent at model time ``t_send``."""

    __slots__ = ()

    def __new__(cls, loop: str, k: int, flow: int, seq: int, t_send: float, u) -> CommandCopy:
        return super().__new__(cls, loop, k, flow, seq, t_send, tuple(u))


class _ApplyFields(NamedTuple):
    loop: str
    k: int
    seq: int
    t_deadline: float
    t_applied: float
    applied: bool
    flow: int | None
    u: tuple[float, ...]


class ApplyPacket(_ApplyFields):
    """The input the actuator applied at the deadline of ``k`` (zeros, or the safe input, on a dropout)."""

    __slots__ = ()

    def __new__(cls, loop: str, k: int, seq: int, t_deadline: float, t_applied: float, applied: bool,
                flow: int | None, u) -> ApplyPacket:
        return super().__new__(cls, loop, k, seq, t_deadline, t_applied, applied, flow, tuple(u))


class StartAnswer(NamedTuple):
    """The plant's answer on the start key: loop ``loop`` runs from wall instant ``t0`` (Unix s)."""

    loop: str
    t0: float


#: One log record in a batch: its topic, its log time (Unix ns) and its bytes (the record's body,
#: which the chain does not read: JSON today).
LogRecordFrame = tuple[str, int, bytes]


class LogBatchPacket(NamedTuple):
    """Batch number ``batch`` of a service's log records: ``final`` for the source's last one,
    ``prev`` the chain hash of the batch before it (zeros for batch 0), ``records`` in order, and
    ``records_at`` the offset of the first record's frame in the signed bytes (the batch's head,
    everything before it, is what a log stores beside its records: docs/log-format.md)."""

    loop: str
    batch: int
    final: bool
    prev: bytes
    records: tuple[LogRecordFrame, ...]
    records_at: int


# -- packing (the services' hot path: no model, one bytes object) ---------------------------------

@cache
def _vector(n: int) -> struct.Struct:
    return struct.Struct(f">{n}d")


@cache
def _loop_head(loop: str, kind: int, key_id: int) -> bytes:
    raw = check_loop(loop).encode("ascii")
    return _HEAD.pack(MAGIC, VERSION, kind, key_id, len(raw)) + raw


def _key_id(signer: Signer | None) -> int:
    return signer.key_id if signer is not None else 0


def _finish(body: bytes, signer: Signer | None) -> bytes:
    return body + signer(body) if signer is not None else body


def _check_vector(name: str, v) -> None:
    if not 1 <= len(v) <= MAX_VECTOR_LENGTH:
        raise WireError("wrong_length", f"{name}: expected 1..{MAX_VECTOR_LENGTH} numbers, got {len(v)}")


def pack_state(loop: str, k: int, seq: int, t: float, x, signer: Signer | None = None) -> bytes:
    """A :class:`StateSample` on the wire, signed when ``signer`` is given. ``ValueError`` if not finite."""
    _check_vector("x", x)
    if not (math.isfinite(t) and all(map(math.isfinite, x))):
        raise WireError("non_finite", "t and x must be finite")
    body = (_loop_head(loop, KIND_STATE, _key_id(signer))
            + _STATE.pack(k, seq, t, len(x)) + _vector(len(x)).pack(*x))
    return _finish(body, signer)


def pack_command(loop: str, k: int, flow: int, seq: int, t_send: float, u,
                 signer: Signer | None = None) -> bytes:
    """A :class:`CommandCopy` on the wire, signed when ``signer`` is given. ``ValueError`` if not finite."""
    return pack_copies(loop, k, [flow], seq, t_send, u, signer)[0]


def pack_copies(loop: str, k: int, flows, seq: int, t_send: float, u,
                signer: Signer | None = None) -> list[bytes]:
    """One copy of command ``u_k`` per flow in ``flows``. Signed (``signer`` given), the copies share
    one signature over the command and a table of one commitment per flow, and copy ``j`` carries
    the nonce that opens flow ``j``'s: one signing per command, each copy bound to its flow."""
    _check_vector("u", u)
    if not (math.isfinite(t_send) and all(map(math.isfinite, u))):
        raise WireError("non_finite", "t_send and u must be finite")
    head = _loop_head(loop, KIND_COMMAND, _key_id(signer))
    rest = _COMMAND_REST.pack(seq, t_send, len(u)) + _vector(len(u)).pack(*u)
    flows = list(flows)
    if signer is None:
        return [head + _K_FLOW.pack(k, flow) + rest for flow in flows]
    if not 1 <= len(flows) <= MAX_FLOWS or len(set(flows)) != len(flows):
        raise WireError("out_of_range", f"flows: expected 1..{MAX_FLOWS} distinct flows, got {flows}")
    drawn = os.urandom(NONCE_BYTES * len(flows))  # one system call for the m nonces
    nonces = [drawn[i:i + NONCE_BYTES] for i in range(0, len(drawn), NONCE_BYTES)]
    table = _FLOW_COUNT.pack(len(flows)) + b"".join(
        _FLOW_ENTRY.pack(flow, _commitment(nonce)) for flow, nonce in zip(flows, nonces, strict=True))
    sig = signer(head + _K_FLOW.pack(k, 0) + rest + table + _ZERO_NONCE)
    return [head + _K_FLOW.pack(k, flow) + rest + table + nonce + sig
            for flow, nonce in zip(flows, nonces, strict=True)]


def _commitment(nonce: bytes) -> bytes:
    return hashlib.blake2b(nonce, digest_size=NONCE_BYTES, person=b"sdnloop flow").digest()


def pack_apply(loop: str, k: int, seq: int, t_deadline: float, t_applied: float, applied: bool,
               flow: int | None, u, signer: Signer | None = None) -> bytes:
    """An :class:`ApplyPacket` on the wire, signed when ``signer`` is given."""
    _check_vector("u", u)
    if not (math.isfinite(t_deadline) and math.isfinite(t_applied) and all(map(math.isfinite, u))):
        raise WireError("non_finite", "times and u must be finite")
    body = (_loop_head(loop, KIND_APPLY, _key_id(signer))
            + _APPLY.pack(k, seq, t_deadline, t_applied, int(bool(applied)), flow or 0, len(u))
            + _vector(len(u)).pack(*u))
    return _finish(body, signer)


def pack_start(loop: str, t0: float, signer: Signer | None = None) -> bytes:
    """The answer on the start key: the run's ``t0`` (Unix seconds), signed when ``signer`` is given."""
    if not (math.isfinite(t0) and t0 > 0):
        raise WireError("non_finite", f"t0: expected Unix seconds > 0, got {t0!r}")
    head = _loop_head(loop, KIND_START, _key_id(signer))
    return _finish(head + _START.pack(t0), signer)


# -- unpacking ---------------------------------------------------------------------------------------

def as_bytes(payload: Any, limit: int = MAX_PAYLOAD_BYTES) -> bytes:
    """``payload`` (bytes, bytearray, memoryview or a Zenoh ``ZBytes``) as bytes, at most ``limit``."""
    if isinstance(payload, memoryview | bytearray):
        payload = bytes(payload)
    elif hasattr(payload, "to_bytes") and not isinstance(payload, bytes | str | int):  # zenoh.ZBytes
        payload = payload.to_bytes()
    if not isinstance(payload, bytes):
        raise WireError("wrong_type", f"expected bytes, got {type(payload).__name__}")
    if len(payload) > limit:
        raise WireError("oversized", f"{len(payload)} bytes, at most {limit}")
    return payload


def _head(raw: bytes, kind: int) -> tuple[str, int, int]:
    """``(loop, key_id, offset of the body)`` of a packet of ``kind``."""
    if len(raw) < _HEAD.size + 1:
        raise WireError("truncated", f"{len(raw)} bytes: shorter than a packet header")
    magic, version, got, key_id, n = _HEAD.unpack_from(raw)
    if magic != MAGIC:
        raise WireError("bad_magic", f"starts with {magic!r}, expected {MAGIC!r}")
    if version != VERSION:
        raise WireError("bad_version", f"version {version}, expected {VERSION}")
    if got != kind:
        raise WireError("wrong_kind", f"a {KINDS.get(got, f'kind-{got}')} packet, expected a {KINDS[kind]}")
    end = _HEAD.size + n
    loop_raw = raw[_HEAD.size:end]
    if len(loop_raw) < n:
        raise WireError("truncated", "the loop id is cut short")
    try:
        loop = loop_raw.decode("ascii")
        check_loop(loop)
    except (UnicodeDecodeError, ValueError):
        raise WireError("bad_loop", f"loop id {loop_raw[:64]!r} is not 1-64 letters, digits, '_' or '-'") \
            from None
    return loop, key_id, end


def _vector_at(raw: bytes, off: int, n: int, name: str, key_id: int,
               expected: int | None, trailer: int = 0) -> tuple[tuple[float, ...], bytes | None]:
    """The ``n`` floats at ``off`` and the signature after them and ``trailer`` more bytes; the
    packet must end exactly there, and ``n`` must be ``expected`` when that is given (the
    consumer's own n or q)."""
    _check_length(name, n)
    end = off + 8 * n + trailer
    total = end + (SIG_BYTES if key_id else 0)
    if len(raw) < total:
        raise WireError("truncated", f"{len(raw)} bytes, the packet says {total}")
    if len(raw) > total:
        raise WireError("trailing_bytes", f"{len(raw) - total} bytes after the packet")
    if expected is not None and n != expected:
        raise WireError("wrong_length", f"{name}: expected {expected} numbers, got {n}")
    v = _vector(n).unpack_from(raw, off)
    if not all(map(math.isfinite, v)):
        raise WireError("non_finite", f"{name} holds NaN or infinity")
    return v, (raw[end:] if key_id else None)


def _check_length(name: str, n: int) -> None:
    if not 1 <= n <= MAX_VECTOR_LENGTH:
        raise WireError("wrong_length", f"{name}: {n} numbers, expected 1..{MAX_VECTOR_LENGTH}")


def _counter(name: str, value: int) -> None:
    if value > MAX_COUNTER:
        raise WireError("out_of_range", f"{name}={value} exceeds {MAX_COUNTER}")


def _time(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise WireError("non_finite", f"{name} is not a finite number")


def unpack_state(payload: Any, n: int | None = None) -> tuple[StateSample, bytes | None, bytes]:
    """``(sample, sig, signed)`` of a state packet (``sig`` None if unsigned, ``signed`` the bytes
    it covers); ``n``, if given, is the required length of ``x``."""
    raw = as_bytes(payload)
    loop, key_id, off = _head(raw, KIND_STATE)
    if len(raw) < off + _STATE.size:
        raise WireError("truncated", "shorter than a state packet")
    k, seq, t, size = _STATE.unpack_from(raw, off)
    _counter("k", k)
    _counter("seq", seq)
    _time("t", t)
    x, sig = _vector_at(raw, off + _STATE.size, size, "x", key_id, n)
    return _STATE_MAKE((loop, k, seq, t, x)), sig, (raw[:-SIG_BYTES] if sig is not None else raw)


def unpack_command(payload: Any, q: int | None = None) -> tuple[CommandCopy, bytes | None, bytes]:
    """``(copy, sig, signed)`` of a command packet: ``sig`` the 64 bytes (None if unsigned) and
    ``signed`` the bytes it covers (the copy without its signature, flow and nonce zeroed); ``q``,
    if given, is the required length of ``u``."""
    raw = as_bytes(payload)
    loop, key_id, off, (k, flow, seq, t_send, size) = _command_header(raw)
    _counter("seq", seq)
    if flow < 1:
        raise WireError("out_of_range", "flow=0, expected 1..65535")
    if not key_id:
        u, _ = _vector_at(raw, off + _COMMAND.size, size, "u", key_id, q)
        return _COMMAND_MAKE((loop, k, flow, seq, t_send, u)), None, raw
    _check_length("u", size)  # before it places the flow table
    table_at = off + _COMMAND.size + 8 * size
    if len(raw) < table_at + _FLOW_COUNT.size:
        raise WireError("truncated", f"{len(raw)} bytes, shorter than a signed command's flow table")
    (m,) = _FLOW_COUNT.unpack_from(raw, table_at)
    if not 1 <= m <= MAX_FLOWS:
        raise WireError("out_of_range", f"flow table of {m} entries, expected 1..{MAX_FLOWS}")
    nonce_at = table_at + _FLOW_COUNT.size + m * _FLOW_ENTRY.size
    u, sig = _vector_at(raw, off + _COMMAND.size, size, "u", key_id, q,
                        trailer=nonce_at + NONCE_BYTES - table_at)
    nonce = raw[nonce_at:nonce_at + NONCE_BYTES]
    committed = next((c for f, c in _FLOW_ENTRY.iter_unpack(raw[table_at + _FLOW_COUNT.size:nonce_at])
                      if f == flow), None)
    if _commitment(nonce) != committed:
        raise WireError("bad_flow", f"the copy's nonce does not open flow {flow}'s commitment")
    flow_at = off + 8  # what the copies' shared signature covers: the copy with flow and nonce zeroed
    return (_COMMAND_MAKE((loop, k, flow, seq, t_send, u)), sig,
            raw[:flow_at] + b"\0\0" + raw[flow_at + 2:nonce_at] + _ZERO_NONCE)


def unpack_apply(payload: Any, q: int | None = None) -> tuple[ApplyPacket, bytes | None, bytes]:
    """``(apply, sig, signed)`` of an apply packet; ``q``, if given, is the required length of ``u``."""
    raw = as_bytes(payload)
    loop, key_id, off = _head(raw, KIND_APPLY)
    if len(raw) < off + _APPLY.size:
        raise WireError("truncated", "shorter than an apply packet")
    k, seq, t_deadline, t_applied, applied, flow, size = _APPLY.unpack_from(raw, off)
    _counter("k", k)
    _counter("seq", seq)
    _time("t_deadline", t_deadline)
    _time("t_applied", t_applied)
    if applied > 1:
        raise WireError("out_of_range", f"applied={applied}, expected 0 or 1")
    if bool(applied) != (flow != 0):
        raise WireError("out_of_range", f"applied={applied} with flow={flow}: an applied input names "
                                        "its flow, a dropout none")
    u, sig = _vector_at(raw, off + _APPLY.size, size, "u", key_id, q)
    packet = _APPLY_MAKE((loop, k, seq, t_deadline, t_applied, bool(applied), flow or None, u))
    return packet, sig, (raw[:-SIG_BYTES] if sig is not None else raw)


def unpack_start(payload: Any) -> tuple[StartAnswer, bytes | None, bytes]:
    """``(answer, sig, signed)`` of a start answer."""
    raw = as_bytes(payload)
    loop, key_id, off = _head(raw, KIND_START)
    total = off + _START.size + (SIG_BYTES if key_id else 0)
    if len(raw) != total:
        raise WireError("truncated" if len(raw) < total else "trailing_bytes",
                        f"{len(raw)} bytes, a start answer has {total}")
    (t0,) = _START.unpack_from(raw, off)
    if not (math.isfinite(t0) and t0 > 0):
        raise WireError("non_finite", "t0 is not a positive finite number")
    sig = raw[-SIG_BYTES:] if key_id else None
    return StartAnswer(loop, t0), sig, (raw[:-SIG_BYTES] if sig is not None else raw)


def peek_command(payload: Any) -> tuple[int, float]:
    """``(k, t_send)`` of what looks like a command copy, reading only its header and two fields.

    For the delay shaper: a network element schedules the packets it carries, it does not judge
    them (the actuator does, in full, signature included). :class:`WireError` if they are not there.
    """
    _, _, _, (k, _, _, t_send, _) = _command_header(as_bytes(payload))
    return k, t_send


def _command_header(raw: bytes) -> tuple[str, int, int, tuple[int, int, int, float, int]]:
    """A command packet's loop, key id, offset of its fields, and ``(k, flow, seq, t_send, size)``
    with ``k`` and ``t_send`` checked."""
    loop, key_id, off = _head(raw, KIND_COMMAND)
    if len(raw) < off + _COMMAND.size:
        raise WireError("truncated", "shorter than a command packet")
    fields = _COMMAND.unpack_from(raw, off)
    _counter("k", fields[0])
    _time("t_send", fields[3])
    return loop, key_id, off, fields


# -- log batches ----------------------------------------------------------------------------------

#: The flag of a source's last batch (the one with its ``stopped`` event).
LOG_FINAL = 1
#: Bytes of a chain hash (BLAKE2b-256).
CHAIN_HASH_BYTES = 32
#: The ``prev`` of a source's batch 0.
CHAIN_START = bytes(CHAIN_HASH_BYTES)


def log_chain_hash(signed: bytes) -> bytes:
    """``h_n = BLAKE2b-256(signed bytes of batch n)`` (everything before its signature): what batch
    ``n + 1`` carries as ``prev``, so each signature covers the whole chain before it."""
    return hashlib.blake2b(signed, digest_size=CHAIN_HASH_BYTES, person=b"sdnloop log").digest()


def log_framing(records) -> bytes:
    """The frames of ``records`` (``(topic, log_ns, bytes)`` each) as a batch carries them."""
    out = []
    for topic, log_ns, data in records:
        raw = topic.encode("ascii")
        if len(raw) > 255:
            raise WireError("wrong_length", f"topic: expected at most 255 characters, got {len(raw)}")
        out.append(bytes((len(raw),)) + raw + _LOG_RECORD.pack(log_ns, len(data)) + data)
    return b"".join(out)


def pack_log(loop: str, batch: int, records, signer: Signer | None = None, *,
             prev: bytes = CHAIN_START, final: bool = False) -> bytes:
    """Batch ``batch`` of log records (``(topic, log_ns, bytes)`` each), after the batch whose chain
    hash is ``prev``; ``final`` for the source's last; signed when ``signer`` is given."""
    records = list(records)
    if len(prev) != CHAIN_HASH_BYTES:
        raise WireError("wrong_length", f"prev: expected {CHAIN_HASH_BYTES} bytes, got {len(prev)}")
    framing = log_framing(records)
    if len(framing) > MAX_LOG_BYTES - 1024:
        raise WireError("oversized", f"{len(framing)} bytes of records, at most {MAX_LOG_BYTES - 1024}")
    body = (_loop_head(loop, KIND_LOG, _key_id(signer))
            + _LOG.pack(batch, LOG_FINAL if final else 0, prev, len(records)) + framing)
    return _finish(body, signer)


class LogBatchHead(NamedTuple):
    """What a log batch says before its records: its key id (0: unsigned), its fields, how many
    records follow, and where the first begins."""

    loop: str
    key_id: int
    batch: int
    final: bool
    prev: bytes
    record_count: int
    records_at: int


def unpack_log_head(raw: bytes) -> LogBatchHead:
    """The head of a log batch (its bytes up to its first record, or the whole batch)."""
    loop, key_id, off = _head(raw, KIND_LOG)
    if len(raw) < off + _LOG.size:
        raise WireError("truncated", "shorter than a log batch")
    batch, flags, prev, count = _LOG.unpack_from(raw, off)
    _counter("batch", batch)
    if flags & ~LOG_FINAL:
        raise WireError("out_of_range", f"flags: expected 0 or {LOG_FINAL}, got {flags}")
    return LogBatchHead(loop, key_id, batch, bool(flags & LOG_FINAL), prev, count, off + _LOG.size)


class LogChain:
    """One source's batches as a chain: :meth:`pack` numbers each from 0 and links it to the one
    before (``prev`` = :func:`log_chain_hash` of its signed bytes), signed with ``signer``."""

    def __init__(self, loop: str, signer: Signer | None = None) -> None:
        self.loop = loop
        self.signer = signer
        self.batches = 0  # the number of the next batch (the recorder refuses one it has seen)
        self.prev = CHAIN_START

    def pack(self, records, final: bool = False) -> bytes:
        """The next batch, of ``records`` (``(topic, log_ns, bytes)`` each); ``final`` for the last."""
        payload = pack_log(self.loop, self.batches, records, self.signer, prev=self.prev, final=final)
        self.prev = log_chain_hash(payload[:-SIG_BYTES] if self.signer is not None else payload)
        self.batches += 1
        return payload


def unpack_log(payload: Any) -> tuple[LogBatchPacket, bytes | None, bytes]:
    """``(batch, sig, signed)`` of a log batch."""
    raw = as_bytes(payload, MAX_LOG_BYTES)
    loop, key_id, batch, final, prev, count, start = unpack_log_head(raw)
    end = len(raw) - (SIG_BYTES if key_id else 0)
    p = start
    records: list[LogRecordFrame] = []
    unpack_record = _LOG_RECORD.unpack_from
    for i in range(count):
        if p >= end:
            raise WireError("truncated", f"{count} records announced, the batch ends after {i}")
        n = raw[p]
        topic_raw = raw[p + 1:p + 1 + n]
        p += 1 + n
        if p + _LOG_RECORD.size > end:
            raise WireError("truncated", f"record {i}: its frame is cut short")
        log_ns, size = unpack_record(raw, p)
        p += _LOG_RECORD.size
        if p + size > end:
            raise WireError("truncated", f"record {i}: {size} bytes announced, fewer left")
        try:
            topic = topic_raw.decode("ascii")
        except UnicodeDecodeError:
            raise WireError("out_of_range", f"record {i}: its topic is not ASCII") from None
        records.append((topic, log_ns, raw[p:p + size]))
        p += size
    if p != end:
        raise WireError("trailing_bytes", f"{end - p} bytes after the batch's {count} records")
    sig = raw[-SIG_BYTES:] if key_id else None
    packet = LogBatchPacket(loop, batch, final, prev, tuple(records), start)
    return packet, sig, (raw[:-SIG_BYTES] if sig is not None else raw)


# -- the typed forms -----------------------------------------------------------------------------------

# decoding builds the struct straight from the fields (its vector is a tuple already)
_STATE_MAKE = StateSample._make
_COMMAND_MAKE = CommandCopy._make
_APPLY_MAKE = ApplyPacket._make


def encode(packet: StateSample | CommandCopy | ApplyPacket, signer: Signer | None = None) -> bytes:
    """A packet on the wire, signed when ``signer`` is given."""
    if isinstance(packet, StateSample):
        return pack_state(packet.loop, packet.k, packet.seq, packet.t, packet.x, signer)
    if isinstance(packet, CommandCopy):
        return pack_command(packet.loop, packet.k, packet.flow, packet.seq, packet.t_send, packet.u, signer)
    if isinstance(packet, ApplyPacket):
        return pack_apply(packet.loop, packet.k, packet.seq, packet.t_deadline, packet.t_applied,
                          packet.applied, packet.flow, packet.u, signer)
    raise TypeError(f"not a packet: {type(packet).__name__}")


def decode_state(payload: Any, n: int | None = None) -> StateSample:
    """A :class:`StateSample` from bytes; ``n``, if given, is the required length of ``x``."""
    return unpack_state(payload, n)[0]


def decode_command(payload: Any, q: int | None = None) -> CommandCopy:
    """A :class:`CommandCopy` from bytes; ``q``, if given, is the required length of ``u``."""
    return unpack_command(payload, q)[0]


def decode_apply(payload: Any, q: int | None = None) -> ApplyPacket:
    """An :class:`ApplyPacket` from bytes; ``q``, if given, is the required length of ``u``."""
    return unpack_apply(payload, q)[0]
