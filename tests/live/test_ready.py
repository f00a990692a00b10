"""The start handshake (sdnloop.service.ready): ready tokens over real Zenoh sessions on loopback,
and the one wait for them, which wakes on a token, a stop or a child's exit, never on a poll."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import pytest
import zenoh
from helpers import free_port

from sdnloop.service.ready import declare_ready, loop_ready_names, ready_names, wait_ready, wait_started
from sdnloop.service.stop import StopFlag
from sdnloop.session import SessionOptions, open_session

LOOP = "ready-test"


@pytest.fixture
def pair():
    """Two peer sessions, the second connected to the first."""
    port = free_port()
    a = open_session(SessionOptions(listen=[f"tcp/127.0.0.1:{port}"]))
    b = open_session(SessionOptions(connect=[f"tcp/127.0.0.1:{port}"]))
    yield a, b
    b.close()
    a.close()


def test_the_names_of_a_loop_are_its_roles_and_a_shaper_per_flow():
    assert ready_names("controller", 3) == ["controller"]
    assert ready_names("pathsim", 3) == ["pathsim-1", "pathsim-2", "pathsim-3"]
    assert ready_names("pathsim", 3, flows=[3, 1]) == ["pathsim-1", "pathsim-3"]
    assert loop_ready_names(["record", "pathsim", "actuator"], 2) == ["record", "pathsim-1", "pathsim-2",
                                                                     "actuator"]


def test_tokens_already_up_are_seen_at_once(pair):
    a, b = pair
    tokens = declare_ready(a, LOOP, ["controller", "pathsim-1"])
    t = time.monotonic()
    assert wait_ready(b, LOOP, ["controller", "pathsim-1"], timeout_s=10) == []
    assert time.monotonic() - t < 5
    for token in tokens:
        token.undeclare()


def test_a_token_that_comes_later_ends_the_wait_when_it_comes(pair):
    a, b = pair
    tokens: list = []
    later = threading.Timer(0.3, lambda: tokens.extend(declare_ready(a, LOOP, ["actuator"])))
    t = time.monotonic()
    later.start()  # the token comes 0.3 s later: that is the case under test, not a wait
    assert wait_ready(b, LOOP, ["actuator"], timeout_s=20) == []
    assert 0.25 < time.monotonic() - t < 10
    later.join()
    tokens[0].undeclare()


def test_a_timeout_names_who_is_missing_in_the_order_asked(pair):
    a, b = pair
    tokens = declare_ready(a, LOOP, ["record"])
    t = time.monotonic()
    missing = wait_ready(b, LOOP, ["controller", "record", "actuator"], timeout_s=0.5)
    assert missing == ["controller", "actuator"]
    assert 0.45 < time.monotonic() - t < 5
    tokens[0].undeclare()


def test_a_token_that_went_away_does_not_count(pair):
    a, b = pair
    token = declare_ready(a, LOOP, ["plant"])[0]
    assert wait_ready(b, LOOP, ["plant"], timeout_s=10) == []
    gone = threading.Event()
    watch = b.liveliness().declare_subscriber(
        f"sdnloop/{LOOP}/ready/plant", lambda s: gone.set() if s.kind == zenoh.SampleKind.DELETE else None)
    token.undeclare()
    assert gone.wait(10), "the token's end was not seen"
    assert wait_ready(b, LOOP, ["plant"], timeout_s=0.3) == ["plant"]
    watch.undeclare()


def test_a_stop_ends_the_wait(pair):
    _, b = pair
    stop = StopFlag(install=False)
    threading.Timer(0.2, stop.set).start()  # a stop 0.2 s into the wait: the case under test
    t = time.monotonic()
    assert wait_ready(b, LOOP, ["controller"], timeout_s=30, stop=stop) == ["controller"]
    assert time.monotonic() - t < 10


def test_waiting_for_a_child_ends_when_it_dies(pair):
    _, b = pair
    proc = subprocess.Popen([sys.executable, "-c", "raise SystemExit(3)"])
    t = time.monotonic()
    assert wait_started(b, LOOP, proc, ["controller"], timeout_s=60) == ["controller"]
    assert time.monotonic() - t < 30
    assert proc.poll() == 3
