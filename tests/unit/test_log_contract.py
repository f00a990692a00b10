"""The log contract: topics, record models, schemas, sequencing, the recorder envelope."""

from __future__ import annotations

import json

import pytest
from helpers import ROOT, paper_scenario
from pydantic import BaseModel

from sdnloop.errors import LogError
from sdnloop.log import contract as c
from sdnloop.log.records_cdr import schema_of
from sdnloop.scenario import scenario_from_dict

PAPER = paper_scenario()

EXAMPLES: dict[str, dict] = {
    c.TOPIC_STATE: {"seq": 0, "k": 0, "t": 0.0, "x": [2.0]},
    c.TOPIC_COMMAND: {"seq": 0, "k": 0, "t_send": 0.0, "u": [-1.4], "x_hat": [0.125]},
    "/flow/2/shaped": {"seq": 0, "k": 0, "flow": 2, "t_in": 0.0, "delay": 0.7, "t_out": 0.7},
    c.TOPIC_ARRIVAL: {"seq": 0, "k": 0, "flow": 2, "t_arrive": 0.71, "on_time": True},
    c.TOPIC_APPLY: {"seq": 0, "k": 0, "t_deadline": 2.0, "t_applied": 2.00001, "applied": True,
                    "flow": 2, "u": [-1.4]},
    c.TOPIC_REJECT: {"seq": 0, "reason": "bad_signature", "k": 3, "flow": 1, "t": 3.2,
                     "detail": "mac does not match"},
    c.TOPIC_EVENT: {"seq": 0, "kind": "start", "detail": "", "t": 0.0},
    c.TOPIC_LOG_REJECT: {"seq": 0, "reason": "wrong_role", "source": "actuator", "batch": 4, "size": 210,
                         "detail": ""},
    c.TOPIC_RECORDER: {"seq": 0, "loop": "loop1", "verifies": True, "join": False, "versions": {}},
    c.TOPIC_SEAL: {"seq": 3, "head": "534c0305", "sig": "ab" * 64, "first": 17, "count": 5},
}


def test_every_topic_has_a_model_with_seq():
    topics = [*c.TOPIC_MODELS, c.flow_topic(1), c.flow_topic(4)]
    for topic in topics:
        model = c.model_for_topic(topic)
        assert model is not None and issubclass(model, BaseModel)
        assert "seq" in model.model_fields
    assert c.model_for_topic("/flow/0/shaped") is None
    assert c.model_for_topic("/flow/1/other") is None
    assert c.model_for_topic("/nope") is None


def test_topic_names_are_those_of_the_contract():
    assert set(c.TOPIC_MODELS) == {"/run/meta", "/plant/state", "/controller/command", "/actuator/arrival",
                                   "/actuator/apply", "/actuator/reject", "/run/event", "/recorder/reject",
                                   "/recorder/settings", "/log/seal"}
    assert c.flow_topic(3) == "/flow/3/shaped"
    assert c.flow_of_topic("/flow/3/shaped") == 3
    with pytest.raises(ValueError):
        c.flow_topic(0)


def test_each_topic_has_one_writing_role_and_the_recorders_are_in_no_batch():
    assert c.topic_role("/run/meta") == c.topic_role("/plant/state") == "plant"
    assert c.topic_role("/flow/7/shaped") == "pathsim" and c.topic_role("/run/event") is None
    assert c.may_write("actuator", "/run/event") and c.may_write("actuator", "/actuator/apply")
    assert not c.may_write("pathsim", "/actuator/apply") and not c.may_write("pathsim", "/run/meta")
    assert not any(c.may_write(role, topic) for role in ("plant", "controller", "pathsim", "actuator")
                   for topic in ("/recorder/reject", "/recorder/settings", "/log/seal"))
    with pytest.raises(LogError, match="not in the sdnloop log contract"):
        c.topic_role("/no/such")


@pytest.mark.parametrize("topic", list(EXAMPLES))
def test_examples_validate_and_round_trip_through_json(topic):
    record = c.parse_record(topic, EXAMPLES[topic])
    assert c.parse_record(topic, record.model_dump_json().encode()) == record


def test_lost_copy_and_dropout_forms():
    lost = c.parse_record("/flow/1/shaped", {"seq": 1, "k": 1, "flow": 1, "t_in": 1.0, "delay": None,
                                             "t_out": None})
    assert lost.delay is None and lost.t_out is None
    dropout = {**EXAMPLES[c.TOPIC_APPLY], "applied": False, "flow": None, "u": [0.0]}
    drop = c.parse_record(c.TOPIC_APPLY, dropout)
    assert drop.flow is None


