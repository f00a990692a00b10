"""The hot records' CDR codec: exact against an independent ROS 2 decoder, and strict."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic

from sdnloop.cdr import HEADER, CdrError, CdrLayout
from sdnloop.errors import LogError
from sdnloop.log import contract as c
from sdnloop.log.records_cdr import (
    ROS2MSG,
    codec_of,
    decode_record,
    encode_fields,
    message_encoding_of,
    model_of_row,
    record_bytes,
    schema_of,
)

finite = st.floats(allow_nan=False, allow_infinity=False)
vector = st.lists(finite, min_size=0, max_size=6)
count = st.integers(0, 2**53)
flow = st.integers(1, 65535)
maybe = st.none() | finite
RECORDS = {
    c.PlantState: st.fixed_dictionaries({"seq": count, "k": count, "t": finite, "x": vector}),
    c.ControllerCommand: st.fixed_dictionaries({"seq": count, "k": count, "t_send": finite, "u": vector,
                                                "x_hat": vector}),
    c.FlowShaped: st.fixed_dictionaries({
        "seq": count, "k": count, "flow": flow, "t_in": finite,
        "delay": st.none() | st.floats(0, 1e9), "t_out": maybe, "t_recv": maybe, "t_release": maybe,
        "duplicate": st.booleans()}),
    c.ActuatorArrival: st.fixed_dictionaries({"seq": count, "k": count, "flow": flow, "t_arrive": finite,
                                              "on_time": st.booleans()}),
    c.ActuatorApply: st.fixed_dictionaries({"seq": count, "k": count, "t_deadline": finite,
                                            "t_applied": finite, "applied": st.booleans(),
                                            "flow": st.none() | flow, "u": vector}),
}


def ros2_decoder(model):
    name = schema_of(model)[0]
    return generate_dynamic(name, ROS2MSG[model])[name]


def ros2_encoder(model):
    name = schema_of(model)[0]
    return serialize_dynamic(name, ROS2MSG[model])[name]


def as_ros2(fields: dict) -> dict:
    """The values a ROS 2 message holds for a record's fields (null: NaN, or flow 0)."""
    return {n: (0 if n == "flow" else math.nan) if v is None else v for n, v in fields.items()}


def same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    return a == b


@pytest.mark.parametrize("model", list(RECORDS), ids=lambda m: m.__name__)
def test_the_codec_is_exact_against_an_independent_ros2_decoder(model):
    decode_ros2, encode_ros2 = ros2_decoder(model), ros2_encoder(model)
    codec = codec_of(model)

    @settings(max_examples=300, deadline=None)
    @given(RECORDS[model])
    def round_trip(fields):
        data = codec.encode(fields)
        assert data[:4] == HEADER
        theirs = decode_ros2(data)  # what Foxglove's decoder sees in our bytes
        for name, value in as_ros2(fields).items():
            assert same(getattr(theirs, name), value), name
        assert codec.decode(data) == fields  # and back, null as None
        record = model_of_row(model, codec.decode(data))
        assert record == model.model_construct(**fields) == model.model_validate(fields)
        assert record.model_dump() == fields and record.model_fields_set == set(fields)
        assert codec.decode(bytes(encode_ros2(as_ros2(fields)))) == fields  # and theirs decodes here
        generic, compiled = codec.layout.decode_any(data), codec.layout.decode(data)
        assert list(generic) == list(compiled) and same(list(generic.values()), list(compiled.values()))
        assert codec.layout.encode_any(codec.layout.decode(data)) == data

    round_trip()


def test_the_layout_lines_up_as_cdr_says():
    # FlowShaped: flow (uint16) at 16, then 6 bytes of padding so that t_in (float64) sits at 24
    data = encode_fields("/flow/3/shaped", {"seq": 1, "k": 2, "flow": 3, "t_in": 0.5, "delay": None,
                                            "t_out": None})
    assert len(data) == 4 + 65
    assert struct.unpack_from("<QQH6xd", data, 4) == (1, 2, 3, 0.5)
    assert math.isnan(struct.unpack_from("<d", data, 4 + 32)[0]) and data[-1] == 0
    # apply: a bool at 32, the uint16 flow at 34, the sequence's length at 36, its doubles at 40
    data = encode_fields(c.TOPIC_APPLY, {"seq": 0, "k": 0, "t_deadline": 1.0, "t_applied": 1.0,
                                         "applied": True, "flow": 2, "u": [0.25, -1.0]})
    assert struct.unpack_from("<?xHI2d", data, 4 + 32) == (True, 2, 2, 0.25, -1.0)
    # an empty sequence is its length alone: no padding for elements that are not there
    layout = CdrLayout("uint8 a\nfloat64[] v\nuint32 b\nstring s\n")
    data = layout.encode({"a": 7, "v": [], "b": 9, "s": "hi"})
    assert data == HEADER + b"\x07\x00\x00\x00" + b"\x00" * 4 + b"\x09\x00\x00\x00" \
        + b"\x03\x00\x00\x00hi\x00"
    assert layout.decode(data) == {"a": 7, "v": [], "b": 9, "s": "hi"}


