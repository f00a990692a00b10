"""The hot records in ROS 2 CDR: one ros2msg layout beside each model, one codec per topic.

    /plant/state          sdnloop/PlantState          uint64 seq | uint64 k | float64 t | float64[] x
    /controller/command   sdnloop/ControllerCommand   uint64 seq | uint64 k | float64 t_send | float64[] u
                                                      | float64[] x_hat
    /flow/<i>/shaped      sdnloop/FlowShaped          uint64 seq | uint64 k | uint16 flow | float64 t_in
                                                      | float64 delay | float64 t_out | float64 t_recv
                                                      | float64 t_release | bool duplicate
    /actuator/arrival     sdnloop/ActuatorArrival     uint64 seq | uint64 k | uint16 flow | float64 t_arrive
                                                      | bool on_time
    /actuator/apply       sdnloop/ActuatorApply       uint64 seq | uint64 k | float64 t_deadline
                                                      | float64 t_applied | bool applied | uint16 flow
                                                      | float64[] u

ros2msg has no null: a null time or delay is NaN (``float64`` fields whose model allows None), a
null flow is 0 (flows count from 1). Every other float must be finite, and every field keeps its
model's bounds (``seq`` at most 2^53, ``flow`` 1..65535, ``delay`` >= 0), so decoding a record is
validating it: :meth:`RecordCodec.decode` gives the row (a dict of every field, as the JSON reader
gives) that :func:`model_of_row` turns into the model without validating again. The byte layout is
:mod:`sdnloop.cdr`'s. The rare records (meta, events, rejects, seals, settings) stay JSON.
"""

from __future__ import annotations

import json
import math
import types
from functools import cache, lru_cache
from math import isfinite
from typing import Any, Union, get_args, get_origin

from annotated_types import Ge, Gt, Le, Lt
from pydantic import BaseModel

from sdnloop.cdr import CdrError, CdrLayout
from sdnloop.errors import LogError
from sdnloop.log.contract import (
    MESSAGE_ENCODING,
    SCHEMA_ENCODING,
    ActuatorApply,
    ActuatorArrival,
    ControllerCommand,
    FlowShaped,
    PlantState,
    Record,
    model_for_topic,
    parse_record,
    schema_bytes,
    schema_name,
)

#: The ros2msg text of each hot model: the MCAP schema Foxglove reads, and the codec's layout.
ROS2MSG: dict[type[Record], str] = {
    PlantState: """\
# /plant/state: the sample x_k, taken at model time t = kh
uint64 seq  # the record's number among its source's /plant/state records
uint64 k  # sample index
float64 t  # sampling time, model seconds
float64[] x  # the state x_k
""",
    ControllerCommand: """\
# /controller/command: u_k = K xhat_{k+d|k-1}, sent at t_send
uint64 seq
uint64 k
float64 t_send  # when the m copies were sent, model seconds
float64[] u  # the command u_k
float64[] x_hat  # the predicted state xhat_{k+d|k-1} it was computed from
""",
    FlowShaped: """\
# /flow/<i>/shaped: copy i of u_k in flow i's shaper (NaN: null)
uint64 seq
uint64 k
uint16 flow  # i, as in the topic name
float64 t_in  # the instant the delay counts from (kh), model seconds
float64 delay  # the drawn delay d_k^i, model seconds; NaN if the copy was lost
float64 t_out  # t_in + delay; NaN if lost
float64 t_recv  # when the copy reached the shaper; NaN if unknown
float64 t_release  # when the shaper forwarded it; NaN if lost or still held
bool duplicate  # the second copy of (k, i) a duplicating flow delivered
""",
    ActuatorArrival: """\
# /actuator/arrival: a copy reached the actuator
uint64 seq
uint64 k
uint16 flow  # the flow that delivered it
float64 t_arrive  # arrival time, model seconds
bool on_time  # t_arrive <= (k + d) h
""",
    ActuatorApply: """\
# /actuator/apply: the decision at the deadline of k
uint64 seq
uint64 k
float64 t_deadline  # (k + d) h, model seconds
float64 t_applied  # when the input was applied, model seconds
bool applied  # false: a dropout (gamma = 0)
uint16 flow  # the flow of the applied copy; 0 on a dropout (null)
float64[] u  # the input applied; zeros (or the safe input) on a dropout
""",
}
#: One compact encoder for every JSON record (json.dumps with options builds a new one per call).
_JSON = json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode
CDR_SCHEMA_ENCODING = "ros2msg"
CDR_MESSAGE_ENCODING = "cdr"


