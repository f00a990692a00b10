"""``sdnloop replay``: a real Zenoh subscriber on loopback receives the log's records, paced by --rate."""

from __future__ import annotations

import fnmatch
import json
import re
import signal
import subprocess
import threading
import time

import pytest
import zenoh
from helpers import free_port, run_sdnloop, spawn, wait_matching
from overstay import FAULTHANDLER_ENV, communicate_or_dump

from sdnloop.log.contract import decode_envelope
from sdnloop.log.reader import read_run
from sdnloop.offline.simulate import simulate_log
from sdnloop.session import SessionOptions, open_session
from sdnloop.wire import decode_state, replay_control_key

# h = 10 ms of model time (a virtual log's log times are model seconds), so 100 steps last 1 s
FAST = {"A": 0.25, "B": 1.0, "h": 0.01, "d": 2, "x0": [2.0],
        "flows": [{"delay": "exp:rate=100"}, {"delay": "exp:rate=100"}]}


class Listener:
    """A peer session listening on loopback that keeps every sample under ``sdnloop/**``."""

    def __init__(self, port: int) -> None:
        self.endpoint = f"tcp/127.0.0.1:{port}"
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        self.session = zenoh.open(conf)
        self.got: list[tuple[str, bytes, float]] = []
        self.came = threading.Condition()  # notified at every sample
        self.sub = self.session.declare_subscriber("sdnloop/**", self._on)

    def _on(self, sample) -> None:
        with self.came:
            self.got.append((str(sample.key_expr), bytes(sample.payload.to_bytes()), time.monotonic()))
            self.came.notify_all()

    def wait_for(self, n: int, timeout: float) -> list:
        """What came, once ``n`` samples have (or ``timeout`` passed)."""
        with self.came:
            self.came.wait_for(lambda: len(self.got) >= n, timeout)
            return list(self.got)

    def nothing_beyond(self, n: int, window: float) -> list:
        """What came, once more than ``n`` samples have or ``window`` seconds passed: the window
        of a negative check, which a sample that must not come ends at once."""
        return self.wait_for(n + 1, window)

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    path = tmp_path_factory.mktemp("replay") / "fast.mcap"
    simulate_log(path, FAST, 100, 3)
    return path


@pytest.fixture
def listener():
    lst = Listener(free_port())
    yield lst
    lst.close()


def _endpoint(lst: Listener) -> str:
    return lst.endpoint


def _replay(log, lst, *extra, timeout=60, json_out=True):
    cmd = ["replay", str(log), "--connect", _endpoint(lst),
           *(["--json"] if json_out else []), *extra]
    return run_sdnloop(*cmd, capture_output=True, text=True, timeout=timeout)


def test_every_record_arrives_in_order_at_the_scaled_pace(log, listener):
    run = read_run(log)
    total = sum(len(tl) for tl in run.topics.values())
    out = _replay(log, listener, "--rate", "2")
    assert out.returncode == 0, out.stderr
    got = listener.wait_for(total, 10)
    assert len(got) == total
    decoded = [decode_envelope(payload) for _, payload, _ in got]
    assert sum(1 for topic, *_ in decoded if topic == "/plant/state") == len(run.records("/plant/state"))
    keys = {key for key, _, _ in got}
    assert "sdnloop/loop1/log/plant" in keys and "sdnloop/loop1/log/actuator" in keys
    # log order kept, and the 1 s of log time played in ~0.5 s
    times = [t_ns for _, _, t_ns, _ in decoded]
    assert times == sorted(times)
    span = (max(times) - min(times)) / 1e9
    played = got[-1][2] - got[0][2]
    assert span / 2 - 0.1 < played < span / 2 + 0.25, (span, played)


def test_topic_filter_and_wire_packets(log, listener):
    run = read_run(log)
    n_states = len(run.records("/plant/state"))
    out = _replay(log, listener, "--rate", "5", "--topics", "/plant/state", "--wire")
    assert out.returncode == 0, out.stderr
    got = listener.wait_for(2 * n_states, 10)
    wire = [decode_state(p) for k, p, _ in got if k == "sdnloop/loop1/state"]
    assert [s.k for s in wire] == list(range(n_states))
    assert all(k in ("sdnloop/loop1/state", "sdnloop/loop1/log/plant") for k, _, _ in got)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_loop_repeats_until_a_signal_ends_it_cleanly(log, listener, sig):
    run = read_run(log)
    n_states = len(run.records("/plant/state"))
    proc = spawn("replay", str(log), "--json", "--connect",
                 _endpoint(listener), "--rate", "10", "--topics", "/plant/state", "--loop",
                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                 env=FAULTHANDLER_ENV)
    try:
        got = listener.wait_for(3 * n_states, 20)
        assert len(got) >= 3 * n_states  # at least three passes
    finally:
        proc.send_signal(sig)
        try:
            out, err = communicate_or_dump(proc, 10, f"replay, after {sig.name},")
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    assert proc.returncode == 0 and "Traceback" not in err, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["signal"] == sig and summary["passes"] >= 2  # the pass in progress is not counted
    assert summary["published"]["sdnloop/loop1/log/plant"] >= len(got)


