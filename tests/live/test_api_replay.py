"""``sdnloop.replay``: a replay driven from Python (a handle's play, pause, step, seek, speed, wait,
stop, in a thread), received by a real Zenoh subscriber on loopback and by a real WebSocket client
of its live view."""

from __future__ import annotations

import pytest
from test_replay import Listener, _expected, _play_order, _received, listener, log  # noqa: F401

import sdnloop
from sdnloop.errors import InputError, SdnloopError
from sdnloop.session import free_port


def test_a_replay_from_python_steps_seeks_and_plays_what_the_command_plays(log, listener):  # noqa: F811
    every = _expected(log, 0.0, None)
    with sdnloop.replay(log, connect=listener.endpoint, paused=True, speed=5, start_delay=0.2) as r:
        status = r.status()
        assert status["state"] == "paused" and status["sent"] == 0 and r.speed == 5.0
        assert _received(listener.nothing_beyond(0, 0.5)) == [], "paused from the start: nothing sent"
        for n in (1, 2):
            status = r.step()
            assert status["state"] == "paused" and status["sent"] == n, status
            assert len(listener.wait_for(n, 10)) >= n
        assert _received(listener.nothing_beyond(2, 0.3)) == every[:2], "a step sends exactly the next record"
        status = r.seek(0.8)
        assert status["position_s"] == pytest.approx(0.8) and status["sent"] == 2
        r.step()
        after = [row for row in every if row[0] >= every[0][0] + 800_000_000]
        assert len(listener.wait_for(3, 10)) >= 3
        assert _received(listener.wait_for(0, 0))[2] == after[0], "the step after the seek: its next record"
        with pytest.raises(InputError, match="rate"):
            r.speed = -1
        r.speed = 10
        assert r.speed == 10.0
        assert r.play()["state"] == "playing"
        summary = r.wait(30)
    got = sorted(_received(listener.wait_for(2 + len(after), 10)), key=_play_order)
    assert summary["sent"] == len(got) == 2 + len(after) and got == every[:2] + after
    assert summary["rate"] == 5.0 and not r.running  # the command's --rate, changed on the way
    with pytest.raises(SdnloopError, match="it has ended"):
        r.pause()


def test_a_looping_replay_runs_until_stopped(log, listener):  # noqa: F811
    total = len(_expected(log, 0.0, None))
    r = sdnloop.replay(log, connect=listener.endpoint, loop=True, speed=20, start_delay=0.0)
    try:
        assert len(listener.wait_for(total + 1, 30)) > total, "a second pass began"
        assert r.running
    finally:
        summary = r.stop()
    assert summary["passes"] >= 1 and summary["sent"] > total and not r.running


def test_a_replay_served_live_is_watched_by_a_websocket_client(log):  # noqa: F811
    pytest.importorskip("foxglove", reason="the live view needs foxglove-sdk (the live extra)")
    from test_live_view import watch

    port = free_port()
    with sdnloop.replay(log, port=port, speed=2, paused=True, start_delay=0.0) as r:
        assert r.url is not None and str(port) in r.url

        class Playing:  # the watcher's view of the replay, as of a process
            returncode = None

            @staticmethod
            def poll():
                return None if r.running else 0

        r.play()
        seen = watch(port, Playing, timeout_s=30)  # until the end of the replay closes the view
        summary = r.wait(30)
    assert seen.closed_by_server and seen.status == []
    assert {"/plant/state", "/actuator/apply"} <= set(seen.topics())
    assert len(seen.on("/plant/state")) > 0 and summary["live"]["dropped"] == 0


def test_a_connect_where_nothing_listens_is_the_calls_input_error(log):  # noqa: F811
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nothing listens there
    with pytest.raises(InputError, match=f"--connect: no peer or router reachable at {endpoint}"):
        sdnloop.replay(log, connect=endpoint)
