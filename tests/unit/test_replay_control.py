"""The replay's control commands: JSON queries and key presses (``sdnloop.offline.replay_control``)."""

from __future__ import annotations

import pytest

from sdnloop.errors import InputError
from sdnloop.log.selection import LogWindow, TopicFilter
from sdnloop.offline.playback import Playback
from sdnloop.offline.replay_control import (
    SEEK_STEP_S,
    ControlCommand,
    apply_command,
    commands_of_keys,
    parse_command,
)

S = 1_000_000_000
TIMES = [i * S for i in range(20)]


def test_json_commands_parse():
    assert parse_command(b'{"op": "pause"}') == ControlCommand("pause")
    assert parse_command(b'{"op": "seek", "t": 3}') == ControlCommand("seek", t=3.0)
    assert parse_command(b'{"op": "seek", "by": -2.5}') == ControlCommand("seek", by=-2.5)
    assert parse_command(b'{"op": "rate", "rate": 2}') == ControlCommand("rate", rate=2.0)


@pytest.mark.parametrize(("payload", "field"), [
    (b"not json", "command"), (b'{"op": "jump"}', "op"), (b'{"op": "quit"}', "op"),
    (b'{"op": "seek"}', "seek"), (b'{"op": "seek", "t": "x"}', "t"), (b'{"op": "rate"}', "rate"),
    (b'{"op": "seek", "t": true}', "t"), (b"[1]", "op"),
    (b'{"op": "seek", "t": 1' + b"0" * 400 + b"}", "t"),  # too large for a float: not an OverflowError
])
def test_bad_json_commands_name_the_field(payload, field):
    with pytest.raises(InputError, match=field):
        parse_command(payload)


def test_keys_and_arrows():
    assert commands_of_keys(b" s\x1b[C\x1b[Dxq") == [
        ControlCommand("toggle"), ControlCommand("step"), ControlCommand("seek", by=SEEK_STEP_S),
        ControlCommand("seek", by=-SEEK_STEP_S), ControlCommand("quit")]
    assert commands_of_keys(b"\x1b[A+") == [ControlCommand("seek", by=SEEK_STEP_S)]  # up arrow ignored


def test_commands_drive_the_playback():
    pb = Playback(TIMES, LogWindow(0), paused=True)
    assert apply_command(pb, 0.0, ControlCommand("step")) == [0]
    apply_command(pb, 0.0, ControlCommand("seek", by=SEEK_STEP_S))
    assert apply_command(pb, 0.0, ControlCommand("step")) == [5]
    apply_command(pb, 0.0, ControlCommand("rate", rate=3.0))
    apply_command(pb, 0.0, ControlCommand("resume"))
    assert pb.due(1.0) == [6, 7, 8]
    with pytest.raises(InputError, match="rate"):
        apply_command(pb, 1.0, ControlCommand("rate", rate=-1.0))


def test_topic_filter():
    f = TopicFilter.of(["/flow/*", "/plant/state"], ["/flow/2/*"])
    assert f.keeps("/flow/1/shaped") and f.keeps("/plant/state")
    assert not f.keeps("/flow/2/shaped") and not f.keeps("/actuator/apply")
    assert TopicFilter.of(None, ["/run/*"]).keeps("/plant/state")