@pytest.mark.parametrize("change, why", [
    ({"x": [math.inf]}, "finite"), ({"t": math.nan}, "finite"), ({"seq": 2**53 + 1}, "outside"),
    ({"k": -1}, "cannot encode"), ({"x": "no"}, "finite|cannot encode"),
])
def test_the_encoder_refuses_what_the_model_would(change, why):
    with pytest.raises(CdrError, match=why):
        encode_fields(c.TOPIC_STATE, {"seq": 0, "k": 0, "t": 0.0, "x": [1.0], **change})


def test_the_decoder_is_strict_and_names_the_field():
    good = encode_fields(c.TOPIC_ARRIVAL, {"seq": 0, "k": 1, "flow": 1, "t_arrive": 1.5, "on_time": True})
    assert decode_record(c.TOPIC_ARRIVAL, good) == c.ActuatorArrival(seq=0, k=1, flow=1, t_arrive=1.5,
                                                                     on_time=True)
    for bad, why in [(good + b"\x00", "trailing"), (good[:-1], "truncated"), (b"{" + good[1:], "header"),
                     (good[:-1] + b"\x02", "bool"),
                     (good[:20] + b"\x00\x00" + good[22:], "flow"),  # flow 0 (null) where there must be one
                     (good[:28] + struct.pack("<d", math.inf) + good[36:], "finite")]:
        with pytest.raises(LogError, match=why):
            decode_record(c.TOPIC_ARRIVAL, bad)
    state = encode_fields(c.TOPIC_STATE, {"seq": 0, "k": 0, "t": 0.0, "x": [1.0]})
    with pytest.raises(LogError, match="beyond"):  # a length no record can have
        decode_record(c.TOPIC_STATE, state[:28] + struct.pack("<I", 2**31) + state[32:])
    shaped = encode_fields("/flow/1/shaped", {"seq": 0, "k": 0, "flow": 1, "t_in": 0.0, "delay": None,
                                              "t_out": None})
    with pytest.raises(LogError, match="delay"):  # a negative delay: the model's bound
        decode_record("/flow/1/shaped", shaped[:36] + struct.pack("<d", -1.0) + shaped[44:])


def test_every_hot_model_has_its_layout_and_the_rare_ones_stay_json():
    for model in c.RECORD_MODELS:
        name, encoding, data = schema_of(model)
        if model in ROS2MSG:
            assert (name, encoding) == (f"sdnloop/{model.__name__}", "ros2msg")
            assert message_encoding_of(model) == "cdr"
            assert [f for f, _ in CdrLayout(data.decode()).fields] == list(model.model_fields)
        else:
            assert (name, encoding) == (c.schema_name(model), "jsonschema")
            assert message_encoding_of(model) == "json"
    event = c.RunEvent(seq=0, kind="started", t=0.0)
    assert record_bytes(event) == event.model_dump_json().encode()
    assert decode_record(c.TOPIC_EVENT, record_bytes(event)) == event


def _one_by_one(codec, payloads):
    """What decoding each message in turn gives: its rows, or the first failing message's error."""
    try:
        return [codec.decode(p) for p in payloads]
    except CdrError as exc:
        return ("error", str(exc))


def _all_at_once(codec, payloads):
    try:
        return codec.decode_all(payloads)
    except CdrError as exc:
        return ("error", str(exc))


@pytest.mark.parametrize("model", list(RECORDS), ids=lambda m: m.__name__)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_decoding_a_topic_at_once_is_decoding_each_record(model, data):
    codec = codec_of(model)
    rows = data.draw(st.lists(RECORDS[model], min_size=0, max_size=8))
    payloads = [codec.encode(dict(r)) for r in rows]
    assert _all_at_once(codec, payloads) == [codec.decode(p) for p in payloads]
    if not payloads:
        return
    # one message spoilt (a byte changed, or cut, or one more): the same error as one by one
    i = data.draw(st.integers(0, len(payloads) - 1))
    at = data.draw(st.integers(0, len(payloads[i]) - 1))
    byte = data.draw(st.integers(0, 255))
    for spoilt in (payloads[i][:at] + bytes([byte]) + payloads[i][at + 1:], payloads[i][:at],
                   payloads[i] + b"\x00"):
        batch = [*payloads[:i], spoilt, *payloads[i + 1:]]
        assert same(_all_at_once(codec, batch), _one_by_one(codec, batch))


def test_decoding_at_once_names_what_one_by_one_names():
    codec = codec_of(c.FlowShaped)
    good = encode_fields("/flow/1/shaped", {"seq": 0, "k": 0, "flow": 1, "t_in": 0.0, "delay": 0.5,
                                            "t_out": 0.5})
    negative = good[:36] + struct.pack("<d", -1.0) + good[44:]  # a negative delay: the model's bound
    infinite = good[:44] + struct.pack("<d", math.inf) + good[52:]  # t_out: finite or null
    for batch in ([good, negative, good], [good, infinite, negative], [negative, good[:-1]]):
        assert _one_by_one(codec, batch)[0] == "error"
        assert _all_at_once(codec, batch) == _one_by_one(codec, batch)
