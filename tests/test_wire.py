"""Wire packets: round trips, every rejection reason, HMAC sign/verify/tamper, keys, key expressions."""

from __future__ import annotations

import hashlib
import hmac
import json
import struct

import pytest

from sdnloop.errors import InputError, SdnloopError
from sdnloop.wire import (
    MAX_PAYLOAD_BYTES,
    REASONS,
    CommandCopy,
    StateSample,
    WireError,
    decode_command,
    decode_state,
    encode,
    flow_of_key,
    flow_rx_all_key,
    flow_rx_key,
    flow_tx_key,
    load_key,
    log_all_key,
    log_key,
    mac_message,
    sign,
    state_key,
    verify,
)

KEY = b"0123456789abcdef0123456789abcdef"


def command(**kw) -> CommandCopy:
    fields = dict(loop="loop1", k=7, flow=2, seq=15, t_send=7.0, u=[-0.723, 1.5e-3])
    fields.update(kw)
    return CommandCopy(**fields)


def command_dict(**kw) -> dict:
    d = json.loads(encode(command()))
    d.update(kw)
    return d


def raw(d: dict) -> bytes:
    return json.dumps(d).encode()


# -- round trips --------------------------------------------------------------------------------

def test_command_round_trip_is_exact():
    c = command(u=[0.1, -0.0, 1e-300, 123456789.123456789], t_send=1 / 3)
    back = decode_command(encode(c))
    assert back == c
    assert back.u[1] == 0.0 and str(back.u[1]) == "-0.0"  # the sign of zero survives
    assert back.t_send == 1 / 3


def test_state_round_trip():
    s = StateSample(loop="a-b_c", k=0, t=0.0, x=[2.0, -1.25], seq=0)
    assert decode_state(encode(s)) == s


def test_encode_is_compact_json_with_every_field():
    d = json.loads(encode(command()))
    assert set(d) == {"loop", "k", "flow", "seq", "t_send", "u", "mac"}
    assert d["mac"] is None
    assert b" " not in encode(command())


def test_decoders_accept_zenoh_like_buffers():
    b = encode(command())
    assert decode_command(bytearray(b)) == command()
    assert decode_command(memoryview(b)) == command()


def test_packets_are_frozen():
    c = command()
    with pytest.raises(ValueError):
        c.k = 8  # type: ignore[misc]


def test_json_integers_are_accepted_for_float_fields():
    assert decode_command(raw(command_dict(t_send=7, u=[1, 2]))).u == [1.0, 2.0]


# -- each rejection reason ----------------------------------------------------------------------

@pytest.mark.parametrize(("payload", "reason", "names"), [
    (b"x" * (MAX_PAYLOAD_BYTES + 1), "oversized", ""),
    (b"\xff\xfe{}", "not_utf8", ""),
    (b'{"loop": ', "not_json", ""),
    (b"", "not_json", ""),
    (b"[1, 2]", "not_object", ""),
    (b'{"loop":"l","k":7,"k":8,"flow":2,"seq":1,"t_send":1,"u":[1]}', "duplicate_field", "'k'"),
    (b'"text"', "not_object", ""),
    (raw({k: v for k, v in command_dict().items() if k != "k"}), "missing_field", "k"),
    (raw(command_dict(extra=1)), "unknown_field", "extra"),
    (raw(command_dict(k="7")), "wrong_type", "k"),
    (raw(command_dict(k=7.0)), "wrong_type", "k"),
    (raw(command_dict(k=True)), "wrong_type", "k"),
    (raw(command_dict(u="1 2")), "wrong_type", "u"),
    (raw(command_dict(u=[1, None])), "wrong_type", "u.1"),
    (raw(command_dict(loop="a/b")), "wrong_type", "loop"),
    (raw(command_dict(mac="zz")), "wrong_type", "mac"),
    (raw(command_dict(k=-1)), "out_of_range", "k"),
    (raw(command_dict(flow=0)), "out_of_range", "flow"),
    (raw(command_dict(seq=2**60)), "out_of_range", "seq"),
    (raw(command_dict(u=[])), "wrong_length", "u"),
    (b'{"loop":"loop1","k":7,"flow":2,"seq":15,"t_send":NaN,"u":[1]}', "non_finite", "NaN"),
    (b'{"loop":"loop1","k":7,"flow":2,"seq":15,"t_send":1,"u":[-Infinity]}', "non_finite", "Infinity"),
    (b'{"loop":"loop1","k":7,"flow":2,"seq":15,"t_send":1e999,"u":[1]}', "non_finite", "t_send"),
])
def test_command_rejections(payload, reason, names):
    with pytest.raises(WireError) as info:
        decode_command(payload)
    assert info.value.reason == reason
    assert reason in REASONS
    assert names in str(info.value)
    assert "\n" not in str(info.value)
    assert isinstance(info.value, SdnloopError)


