"""``sdnloop.run_live``: the loop live over Zenoh from Python, its log back, and the command's
refusal as the documented error (real service processes)."""

from __future__ import annotations

import pytest
from helpers import ONE_AT_A_TIME
from test_ros2_topics import router  # noqa: F401  (the fixture: a Zenoh router on a free port)

import sdnloop
from sdnloop.errors import InputError

#: The check whose verdict the host's load can move (a copy made late by a stalled service), not a rule.
LOAD_MOVES = {"timing"}


def paper_loop() -> sdnloop.Loop:
    loop = sdnloop.Loop(plant=([[0.25]], [[1.0]]), h=1.0, d=2, flows=[sdnloop.Exp(0.5)] * 2, x0=[2.0])
    return loop.replace(run__loop="apilive")


def test_a_live_run_from_python_gives_its_log_and_the_log_checks(tmp_path):
    out, keys = tmp_path / "live.mcap", tmp_path / "keys"
    ids = sdnloop.new_keys(keys)
    assert set(ids) == {"plant", "controller", "pathsim", "actuator"} and (keys / "keyring.json").is_file()
    log = sdnloop.run_live(paper_loop(), steps=40, seed=3, out=out, keys=keys)
    assert out.exists() and log.complete
    assert log.meta is not None and log.meta.loop == "apilive" and log.meta.authenticated
    states = log.to_pandas("/plant/state")
    assert len(states) >= 40 and states["x"][0] == [2.0]
    verdict = sdnloop.check_log(log, keyring=keys)  # signed with these keys: who wrote what, proved
    assert verdict.authorship_verified
    assert [c.name for c in verdict.failed if c.name not in LOAD_MOVES] == []
    assert {c.name for c in verdict.checks} >= {"deadline_rule", "model_consistency", "completeness"}
    sdnloop.new_keys(tmp_path / "other")
    assert not sdnloop.check_log(log, keyring=tmp_path / "other").ok  # another keyring proves nothing
    with pytest.raises(InputError, match="exists"):
        sdnloop.new_keys(keys)


def test_a_setting_the_command_refuses_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="time_scale"):
        sdnloop.run_live(paper_loop(), steps=5, time_scale=-1.0, out=tmp_path / "x.mcap")


@ONE_AT_A_TIME  # fifteen services and the links: not beside another heavy test
def test_a_shared_scenario_runs_every_loop_and_gives_one_log(tmp_path):
    from helpers import EXAMPLES

    from sdnloop.shared_scenario import load_shared_scenario

    out = tmp_path / "shared.mcap"  # read already, as simulate_shared takes it too (a path: the test below)
    run = sdnloop.run_live(load_shared_scenario(EXAMPLES / "shared.toml"), steps=40, out=out)
    assert isinstance(run, sdnloop.SharedRun) and run.path == out
    assert run.loops == ("loopA", "loopB", "loopC")
    assert set(run.network_rate) == set(run.loops) and run.summary["links"]["core"]["taken"] > 0
    for loop in run.loops:
        log = run.log(loop)
        assert log.meta is not None and log.meta.loop == loop and log.complete
        assert len(log.records("/actuator/apply")) == 40
        verdict = sdnloop.check_log(log)
        kept = {c.name for c in verdict.checks if c.ok}
        assert kept >= {"deadline_rule", "model_consistency", "completeness"}
    with pytest.raises(InputError, match="loop: expected one of loopA"):
        run.log("loopZ")


def test_a_shared_scenario_refuses_what_only_one_loop_takes(tmp_path):
    from helpers import EXAMPLES, PAPER_TOML

    for option in ({"K": -0.5}, {"keys": tmp_path}, {"foxglove": 8765}, {"ros2": True}):
        with pytest.raises(InputError, match=f"{next(iter(option))}: not for a shared scenario"):
            sdnloop.run_live(EXAMPLES / "shared.toml", steps=5, **option)  # type: ignore[call-overload]
    with pytest.raises(InputError, match=r"a scenario of one loop; pass sdnloop\.Loop\.from_scenario"):
        sdnloop.run_live(PAPER_TOML, steps=5)
    with pytest.raises(InputError, match="foxglove: expected a port 1-65535"):
        sdnloop.run_live(paper_loop(), steps=5, foxglove=70000)
    assert list(tmp_path.iterdir()) == []  # nothing started, nothing written