@pytest.mark.parametrize(("flags", "named"), [
    (("--rate", "0"), "--rate"), (("--topics", "/no/such"), "--topics"),
    (("--exclude", "/*", "/*/*", "/*/*/*"), "--exclude"), (("--start-offset", "-1"), "--start-offset"),
    (("--start-offset", "50"), "--start-offset"), (("--duration", "0"), "--duration"),
    (("--duration", "-2"), "--duration"),
    (("--start-offset", "0.505", "--duration", "1e-6"), "--start-offset"),  # a window with no record
])
def test_bad_options(log, listener, flags, named):
    out = _replay(log, listener, *flags)
    assert out.returncode == 2 and named in out.stderr, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1, out.stderr


# -- windows, filters and control --------------------------------------------------------------------

def _mcap_rows(path) -> list[tuple[int, str, int]]:
    """``(log_time_ns, topic, seq)`` of every message, read with the plain ``mcap`` library (and its
    ROS 2 decoder for the CDR records)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    cdr = DecoderFactory()

    def seq(schema, ch, m) -> int:
        return cdr.decoder_for("cdr", schema)(m.data).seq if ch.message_encoding == "cdr" \
            else json.loads(m.data)["seq"]

    with open(path, "rb") as f:
        return [(m.log_time, ch.topic, seq(schema, ch, m))
                for schema, ch, m in make_reader(f).iter_messages()]


def _received(got) -> list[tuple[int, str, int]]:
    """The log records among what a listener got, as ``(log_time_ns, topic, seq)``."""
    out = []
    for key, payload, _ in got:
        if "/log/" in key:
            topic, rec, t_ns, _ = decode_envelope(payload)
            out.append((t_ns, topic, rec.seq))
    return out


def _expected(log, start_s: float, end_s: float | None, exclude=()) -> list[tuple[int, str, int]]:
    rows = _mcap_rows(log)
    first = min(t for t, _, _ in rows)
    lo, hi = first + round(start_s * 1e9), None if end_s is None else first + round(end_s * 1e9)
    return sorted((r for r in rows if r[0] >= lo and (hi is None or r[0] < hi)
                   and not any(fnmatch.fnmatchcase(r[1], p) for p in exclude)), key=_play_order)


def _play_order(row: tuple[int, str, int]):
    """The replay's order: log time, the run's meta first among equals, then topic name, then seq."""
    t, topic, seq = row
    return t, topic != "/run/meta", topic, seq


def test_offset_duration_and_exclude_send_exactly_the_window(log, listener):
    want = _expected(log, 0.3, 0.7, exclude=("/flow/*", "/run/*"))
    assert 50 < len(want) < 300 and {t for _, t, _ in want} == {"/plant/state", "/controller/command",
                                                                "/actuator/arrival", "/actuator/apply"}
    out = _replay(log, listener, "--rate", "4", "--start-offset", "0.3", "--duration", "0.4",
                  "--exclude", "/flow/*", "/run/*")
    assert out.returncode == 0, out.stderr
    got = listener.wait_for(len(want), 10)
    got = listener.nothing_beyond(len(want), 0.3)  # nothing more comes
    assert sorted(_received(got), key=_play_order) == want
    summary = json.loads(out.stdout)
    # a virtual log's model seconds are its log seconds from its first record (t0 = 0, time scale 1)
    assert summary["sent"] == len(want) == summary["records"] and summary["window_model_s"] == [0.3, 0.7]
    assert len(got) == len(want)


def _in_window(log, lo_ns: int, hi_ns: int | None, topics=("*",)) -> list[tuple[int, str, int]]:
    rows = _mcap_rows(log)
    return sorted((r for r in rows if r[0] >= lo_ns and (hi_ns is None or r[0] < hi_ns)
                   and any(fnmatch.fnmatchcase(r[1], p) for p in topics)), key=_play_order)


def _model_ns(log, model_s: float) -> int:
    """The log time of model second ``model_s`` of the run: ``t0 + model_s * time_scale``."""
    meta = read_run(log).meta
    return round(meta.t0 * 1e9) + round(model_s * meta.time_scale * 1e9)


def test_a_demo_log_replays_from_a_model_second(demo_log, listener):
    """The issue's example: the demo's log lasts ~4 wall seconds and 400 model seconds; the offset
    is a model second (k = 30 at h = 1), as the steps and the scenario are."""
    log, _, _ = demo_log
    want = _in_window(log, _model_ns(log, 30), None, topics=("/plant/state", "/actuator/apply"))
    out = _replay(log, listener, "--start-offset", "30", "--rate", "4", "--topics", "/plant/state",
                  "/actuator/apply", json_out=False)
    assert out.returncode == 0, out.stderr
    assert "window: [model second 30 (k = 30), the end)" in out.stdout, out.stdout
    listener.wait_for(len(want), 10)
    got = sorted(_received(listener.nothing_beyond(len(want), 0.3)), key=_play_order)  # nothing more comes
    assert got == want
    states = read_run(log).topic("/plant/state")
    sent = {t for t, topic, _ in got if topic == "/plant/state"}
    ks = sorted(rec.k for rec, t in zip(states.records, states.log_time_ns, strict=True) if int(t) in sent)
    # a sample is logged after it is taken (at t0 + k h time_scale): every one from k = 30 is sent,
    # and none from long before it
    assert set(range(30, max(ks) + 1)) <= set(ks) and min(ks) >= 20 and max(ks) > 390, ks[:3]


def test_a_replay_from_the_first_record_says_so_before_its_negative_model_time(demo_log, listener):
    """Without --start-offset the start-up before t0 is played too; its model time is negative, and
    the window line says where it comes from rather than print a bare negative second."""
    log, _, _ = demo_log
    out = _replay(log, listener, "--rate", "40", "--topics", "/plant/state", json_out=False)
    assert out.returncode == 0, out.stderr
    assert re.search(r"window: \[the log's first record, model second -\d+(\.\d+)?, the end\)", out.stdout), \
        out.stdout


def test_a_demo_log_replays_a_window_of_periods(demo_log, listener):
    log, _, _ = demo_log
    want = _in_window(log, _model_ns(log, 100), _model_ns(log, 150))
    out = _replay(log, listener, "--start-offset", "100k", "--duration", "50k")
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["window_model_s"] == pytest.approx([100.0, 150.0]) and summary["sent"] == len(want)
    listener.wait_for(len(want), 10)
    assert sorted(_received(listener.nothing_beyond(len(want), 0.3)), key=_play_order) == want


def test_a_start_offset_past_a_demo_log_names_its_range_in_model_seconds(demo_log, listener):
    log, _, _ = demo_log
    out = _replay(log, listener, "--start-offset", "1000")
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert "--start-offset: expected model seconds in [0, 40" in out.stderr, out.stderr
    out = _replay(log, listener, "--start-offset", "30w")
    assert out.returncode == 2, out.stderr
    assert "--start-offset: expected wall seconds from the log's first record in [0, " in out.stderr, \
        out.stderr


def test_a_connect_where_nothing_listens_fails_naming_the_endpoint(log):
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nothing listens there
    out = run_sdnloop("replay", str(log), "--connect", endpoint,
                      "--json", capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, (out.stdout, out.stderr)
    assert len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr, out.stderr
    assert "--connect" in out.stderr and endpoint in out.stderr, out.stderr
    assert out.stdout == "", "nothing is reported sent"


def _control(lst: Listener, log, command: dict, timeout: float = 20.0) -> dict:
    """Ask the replay's control queryable, once it is there (it appears after its start delay: a
    querier's matching listener says when)."""
    key = replay_control_key(read_run(log).meta.loop)
    querier = lst.session.declare_querier(key)
    try:
        assert wait_matching(querier, timeout_s=timeout), f"no replay control queryable on {key}"
    finally:
        querier.undeclare()
    for reply in lst.session.get(key, payload=json.dumps(command).encode(), timeout=3.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    raise AssertionError(f"no replay answered {command} on {key}")


def _records_now(lst: Listener) -> list[tuple[int, str, int]]:
    return _received(lst.wait_for(0, 0))


def test_start_paused_then_step_seek_and_resume_over_the_control_query(log, listener):
    every = _expected(log, 0.0, None)
    proc = spawn("replay", str(log), "--json", "--connect",
                 _endpoint(listener), "--start-paused", "--start-delay", "0.2", "--rate", "5",
                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=FAULTHANDLER_ENV)
    try:
        status = _control(listener, log, {"op": "status"})
        assert status["state"] == "paused" and status["sent"] == 0, status
        assert _received(listener.nothing_beyond(0, 0.5)) == [], "paused from the start: nothing sent"
        for n in (1, 2):
            status = _control(listener, log, {"op": "step"})
            assert status["state"] == "paused" and status["sent"] == n, status
            assert len(listener.wait_for(n, 10)) >= n
        assert _received(listener.nothing_beyond(2, 0.3)) == every[:2], "a step sends exactly the next record"
        status = _control(listener, log, {"op": "seek", "t": 0.8})
        assert status["position_s"] == pytest.approx(0.8) and status["sent"] == 2, status
        _control(listener, log, {"op": "step"})
        first = every[0][0]
        after = [r for r in every if r[0] >= first + 800_000_000]
        assert len(listener.wait_for(3, 10)) >= 3
        assert _records_now(listener)[2] == after[0], "the step after the seek sends its next record"
        bad = _control(listener, log, {"op": "rate", "rate": -1})
        assert "rate" in bad["error"] and bad["rate"] == 5.0
        assert _control(listener, log, {"op": "rate", "rate": 10})["rate"] == 10.0
        assert _control(listener, log, {"op": "resume"})["state"] == "playing"
        out, err = communicate_or_dump(proc, 30, "replay, after resume,")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    got = sorted(_records_now(listener), key=_play_order)
    assert summary["sent"] == len(got) == 2 + len(after)
    assert got == every[:2] + after


def test_a_control_query_never_waits_for_a_busy_replay(listener):
    """The queryable's callback runs on a Zenoh thread: with the replay's thread not taking commands
    (busy: blocked in a put, say), every callback still returns at once; the first commands wait
    in the bounded queue and are answered once taken, the rest are refused at once, counted."""
    from sdnloop.live.replay_control import ControlInbox

    inbox = ControlInbox(size=3)
    took: list[float] = []  # each callback's duration

    def on_query(query) -> None:
        t = time.perf_counter()
        inbox.on_query(query)
        took.append(time.perf_counter() - t)

    key = "sdnloop/inbox-test/replay/control"
    with open_session(SessionOptions(connect=[listener.endpoint])) as replay_side:
        queryable = replay_side.declare_queryable(key, on_query)
        querier = listener.session.declare_querier(key, timeout=30.0)
        assert wait_matching(querier, timeout_s=20), "the queryable never matched"
        pending = [querier.get(payload=json.dumps({"op": "step"}).encode()) for _ in range(8)]
        # nothing takes from the inbox: the five beyond its three are answered all the same
        answered = [json.loads(r.ok.payload.to_bytes()) for h in pending[3:] for r in h]
        assert len(answered) == 5 and all("busy" in a["error"] for a in answered), answered
        assert inbox.refused == 5 and len(took) == 8
        assert max(took) < 0.5, took  # no callback waited for the replay (it used to, up to 2 s)
        assert all(h.try_recv() is None for h in pending[:3])  # queued, not answered yet
        while (command := inbox.take()) is not None:  # the replay's thread comes back
            assert command.command is not None and command.command.op == "step"
            inbox.answer(command, {"state": "paused", "sent": 1})
        for h in pending[:3]:
            assert [json.loads(r.ok.payload.to_bytes()) for r in h] == [{"state": "paused", "sent": 1}]
        querier.undeclare()
        queryable.undeclare()


def test_keys_on_a_terminal_step_and_quit_and_the_terminal_is_restored(log, listener):
    import os
    import termios

    master, slave = os.openpty()
    before = termios.tcgetattr(slave)
    screen = bytearray()
    paused_shown = threading.Event()

    def read_screen() -> None:
        while True:
            try:
                data = os.read(master, 4096)
            except OSError:
                return
            if not data:
                return
            screen.extend(data)
            if b"paused" in screen:
                paused_shown.set()

    proc = spawn("replay", str(log), "--json", "--connect",
                 _endpoint(listener), "--start-paused", "--start-delay", "0.2",
                 stdin=slave, stdout=subprocess.PIPE, stderr=slave, env=FAULTHANDLER_ENV)
    reader = threading.Thread(target=read_screen, daemon=True)
    reader.start()
    try:
        # the progress line (stderr is the terminal) says it is paused: the keys are being read
        assert paused_shown.wait(20), bytes(screen)
        os.write(master, b"s")
        assert len(listener.wait_for(1, 10)) >= 1
        os.write(master, b"s")
        assert len(listener.wait_for(2, 10)) >= 2
        assert len(listener.nothing_beyond(2, 0.3)) == 2  # still paused after the steps
        os.write(master, b"q")
        out, _ = communicate_or_dump(proc, 20, "replay, after q,")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        after = termios.tcgetattr(slave)
        os.close(slave)
        os.close(master)
    assert proc.returncode == 0
    summary = json.loads(out.decode().strip().splitlines()[-1])
    assert summary["quit"] is True and summary["sent"] == 2 and summary["passes"] == 0
    assert b" 2 sent" in screen
    assert after[3] == before[3], "the terminal's local modes (echo, canonical) are put back"
