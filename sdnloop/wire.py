"""Wire packets of the loop and their Zenoh key expressions.

The paper's loop (Section III-A, Fig. 2): the sensor sends ``x_k`` to the decision-maker at ``kh``
over an ideal channel, the decision-maker sends ``m`` copies of ``u_k``, copy ``i`` over flow ``i``
with delay ``d_k^i``, and the actuator applies the first copy that arrived by ``kh + dh``. On the
wire that is two packets, each one JSON object (UTF-8, no NaN or infinity):

- :class:`StateSample` ``{loop, k, t, x, seq}``: plant -> controller on ``sdnloop/<loop>/state``;
- :class:`CommandCopy` ``{loop, k, flow, seq, t_send, u, mac}``: controller -> pathsim on
  ``sdnloop/<loop>/flow/<i>/tx``, and pathsim -> actuator, the same bytes, on
  ``sdnloop/<loop>/flow/<i>/rx``.

Decoding never trusts the sender: :func:`decode_state` and :func:`decode_command` return a validated
packet or raise :class:`WireError` whose ``reason`` is one short code (``oversized``, ``not_utf8``,
``not_json``, ``not_object``, ``duplicate_field``, ``missing_field``, ``unknown_field``, ``wrong_type``,
``non_finite``, ``out_of_range``, ``wrong_length``) and whose message says which field.

Authentication (hardening): :func:`sign` puts an HMAC-SHA256 in ``mac`` (lowercase hex) over the
canonical bytes of :func:`mac_message`::

    b"sdnloop-command-v1\\0"
    || u16 len(loop) || loop (UTF-8)
    || u64 k || u32 flow
    || f64 t_send
    || u32 q || f64 u_1 .. f64 u_q

all integers unsigned big-endian, floats IEEE-754 binary64 big-endian. JSON float text round-trips
exactly in every mainstream JSON library, so a receiver recomputes the same bytes from the decoded
packet. ``seq`` and ``mac`` are not covered: a replay is caught by ``k`` (already decided or outside
the window), not by the MAC. :func:`verify` compares with :func:`hmac.compare_digest`. Keys come from a
file or an environment variable (:func:`load_key`), never from the log.
"""

from __future__ import annotations

import hmac
import json
import math
import os
import re
import struct
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError
from pydantic_core import from_json

from sdnloop.errors import InputError, SdnloopError

#: Largest payload either decoder accepts; a command with q = 1000 inputs is about 25 kB.
MAX_PAYLOAD_BYTES = 64 * 1024
#: Largest vector (``x`` or ``u``) a packet may carry.
MAX_VECTOR_LENGTH = 1024
#: Largest ``k`` or ``seq`` (fits the MAC's u64 and every JSON library's integers).
MAX_COUNTER = 2**53
#: Loop ids: safe inside a key expression (no ``/``, ``*``, ``$``, ``?``, ``#``).
LOOP_ID_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"
#: Environment variable :func:`load_key` reads when given no source.
KEY_ENV_VAR = "SDNLOOP_HMAC_KEY"
MAC_DOMAIN = b"sdnloop-command-v1\0"

REASONS = frozenset({"oversized", "not_utf8", "not_json", "not_object", "duplicate_field", "missing_field",
                     "unknown_field", "wrong_type", "non_finite", "out_of_range", "wrong_length"})