def test_wrong_vector_length_given_the_expected_size():
    with pytest.raises(WireError) as info:
        decode_command(encode(command(u=[1.0, 2.0])), q=1)
    assert info.value.reason == "wrong_length" and "u: expected 1" in str(info.value)
    with pytest.raises(WireError) as info:
        decode_state(encode(StateSample(loop="l", k=0, t=0.0, x=[1.0], seq=0)), n=2)
    assert info.value.reason == "wrong_length" and "x: expected 2" in str(info.value)
    assert decode_command(encode(command(u=[1.0, 2.0])), q=2).u == [1.0, 2.0]


def test_a_state_is_not_a_command_and_vice_versa():
    state = encode(StateSample(loop="l", k=0, t=0.0, x=[1.0], seq=0))
    with pytest.raises(WireError) as info:
        decode_command(state)
    assert info.value.reason in {"missing_field", "unknown_field"}
    with pytest.raises(WireError):
        decode_state(encode(command()))


def test_deep_nesting_is_rejected_not_a_crash():
    with pytest.raises(WireError):
        decode_command(b"[" * 100_000 + b"]" * 100_000)


# -- HMAC ---------------------------------------------------------------------------------------

def test_sign_then_verify():
    signed = sign(command(), KEY)
    assert signed.mac is not None and len(signed.mac) == 64
    assert verify(signed, KEY)
    assert verify(decode_command(encode(signed)), KEY)  # survives the wire


def test_mac_is_hmac_sha256_of_the_documented_canonical_bytes():
    c = command(loop="ab", k=3, flow=1, t_send=0.5, u=[1.0])
    expected = (b"sdnloop-command-v1\0" + struct.pack(">H", 2) + b"ab" + struct.pack(">Q", 3)
                + struct.pack(">I", 1) + struct.pack(">d", 0.5)
                + struct.pack(">I", 1) + struct.pack(">d", 1.0))
    assert mac_message(c) == expected
    assert sign(c, KEY).mac == hmac.new(KEY, expected, hashlib.sha256).hexdigest()


@pytest.mark.parametrize("change", [
    {"loop": "loop2"}, {"k": 8}, {"flow": 1}, {"t_send": 7.000000001}, {"u": [-0.723, 1.6e-3]},
    {"u": [-0.723]},
])
def test_tampering_with_a_covered_field_breaks_the_mac(change):
    signed = sign(command(), KEY)
    assert not verify(signed.model_copy(update=change), KEY)


def test_seq_is_not_covered():
    signed = sign(command(), KEY)
    assert verify(signed.model_copy(update={"seq": 99}), KEY)


def test_wrong_key_unsigned_and_forged_mac_fail():
    signed = sign(command(), KEY)
    assert not verify(signed, KEY + b"x")
    assert not verify(command(), KEY)
    flipped = signed.mac[:-1] + ("0" if signed.mac[-1] != "0" else "1")
    assert not verify(signed.model_copy(update={"mac": flipped}), KEY)


def test_empty_key_is_an_input_error():
    with pytest.raises(InputError):
        sign(command(), b"")


