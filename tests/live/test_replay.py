"""``sdnloop replay``: a real Zenoh subscriber on loopback receives the log's records, paced by --rate."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time

import pytest
import zenoh
from helpers import free_port, wait_for
from overstay import FAULTHANDLER_ENV, communicate_or_dump

from sdnloop.log.contract import decode_envelope
from sdnloop.log.reader import read_run
from sdnloop.offline.simulate import simulate_log
from sdnloop.wire import decode_state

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
        self.lock = threading.Lock()
        self.sub = self.session.declare_subscriber("sdnloop/**", self._on)

    def _on(self, sample) -> None:
        with self.lock:
            self.got.append((str(sample.key_expr), bytes(sample.payload.to_bytes()), time.monotonic()))

    def _count(self) -> int:
        with self.lock:
            return len(self.got)

    def wait_for(self, n: int, timeout: float) -> list:
        wait_for(lambda: self._count() >= n, timeout, interval=0.02)
        with self.lock:
            return list(self.got)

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


def _replay(log, lst, *extra, timeout=60):
    cmd = [sys.executable, "-m", "sdnloop", "replay", str(log), "--connect", _endpoint(lst), "--json",
           *extra]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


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
    proc = subprocess.Popen([sys.executable, "-m", "sdnloop", "replay", str(log), "--json", "--connect",
                             _endpoint(listener), "--rate", "10", "--topics", "/plant/state", "--loop"],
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


def test_bad_options(log, listener):
    assert _replay(log, listener, "--rate", "0").returncode == 2
    none = _replay(log, listener, "--topics", "/no/such")
    assert none.returncode == 2 and "--topics" in none.stderr