class WireError(SdnloopError, ValueError):
    """A payload that is not a valid packet; ``reason`` is a short code, the message says why."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)


_PACKET_CONFIG = ConfigDict(frozen=True, extra="forbid", strict=True, allow_inf_nan=False)
_Vector = list[float]


class StateSample(BaseModel):
    """Sample ``x_k`` of loop ``loop`` taken at model time ``t`` (= ``kh`` for an exact sampler)."""

    model_config = _PACKET_CONFIG
    loop: str = Field(pattern=LOOP_ID_PATTERN)
    k: int = Field(ge=0, le=MAX_COUNTER)
    t: float
    x: _Vector = Field(min_length=1, max_length=MAX_VECTOR_LENGTH)
    seq: int = Field(ge=0, le=MAX_COUNTER)


class CommandCopy(BaseModel):
    """Copy ``flow`` (1..m) of command ``u_k``, sent at model time ``t_send``; ``mac`` is hex or None."""

    model_config = _PACKET_CONFIG
    loop: str = Field(pattern=LOOP_ID_PATTERN)
    k: int = Field(ge=0, le=MAX_COUNTER)
    flow: int = Field(ge=1, le=65535)
    seq: int = Field(ge=0, le=MAX_COUNTER)
    t_send: float
    u: _Vector = Field(min_length=1, max_length=MAX_VECTOR_LENGTH)
    mac: str | None = Field(default=None, pattern=r"^[0-9a-f]{64}$")


# -- key expressions ------------------------------------------------------------------------------

def _check_loop(loop: str) -> str:
    if not isinstance(loop, str) or not loop or len(loop) > 64 or not all(
            c.isascii() and (c.isalnum() or c in "_-") for c in loop):
        raise InputError(f"loop: expected 1-64 letters, digits, '_' or '-', got {loop!r}")
    return loop


def _check_flow(flow: int) -> int:
    if isinstance(flow, bool) or not isinstance(flow, int) or flow < 1:
        raise InputError(f"flow: expected an integer >= 1, got {flow!r}")
    return flow


def state_key(loop: str) -> str:
    """``sdnloop/<loop>/state``: plant (sensor) -> controller."""
    return f"sdnloop/{_check_loop(loop)}/state"


def flow_tx_key(loop: str, flow: int) -> str:
    """``sdnloop/<loop>/flow/<i>/tx``: controller -> pathsim shaper of flow ``i``."""
    return f"sdnloop/{_check_loop(loop)}/flow/{_check_flow(flow)}/tx"


def flow_rx_key(loop: str, flow: int) -> str:
    """``sdnloop/<loop>/flow/<i>/rx``: pathsim shaper of flow ``i`` -> actuator."""
    return f"sdnloop/{_check_loop(loop)}/flow/{_check_flow(flow)}/rx"


def flow_tx_all_key(loop: str) -> str:
    """``sdnloop/<loop>/flow/*/tx``: what the delay shaper subscribes to."""
    return f"sdnloop/{_check_loop(loop)}/flow/*/tx"


def flow_rx_all_key(loop: str) -> str:
    """``sdnloop/<loop>/flow/*/rx``: what the actuator subscribes to."""
    return f"sdnloop/{_check_loop(loop)}/flow/*/rx"


def log_key(loop: str, source: str) -> str:
    """``sdnloop/<loop>/log/<source>``: a service's log records on their way to the recorder."""
    return f"sdnloop/{_check_loop(loop)}/log/{_check_loop(source)}"


def log_all_key(loop: str) -> str:
    """``sdnloop/<loop>/log/*``: what the recorder subscribes to."""
    return f"sdnloop/{_check_loop(loop)}/log/*"


def flow_of_key(key: str) -> int | None:
    """The flow number in a ``.../flow/<i>/tx|rx`` key, or None if the key is not one."""
    parts = str(key).split("/")
    if not (len(parts) == 5 and parts[0] == "sdnloop" and parts[2] == "flow" and parts[4] in ("tx", "rx")):
        return None
    digits = parts[3]
    if digits.isascii() and digits.isdigit() and digits[0] != "0" and len(digits) <= 5:
        return int(digits)
    return None


# -- encoding ---------------------------------------------------------------------------------------

def encode(packet: BaseModel) -> bytes:
    """The packet as compact UTF-8 JSON bytes (fields in declaration order)."""
    return packet.model_dump_json().encode("utf-8")


def _reject_constant(name: str) -> float:
    raise WireError("non_finite", f"{name} is not a finite number")


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    obj = dict(pairs)
    if len(obj) != len(pairs):  # {"k": 1, "k": 2}: which one did the signer mean?
        seen: set[str] = set()
        dup = next(k for k, _ in pairs if k in seen or seen.add(k))  # type: ignore[func-returns-value]
        raise WireError("duplicate_field", f"{dup[:40]!r} appears twice")
    return obj


def _as_bytes(payload: Any) -> bytes:
    if isinstance(payload, memoryview | bytearray):
        payload = bytes(payload)
    elif hasattr(payload, "to_bytes") and not isinstance(payload, bytes | str | int):  # zenoh.ZBytes
        payload = payload.to_bytes()
    if isinstance(payload, str):
        payload = payload.encode("utf-8", "surrogatepass")
    if not isinstance(payload, bytes):
        raise WireError("wrong_type", f"expected bytes, got {type(payload).__name__}")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise WireError("oversized", f"{len(payload)} bytes, at most {MAX_PAYLOAD_BYTES}")
    return payload


def _loads(payload: bytes) -> dict[str, Any]:
    """The slow, exact parse: says precisely why a payload is not a JSON object of unique keys."""
    try:
        text = payload.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise WireError("not_utf8", f"byte {exc.start} is not UTF-8") from None
    try:
        data = json.loads(text, parse_constant=_reject_constant, object_pairs_hook=_unique_keys)
    except json.JSONDecodeError as exc:
        raise WireError("not_json", f"{exc.msg} at char {exc.pos}") from None
    except RecursionError:
        raise WireError("not_json", "nested too deeply") from None
    if not isinstance(data, dict):
        raise WireError("not_object", f"expected a JSON object, got {type(data).__name__}")
    return data


