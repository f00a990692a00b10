"""The replay's control commands: JSON queries and key presses (``sdnloop.live.replay_control``)."""

from __future__ import annotations

import pytest

from sdnloop.errors import InputError
from sdnloop.live.playback import Playback
from sdnloop.live.replay_control import (
    SEEK_STEP_S,
    ControlCommand,
    apply_command,
    commands_of_keys,
    parse_command,
)
from sdnloop.log.selection import LogTimebase, LogWindow, TimeValue, TopicFilter

S = 1_000_000_000
TIMES = [i * S for i in range(20)]


def test_json_commands_parse():
    assert parse_command(b'{"op": "pause"}') == ControlCommand("pause")
    assert parse_command(b'{"op": "seek", "t": 3}') == ControlCommand("seek", t=TimeValue(3.0))
    assert parse_command(b'{"op": "seek", "by": -2.5}') == ControlCommand("seek", by=TimeValue(-2.5))
    assert parse_command(b'{"op": "rate", "rate": 2}') == ControlCommand("rate", rate=2.0)


@pytest.mark.parametrize(("payload", "field"), [
    (b"not json", "command"), (b'{"op": "jump"}', "op"), (b'{"op": "quit"}', "op"),
    (b'{"op": "seek"}', "seek"), (b'{"op": "seek", "t": "x"}', "t"), (b'{"op": "rate"}', "rate"),
    (b'{"op": "seek", "t": true}', "t"), (b"[1]", "op"), (b'{"op": "seek", "t": "1.5k"}', "t"),
    (b'{"op": "seek", "by": "5 minutes"}', "by"), (b'{"op": "rate", "rate": "2"}', "rate"),
    (b'{"op": "seek", "t": 1' + b"0" * 400 + b"}", "t"),  # too large for a float: not an OverflowError
])
def test_bad_json_commands_name_the_field(payload, field):
    with pytest.raises(InputError, match=field):
        parse_command(payload)


def test_keys_and_arrows():
    assert commands_of_keys(b" s\x1b[C\x1b[Dxq") == [
        ControlCommand("toggle"), ControlCommand("step"), ControlCommand("seek", by=TimeValue(SEEK_STEP_S)),
        ControlCommand("seek", by=TimeValue(-SEEK_STEP_S)), ControlCommand("quit")]
    # the up arrow is no command
    assert commands_of_keys(b"\x1b[A+") == [ControlCommand("seek", by=TimeValue(SEEK_STEP_S))]


def test_commands_drive_the_playback():
    pb = Playback(TIMES, LogWindow(0), paused=True)
    assert apply_command(pb, 0.0, ControlCommand("step")) == [0]
    apply_command(pb, 0.0, ControlCommand("seek", by=TimeValue(SEEK_STEP_S)))
    assert apply_command(pb, 0.0, ControlCommand("step")) == [5]
    apply_command(pb, 0.0, ControlCommand("rate", rate=3.0))
    apply_command(pb, 0.0, ControlCommand("resume"))
    assert pb.due(1.0) == [6, 7, 8]
    with pytest.raises(InputError, match="rate"):
        apply_command(pb, 1.0, ControlCommand("rate", rate=-1.0))


def test_seeks_in_the_forms_of_start_offset():
    assert parse_command(b'{"op": "seek", "t": "30k"}') == ControlCommand("seek", t=TimeValue(30.0, "k"))
    assert parse_command(b'{"op": "seek", "t": "2.5w"}') == ControlCommand("seek", t=TimeValue(2.5, "w"))
    assert parse_command(b'{"op": "seek", "by": "-3"}') == ControlCommand("seek", by=TimeValue(-3.0))


def test_seeks_move_in_model_seconds_and_periods_of_the_run():
    # a run at 10 ms per model second with h = 2: record i logged at model second 100 i (period 50 i),
    # its t0 one log second after the first record
    times = [5 * S + i * S for i in range(20)]
    tb = LogTimebase(4 * S, times[-1], 5 * S, 0.01, 2.0)
    pb = Playback(times, LogWindow(times[0]), paused=True, timebase=tb)
    apply_command(pb, 0.0, parse_command(b'{"op": "seek", "t": 300}'))
    assert pb.status(0.0).position_s == pytest.approx(300.0) and pb.step(0.0) == [3]
    apply_command(pb, 0.0, parse_command(b'{"op": "seek", "t": "250k"}'))  # model second 500
    assert pb.step(0.0) == [5]
    apply_command(pb, 0.0, parse_command(b'{"op": "seek", "t": "4w"}'))  # 4 log s after the first record
    assert pb.status(0.0).position_s == pytest.approx(300.0)
    apply_command(pb, 0.0, parse_command(b'{"op": "seek", "by": "1w"}'))  # 1 log second on: 100 model s
    assert pb.status(0.0).position_s == pytest.approx(400.0)
    apply_command(pb, 0.0, ControlCommand("seek", by=TimeValue(SEEK_STEP_S)))
    assert pb.status(0.0).position_s == pytest.approx(405.0)  # a key moves 5 model seconds


def test_a_period_seek_on_a_log_without_h_is_refused_naming_t():
    times = [i * S for i in range(5)]
    pb = Playback(times, LogWindow(0), paused=True)  # no timebase: no h
    with pytest.raises(InputError, match=r"^t: 2k counts periods"):
        apply_command(pb, 0.0, parse_command(b'{"op": "seek", "t": "2k"}'))


def test_topic_filter():
    f = TopicFilter.of(["/flow/*", "/plant/state"], ["/flow/2/*"])
    assert f.keeps("/flow/1/shaped") and f.keeps("/plant/state")
    assert not f.keeps("/flow/2/shaped") and not f.keeps("/actuator/apply")
    assert TopicFilter.of(None, ["/run/*"]).keeps("/plant/state")