# -- keys -----------------------------------------------------------------------------------------

def test_load_key_from_file_strips_whitespace(tmp_path):
    p = tmp_path / "key"
    p.write_bytes(b"  s3cret-key\n")
    assert load_key(p) == b"s3cret-key"
    assert load_key(f"file:{p}") == b"s3cret-key"


def test_load_key_from_env(monkeypatch):
    monkeypatch.setenv("MY_LOOP_KEY", "abc")
    assert load_key("env:MY_LOOP_KEY") == b"abc"
    monkeypatch.setenv("SDNLOOP_HMAC_KEY", "default")
    assert load_key() == b"default"


@pytest.mark.parametrize("case", ["missing_file", "empty_file", "directory", "unset_env", "empty_env"])
def test_load_key_errors_are_one_line_input_errors(tmp_path, monkeypatch, case):
    monkeypatch.delenv("NO_SUCH_KEY_VAR", raising=False)
    monkeypatch.setenv("EMPTY_KEY_VAR", "  ")
    (tmp_path / "empty").write_bytes(b"\n")
    source = {"missing_file": str(tmp_path / "nope"), "empty_file": str(tmp_path / "empty"),
              "directory": str(tmp_path), "unset_env": "env:NO_SUCH_KEY_VAR",
              "empty_env": "env:EMPTY_KEY_VAR"}
    with pytest.raises(InputError) as info:
        load_key(source[case])
    assert str(info.value).startswith("key: ") and "\n" not in str(info.value)


# -- key expressions ------------------------------------------------------------------------------

def test_key_expressions():
    assert state_key("loop1") == "sdnloop/loop1/state"
    assert flow_tx_key("loop1", 3) == "sdnloop/loop1/flow/3/tx"
    assert flow_rx_key("loop1", 3) == "sdnloop/loop1/flow/3/rx"
    assert flow_rx_all_key("loop1") == "sdnloop/loop1/flow/*/rx"
    assert log_key("loop1", "actuator") == "sdnloop/loop1/log/actuator"
    assert log_all_key("loop1") == "sdnloop/loop1/log/*"
    assert flow_of_key("sdnloop/loop1/flow/12/rx") == 12
    for bad in ("sdnloop/loop1/flow/0/rx", "sdnloop/loop1/flow/x/rx", "sdnloop/loop1/state",
                "sdnloop/loop1/flow/1/zz", "sdnloop/loop1/flow/²/rx"):
        assert flow_of_key(bad) is None


@pytest.mark.parametrize("loop", ["", "a/b", "a*", "x" * 65, "é"])
def test_key_builders_reject_loop_ids_unsafe_in_a_key(loop):
    with pytest.raises(InputError):
        state_key(loop)


def test_key_builders_reject_bad_flows():
    for flow in (0, -1, True, 1.0):
        with pytest.raises(InputError):
            flow_tx_key("loop1", flow)  # type: ignore[arg-type]


def test_the_shapers_peek_reads_k_and_t_send_and_names_what_is_wrong():
    from sdnloop.wire import peek_command

    good = encode(CommandCopy(loop="loop1", k=7, flow=1, seq=0, t_send=7.25, u=[0.5]))
    assert peek_command(good) == (7, 7.25)
    assert peek_command(b'{"k":3,"t_send":3}') == (3, 3.0)  # the rest is the actuator's to judge
    for payload, reason in [(b"garbage", "not_json"), (b"[1, 2]", "not_object"),
                            (b'{"t_send":1.0}', "wrong_type"), (b'{"k":true,"t_send":1.0}', "wrong_type"),
                            (b'{"k":-1,"t_send":1.0}', "wrong_type"), (b'{"k":1,"t_send":"1"}', "wrong_type"),
                            (b'{"k":1,"t_send":' + b"9" * 400 + b"}", "non_finite"),
                            (b'{"k":1,"t_send":1e400}', "non_finite")]:
        with pytest.raises(WireError) as info:
            peek_command(payload)
        assert info.value.reason == reason, payload