def _nullable(annotation: Any) -> bool:
    return get_origin(annotation) in (Union, types.UnionType) and type(None) in get_args(annotation)


class RecordCodec:
    """One hot model's CDR codec: its layout, and its model's checks on the decoded values."""

    def __init__(self, model: type[Record]) -> None:
        self.model = model
        self.layout = CdrLayout(ROS2MSG[model])
        fields = model.model_fields
        if self.layout.names != tuple(fields):
            raise TypeError(f"{model.__name__}: the ros2msg fields {self.layout.names} are not the "
                            f"model's {tuple(fields)}")
        kinds = dict(self.layout.fields)
        #: the fields a record may leave out (the model's defaults: None, False)
        self.defaults = {n: f.default for n, f in fields.items() if not f.is_required()}
        nullable = {n for n, f in fields.items() if _nullable(f.annotation)}
        self.null_floats = tuple(n for n in fields if kinds[n] == "float64" and n in nullable)
        self.null_ints = tuple(n for n in fields if kinds[n].startswith("uint") and n in nullable)
        self.floats = tuple(n for n in fields if kinds[n] == "float64" and n not in self.null_floats)
        self.vectors = tuple(n for n in fields if kinds[n] == "float64[]")
        self.bounds: list[tuple[str, float, float]] = []  # (field, lowest, highest), inclusive
        for name, f in fields.items():
            low, high = -math.inf, math.inf
            for c in f.metadata:
                if isinstance(c, Ge):
                    low = max(low, float(c.ge))  # type: ignore[arg-type]
                elif isinstance(c, Gt):
                    low = max(low, math.nextafter(float(c.gt), math.inf))  # type: ignore[arg-type]
                elif isinstance(c, Le):
                    high = min(high, float(c.le))  # type: ignore[arg-type]
                elif isinstance(c, Lt):
                    high = min(high, math.nextafter(float(c.lt), -math.inf))  # type: ignore[arg-type]
            if kinds[name].startswith("uint") and low <= 0:  # the unsigned type holds that bound
                low = -math.inf
            if (low, high) != (-math.inf, math.inf):
                self.bounds.append((name, low, high))
        # the caller's dict is completed (defaults) or changed (nulls) on a copy only
        self._copy = bool(self.defaults or self.null_floats or self.null_ints)

    def encode(self, fields: dict[str, Any]) -> bytes:
        """The record's CDR bytes from its fields (None where the model allows null); CdrError if a
        value does not fit (NaN, infinity, out of range, missing)."""
        values = {**self.defaults, **fields} if self._copy else fields
        self._check_bounds(values)
        try:
            self._check_finite(values)
            for name in self.null_floats:
                v = values[name]
                if v is None:
                    values[name] = math.nan
                elif not isfinite(v):
                    raise CdrError(f"{name}: numbers must be finite, got {v}")
        except (KeyError, TypeError) as exc:
            raise CdrError(f"cannot encode: {exc!r}") from None
        for name in self.null_ints:
            if values.get(name) is None:
                values[name] = 0
        return self.layout.encode(values)

    def decode(self, data: bytes | memoryview) -> dict[str, Any]:
        """The record's row (every field, null as None) from its CDR bytes; CdrError if the bytes are
        not a record of this model."""
        row = self.layout.decode(data)
        self._check_finite(row)
        for name in self.null_floats:
            v = row[name]
            if v != v:  # NaN: null
                row[name] = None
            elif not isfinite(v):
                raise CdrError(f"{name}: numbers must be finite (NaN only for null)")
        for name in self.null_ints:
            if row[name] == 0:
                row[name] = None
        self._check_bounds(row)
        return row

    def decode_all(self, payloads: list[bytes]) -> list[dict[str, Any]]:
        """The rows of ``payloads``, each as :meth:`decode` gives it: the layout decodes each, then each
        check runs a field at a time over all of them (not a record at a time); CdrError, as
        :meth:`decode` raises it for the first failing message, if any is not a record of this model."""
        decode = self.layout.decode
        try:
            rows = [decode(p) for p in payloads]
        except CdrError:  # one by one, so that the first failing message's first error is told
            return [self.decode(p) for p in payloads]
        ok = all(isfinite(r[name]) for name in self.floats for r in rows)
        ok = ok and all(isfinite(x) for name in self.vectors for r in rows for x in r[name])
        ok = ok and all(isfinite(r[name]) for name in self.null_floats for r in rows if r[name] == r[name])
        if not ok:
            return [self.decode(p) for p in payloads]  # names the first that fails
        for name in self.null_floats:  # NaN: null
            for r in rows:
                if r[name] != r[name]:
                    r[name] = None
        for name in self.null_ints:
            for r in rows:
                if r[name] == 0:
                    r[name] = None
        for name, low, high in self.bounds:
            present = [v for r in rows if (v := r[name]) is not None]
            if present and not (low <= min(present) and max(present) <= high):
                return [self.decode(p) for p in payloads]
        return rows

    def _check_finite(self, values: dict[str, Any]) -> None:
        """Every float and vector entry that cannot be null is finite (NaN is null only)."""
        for name in self.floats:
            if not isfinite(values[name]):
                raise CdrError(f"{name}: numbers must be finite, got {values[name]}")
        for name in self.vectors:
            if not all(map(isfinite, values[name])):
                raise CdrError(f"{name}: numbers must be finite")

    def _check_bounds(self, values: dict[str, Any]) -> None:
        for name, low, high in self.bounds:
            v = values.get(name)
            try:
                inside = v is None or low <= v <= high
            except TypeError:
                raise CdrError(f"{name}: expected a number, got {v!r}") from None
            if not inside:
                raise CdrError(f"{name}: {v} is outside [{low:g}, {high:g}]")


