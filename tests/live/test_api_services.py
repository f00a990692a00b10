"""``sdnloop.start_service``: the services of a run started one by one from Python, as the README's
recipe starts them by hand (real processes, real Zenoh sessions on loopback), and the recorder's log
checked; a service's refusal as the documented error."""

from __future__ import annotations

import contextlib

import pytest
from helpers import PAPER_TOML

import sdnloop
from sdnloop.errors import InputError
from sdnloop.session import free_port

#: The check whose verdict the host's load can move (a copy made late by a stalled service), not a rule.
LOAD_MOVES = {"timing"}
STEPS = 40


def hand_loop() -> sdnloop.Loop:
    return sdnloop.Loop.from_scenario(PAPER_TOML, run__loop="byhand")


def test_the_recipes_services_started_from_python_record_a_run_that_checks(tmp_path):
    keys, out = tmp_path / "keys", tmp_path / "byhand.mcap"
    sdnloop.new_keys(keys)
    loop, endpoint = hand_loop(), f"tcp/127.0.0.1:{free_port()}"
    with contextlib.ExitStack() as running:
        record = running.enter_context(sdnloop.start_service("record", loop, listen=endpoint, steps=STEPS,
                                                             keys=keys, out=out))
        assert record.wait_ready(60) is record and record.returncode is None
        plant = running.enter_context(sdnloop.start_service("plant", loop, connect=endpoint, steps=STEPS,
                                                            keys=keys, wait_ready=60.0))
        others = [running.enter_context(sdnloop.start_service(name, loop, connect=endpoint, steps=STEPS,
                                                              keys=keys))
                  for name in ("controller", "pathsim", "actuator")]
        for service in (*others, plant):  # in any order: the plant fixes t0 once the others are ready
            service.wait_ready(60)
        for service in (plant, *others):
            assert service.wait(120) == 0, service.stderr
        assert record.wait(60) == 0, record.stderr  # it ends by itself once every source has stopped
    assert plant.summary is not None and plant.summary.get("service") == "plant"
    assert record.summary is not None and record.summary != {}
    log = sdnloop.read_log(out)
    assert log.complete and log.meta is not None and log.meta.loop == "byhand"
    assert len(log.records("/actuator/apply")) == STEPS
    verdict = sdnloop.check_log(log, keyring=keys)
    assert verdict.authorship_verified
    assert [c.name for c in verdict.failed if c.name not in LOAD_MOVES] == []


def test_a_router_from_python_is_ready_once_it_listens_and_stops_cleanly():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with sdnloop.start_service("router", listen=endpoint) as router:
        router.wait_ready(30)
        assert router.returncode is None
    assert router.returncode == 0 and router.summary == {"service": "router", "listen": [endpoint]}


def test_what_a_service_refuses_is_an_input_error_naming_its_flag(tmp_path):
    service = sdnloop.start_service("actuator", hand_loop(), connect=f"tcp/127.0.0.1:{free_port()}",
                                    watchdog=-3, no_auth=True)
    with pytest.raises(InputError, match="--watchdog"):
        service.wait_ready(60)
    assert service.returncode == 2