_ERROR_REASONS = {
    "missing": "missing_field",
    "extra_forbidden": "unknown_field",
    "finite_number": "non_finite",
    "greater_than_equal": "out_of_range",
    "less_than_equal": "out_of_range",
    "string_pattern_mismatch": "wrong_type",
    "too_short": "wrong_length",
    "too_long": "wrong_length",
}


def _validate(cls: type[BaseModel], data: dict[str, Any]) -> Any:
    try:
        return cls.model_validate(data)
    except ValidationError as exc:
        err = exc.errors(include_url=False)[0]
        loc = ".".join(str(x) for x in err["loc"]) or cls.__name__
        reason = _ERROR_REASONS.get(err["type"], "wrong_type")
        raise WireError(reason, f"{loc}: {err['msg']}") from None


def _check_length(name: str, vector: list[float], expected: int | None) -> None:
    if expected is not None and len(vector) != expected:
        raise WireError("wrong_length", f"{name}: expected {expected} numbers, got {len(vector)}")


_KEY_COLON = re.compile(rb'"\s*:')


def _decode(cls: type[BaseModel], payload: Any) -> Any:
    """Fast path for good packets (Rust JSON parser, one validation); anything odd takes the slow
    path, which gives the exact reason. A valid packet's strings (loop id, hex mac) hold no quote, so
    counting ``"<spaces>:`` counts its keys, duplicates included (the fast parser keeps the last)."""
    raw = _as_bytes(payload)
    try:
        data = from_json(raw, allow_inf_nan=False)
    except ValueError:
        data = None
    if isinstance(data, dict) and len(_KEY_COLON.findall(raw)) == len(data):
        try:
            return cls.model_validate(data)
        except ValidationError:
            pass
    return _validate(cls, _loads(raw))


def decode_state(payload: bytes, n: int | None = None) -> StateSample:
    """A :class:`StateSample` from bytes; ``n``, if given, is the required length of ``x``."""
    sample = _decode(StateSample, payload)
    _check_length("x", sample.x, n)
    return sample


def decode_command(payload: bytes, q: int | None = None) -> CommandCopy:
    """A :class:`CommandCopy` from bytes; ``q``, if given, is the required length of ``u``."""
    copy = _decode(CommandCopy, payload)
    _check_length("u", copy.u, q)
    return copy


def peek_command(payload: Any) -> tuple[int, float]:
    """``(k, t_send)`` of what looks like a command copy, without validating the rest.

    For the delay shaper: a network element schedules the packets it carries, it does not judge
    them (the actuator does, in full, MAC included); reading two fields costs a fraction of
    :func:`decode_command`. :class:`WireError` if they are not there.
    """
    raw = _as_bytes(payload)
    try:
        data = from_json(raw, allow_inf_nan=False)
    except ValueError:
        raise WireError("not_json", "not a JSON document (or NaN/infinity in it)") from None
    if not isinstance(data, dict):
        raise WireError("not_object", f"expected a JSON object, got {type(data).__name__}")
    k, t_send = data.get("k"), data.get("t_send")
    if type(k) is not int or k < 0 or type(t_send) not in (int, float):
        raise WireError("wrong_type", "k: expected an integer >= 0, t_send: expected a number")
    try:
        t = float(t_send)
    except OverflowError:  # an integer beyond the doubles
        t = math.inf
    if not math.isfinite(t):
        raise WireError("non_finite", "t_send is not a finite number")
    return k, t


# -- authentication -----------------------------------------------------------------------------------

def mac_message(copy: CommandCopy) -> bytes:
    """The canonical bytes the MAC covers: (loop id, k, flow, t_send, u); see the module docstring."""
    loop = copy.loop.encode("utf-8")
    head = struct.pack(">H", len(loop)) + loop + struct.pack(">QId", copy.k, copy.flow, copy.t_send)
    return MAC_DOMAIN + head + struct.pack(f">I{len(copy.u)}d", len(copy.u), *copy.u)


def compute_mac(copy: CommandCopy, key: bytes) -> str:
    """HMAC-SHA256 of :func:`mac_message` under ``key``, lowercase hex."""
    return hmac.digest(_check_key(key), mac_message(copy), "sha256").hex()  # one-shot: the fast C path


def sign(copy: CommandCopy, key: bytes) -> CommandCopy:
    """A copy of ``copy`` with ``mac`` set (any previous mac is replaced)."""
    return copy.model_copy(update={"mac": compute_mac(copy, key)})


def verify(copy: CommandCopy, key: bytes) -> bool:
    """True iff ``copy.mac`` is the HMAC of its (loop, k, flow, t_send, u) under ``key``."""
    if copy.mac is None:
        return False
    return hmac.compare_digest(compute_mac(copy, key), copy.mac)


def _check_key(key: bytes) -> bytes:
    if not isinstance(key, bytes | bytearray) or not key:
        raise InputError("key: expected non-empty bytes")
    return bytes(key)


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