@cache
def codec_of(model: type[BaseModel]) -> RecordCodec | None:
    """The CDR codec of a hot model; None for a model whose records are JSON."""
    return RecordCodec(model) if model in ROS2MSG else None  # type: ignore[arg-type]


@lru_cache(maxsize=1024)  # asked for every record; topics are few (bounded: any bytes can arrive)
def codec_for_topic(topic: str) -> RecordCodec | None:
    """The CDR codec of ``topic``'s records; None for a JSON topic or one not in the contract."""
    model = model_for_topic(topic)
    return None if model is None else codec_of(model)


def message_encoding_of(model: type[BaseModel]) -> str:
    """``cdr`` for the hot records, ``json`` for the others: the MCAP channel's message encoding."""
    return CDR_MESSAGE_ENCODING if model in ROS2MSG else MESSAGE_ENCODING


def schema_of(model: type[BaseModel]) -> tuple[str, str, bytes]:
    """``(name, encoding, data)`` of the MCAP schema of a record model: ``sdnloop/PlantState`` in
    ros2msg for a hot one (ROS 2's package/Type form, which Foxglove expects), else
    ``sdnloop.RunMeta`` in JSON Schema."""
    text = ROS2MSG.get(model)  # type: ignore[arg-type]
    if text is not None:
        return f"sdnloop/{model.__name__}", CDR_SCHEMA_ENCODING, text.encode("utf-8")
    return schema_name(model), SCHEMA_ENCODING, schema_bytes(model)


def record_bytes(record: BaseModel) -> bytes:
    """A validated record's bytes as a log stores them: CDR for a hot model, else its JSON."""
    codec = codec_of(type(record))
    if codec is not None:
        return codec.encode(record.__dict__)
    return record.__pydantic_serializer__.to_json(record)


def encode_fields(topic: str, fields: dict[str, Any]) -> bytes:
    """A record's bytes from its fields as a service sends them (the fields are not validated by
    the model: the recorder's decoding does that): CDR on a hot topic, else compact JSON. ValueError
    (CdrError) for a value that does not fit, NaN or infinity."""
    codec = codec_for_topic(topic)
    if codec is not None:
        return codec.encode(fields)
    return _JSON(fields).encode("utf-8")


def decode_record(topic: str, data: bytes | memoryview) -> Record:
    """A record from its stored bytes (CDR on a hot topic, else JSON), validated; LogError naming
    the field if they are not ``topic``'s record."""
    codec = codec_for_topic(topic)
    if codec is None:
        return parse_record(topic, bytes(data))
    try:
        return model_of_row(codec.model, codec.decode(data))  # decoding validated it
    except CdrError as exc:
        raise LogError(f"{topic}: {exc}") from None


_set = object.__setattr__


def model_of_row(model: type[Record], row: dict[str, Any]) -> Record:
    """The model of a validated row that has every field (a decoded record, the reader's rows),
    not validated again: what ``model.model_construct(**row)`` gives, in a fifth of its time (it
    looks for defaults and aliases field by field; a whole row has none to look for). The row
    becomes the model's own dict."""
    record = model.__new__(model)
    _set(record, "__dict__", row)
    _set(record, "__pydantic_fields_set__", set(row))
    _set(record, "__pydantic_extra__", None)
    _set(record, "__pydantic_private__", None)
    return record