class _Running:
    """A call running in a thread, with the ``poll()`` of a process (for the live-view client)."""

    def __init__(self, call) -> None:
        import concurrent.futures

        self._pool = concurrent.futures.ThreadPoolExecutor(1)
        self.future = self._pool.submit(call)
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.future.done():
            self.returncode = 1 if self.future.exception() else 0
        return self.returncode

    def result(self, timeout: float):
        try:
            return self.future.result(timeout)
        finally:
            self._pool.shutdown(wait=False)


def test_a_live_run_served_to_foxglove_is_watched_while_the_call_waits(tmp_path):
    pytest.importorskip("foxglove", reason="the live view needs foxglove-sdk (the live extra)")
    from test_live_view import watch

    from sdnloop.session import free_port

    out, port = tmp_path / "viewed.mcap", free_port()
    running = _Running(lambda: sdnloop.run_live(paper_loop(), steps=60, out=out, foxglove=port))
    seen = watch(port, running, timeout_s=90)  # until the run's end closes the view
    log = running.result(timeout=60)
    assert seen.closed_by_server and seen.status == []
    assert {"/plant/state", "/actuator/apply"} <= set(seen.topics())
    logged = {m.seq: m.k for m in log.records("/actuator/apply")}
    received = seen.on("/actuator/apply")
    assert received and all(logged[m["seq"]] == m["k"] for _, m in received)  # each one its record


def test_a_live_run_publishes_ros2_topics_an_rmw_zenoh_client_receives(router, tmp_path):  # noqa: F811
    import dataclasses
    import threading

    from bags import PACKAGE_DIR, expected, plain
    from test_ros2_topics import TIME
    from zenoh_ros2_sdk import ROS2Subscriber
    from zenoh_ros2_sdk.session import ZenohSession
    from zenoh_ros2_sdk.utils import get_type_hash

    sdk = ZenohSession.get_instance("127.0.0.1", router)
    sdk.register_message_type(TIME[1], TIME[0])
    msg_type = "sdnloop_msgs/msg/ActuatorApply"
    text = (PACKAGE_DIR / "msg" / "ActuatorApply.msg").read_text(encoding="utf-8")
    got: list[dict] = []
    first = threading.Event()

    def on_message(msg) -> None:
        got.append(plain(dataclasses.asdict(msg)))
        first.set()

    sub = ROS2Subscriber(topic="/actuator/apply", msg_type=msg_type, callback=on_message, msg_definition=text,
                         router_ip="127.0.0.1", router_port=router,
                         type_hash=get_type_hash(msg_type, msg_definition=text, dependencies=dict([TIME])))
    out = tmp_path / "ros2.mcap"
    running = _Running(lambda: sdnloop.run_live(paper_loop(), steps=100, out=out,
                                                ros2=f"tcp/127.0.0.1:{router}"))
    try:
        assert first.wait(60), "no ROS 2 message on /actuator/apply within 60 s"
        log = running.result(timeout=120)
    finally:
        sub.close()
        sdk.close()
    assert len(log.records("/actuator/apply")) == 100

    def order(m: dict) -> tuple:
        return m["_time"], m["seq"]

    stamped = [{**m, "_time": m["stamp"]["sec"] * 10**9 + m["stamp"]["nanosec"]} for m in got]
    assert sorted(stamped, key=order) == sorted(expected(out)["/actuator/apply"], key=order)


def test_a_live_sweep_runs_a_demo_per_point_and_keeps_each_log(tmp_path):
    swept = sdnloop.sweep(paper_loop(), "d", [2, 3], runs=2, steps=30, live=True, time_scale=0.01,
                          out=tmp_path / "live")
    assert swept.summary["failed"] == 0 and swept.csv is not None and swept.csv.is_file()
    for i, row in enumerate(swept.rows):
        assert row["log"] == str(tmp_path / "live" / f"point-{i:04d}.mcap")
        log = sdnloop.read_log(row["log"])
        assert log.meta is not None and log.meta.loop == "apilive" and log.scenario().d == row["param_d"]
        assert row["J_live"] is not None and row["measured"] in ("stable", "unstable", "inconclusive")