@pytest.mark.parametrize(("topic", "change", "field"), [
    (c.TOPIC_STATE, {"k": -1}, "k"),
    (c.TOPIC_STATE, {"x": [float("nan")]}, "x.0"),
    (c.TOPIC_STATE, {"x": "2"}, "x"),
    (c.TOPIC_STATE, {"extra": 1}, "extra"),
    (c.TOPIC_ARRIVAL, {"on_time": 1}, "on_time"),
    (c.TOPIC_APPLY, {"flow": 0}, "flow"),
    ("/flow/2/shaped", {"delay": -0.1}, "delay"),
    (c.TOPIC_EVENT, {"seq": -1}, "seq"),
])
def test_invalid_records_name_the_field(topic, change, field):
    with pytest.raises(LogError) as info:
        c.parse_record(topic, {**EXAMPLES[topic], **change})
    assert f"{topic}: {field}" in str(info.value)


def test_missing_field_named():
    data = dict(EXAMPLES[c.TOPIC_STATE])
    del data["t"]
    with pytest.raises(LogError, match="t: Field required"):
        c.parse_record(c.TOPIC_STATE, data)


def test_a_model_on_the_wrong_topic_is_refused():
    state = c.parse_record(c.TOPIC_STATE, EXAMPLES[c.TOPIC_STATE])
    with pytest.raises(LogError, match="expected a ActuatorArrival"):
        c.parse_record(c.TOPIC_ARRIVAL, state)
    with pytest.raises(LogError, match="not in the sdnloop log contract"):
        c.parse_record("/other", EXAMPLES[c.TOPIC_STATE])


def test_schemas_are_json_schema_describing_the_models():
    for model in c.RECORD_MODELS:
        schema = json.loads(c.schema_bytes(model))
        assert schema["$schema"].endswith("2020-12/schema")
        assert schema["type"] == "object"
        assert set(schema["properties"]) == set(model.model_fields)
        assert schema["additionalProperties"] is False
        assert "seq" in schema["required"]
        assert c.schema_name(model) == f"sdnloop.{model.__name__}"
    shaped = json.loads(c.schema_bytes(c.FlowShaped))["properties"]["delay"]
    assert {"type": "null"} in shaped["anyOf"]  # a lost copy's null delay is in the schema


def test_sequencer_numbers_per_topic_and_skips_nothing_on_errors():
    seq = c.Sequencer()
    a = seq.make(c.TOPIC_STATE, k=0, t=0.0, x=[1.0])
    b = seq.make(c.TOPIC_STATE, k=1, t=1.0, x=[1.0])
    e = seq.make(c.TOPIC_EVENT, kind="start", t=0.0)
    assert (a.seq, b.seq, e.seq) == (0, 1, 0)
    with pytest.raises(LogError):
        seq.make(c.TOPIC_STATE, k=-5, t=1.0, x=[1.0])
    assert seq.make(c.TOPIC_STATE, k=2, t=2.0, x=[1.0]).seq == 2
    assert seq.count(c.TOPIC_STATE) == 3 and seq.count(c.TOPIC_APPLY) == 0


def test_envelope_round_trip_and_rejection():
    rec = c.parse_record(c.TOPIC_APPLY, EXAMPLES[c.TOPIC_APPLY])
    blob = c.encode_envelope(c.TOPIC_APPLY, rec, 123, 456)
    assert c.decode_envelope(blob) == (c.TOPIC_APPLY, rec, 123, 456)
    assert c.decode_envelope(c.encode_envelope(c.TOPIC_APPLY, rec, 7))[3] == 7  # publish defaults to log
    with pytest.raises(LogError):
        c.decode_envelope(b"not json")
    bad = json.loads(blob)
    bad["record"]["u"] = "x"
    with pytest.raises(LogError, match="/actuator/apply: u"):
        c.decode_envelope(json.dumps(bad).encode())


def test_meta_holds_the_full_scenario_and_versions():
    sc = scenario_from_dict(PAPER)
    meta = c.make_meta(sc, loop="loop1", seed=3, t0=1.7e9, time_scale=0.01, options={"hmac": False})
    assert scenario_from_dict(meta.scenario) == sc
    assert {"python", "sdnloop", "numpy", "pydantic", "mcap", "eclipse-zenoh"} <= set(meta.versions)
    assert meta.options == {"hmac": False}
    assert c.parse_record(c.TOPIC_META, meta.model_dump_json().encode()) == meta


def test_the_format_document_names_every_topic_and_field():
    doc = (ROOT / "docs" / "log-format.md").read_text(encoding="utf-8")
    for topic, model in [*c.TOPIC_MODELS.items(), ("/flow/<i>/shaped", c.FlowShaped)]:
        assert f"### `{topic}` (`{schema_of(model)[0]}`)" in doc
        for name in model.model_fields:
            assert f"`{name}`" in doc, (topic, name)
    assert c.CONTRACT_VERSION in doc and '"SL" | u8 version = 4 | u8 kind' in doc  # the wire packets' layout
