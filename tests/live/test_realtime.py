"""sdnloop.realtime: the loop's services under SCHED_FIFO where the OS permits it, and say so once where not.

Real processes: a plant service whose threads are read from /proc while it waits for its run, and a
service denied the capability (``setpriv`` drops CAP_SYS_NICE) that must run all the same.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
from helpers import ONE_AT_A_TIME, PAPER_TOML, ROOT, SERVICE_ENV, free_port, scalar_plant_toml, wait_for

from sdnloop.log.reader import read_run
from sdnloop.realtime import (
    BACKGROUND_PRIORITY,
    DEFAULT_PRIORITY,
    LOG_THREAD,
    RealTimeStatus,
    enter_realtime,
    thread_policies,
)

pytestmark = ONE_AT_A_TIME  # threads' policies and CPU shares read while the loop runs

CAN_RT = os.geteuid() == 0
needs_root = pytest.mark.skipif(not CAN_RT, reason="SCHED_FIFO needs root or CAP_SYS_NICE")


def test_priority_zero_asks_for_nothing():
    assert enter_realtime(0) == RealTimeStatus("other", 0, False)
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


@pytest.mark.parametrize("bad", [1, 50, 99, -1])
def test_priorities_outside_the_range_are_refused(bad):
    with pytest.raises(ValueError, match="priority"):
        enter_realtime(bad)


def test_a_status_that_is_not_real_time_says_why_in_one_line():
    st = RealTimeStatus("other", 0, False, "not permitted: needs root or CAP_SYS_NICE")
    line = st.notice("actuator")
    assert line is not None and "\n" not in line
    assert "actuator" in line and "not permitted" in line and "--rt-priority 0" in line
    assert RealTimeStatus("fifo", 20, True, rt_throttle="95%").notice("plant") is None
    assert "throttling off" in RealTimeStatus("fifo", 20, True, rt_throttle="off").notice("plant")


def _wait_for_threads(pid: int, timeout_s: float = 30.0) -> dict[str, tuple[str, int]]:
    """The threads of ``pid`` once its Zenoh runtime and its log thread are up (the same set of
    threads, at least four, for half a second)."""
    threads: dict[str, tuple[str, int]] = {}
    since = time.monotonic()

    def settled() -> bool:
        nonlocal threads, since
        now = thread_policies(pid)
        if set(now) != set(threads):
            threads, since = now, time.monotonic()
            return False
        return len(threads) >= 4 and time.monotonic() - since >= 0.5

    wait_for(settled, timeout_s)  # the thread table in /proc sends no event: a poll
    return threads


def _plant(*extra: str, prefix: list[str] | None = None) -> subprocess.Popen:
    """A plant waiting for its recorder (it never comes): it sits in its start-up with its threads up
    (alone: it waits for no one's ready token before it fixes t0)."""
    cmd = [*(prefix or []), sys.executable, "-m", "sdnloop", "plant", "--json",
           "--scenario", str(PAPER_TOML), "--start-delay", "20", "--wait-ready", "0", "--no-auth",
           "--listen", f"tcp/127.0.0.1:{free_port()}", *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT, env=SERVICE_ENV)


def _stop(proc: subprocess.Popen) -> tuple[str, str]:
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    return out.decode(), err.decode()


@needs_root
def test_a_loop_service_and_its_zenoh_threads_run_fifo_and_its_log_thread_below():
    proc = _plant()
    try:
        threads = _wait_for_threads(proc.pid)
    finally:
        out, err = _stop(proc)
    main = [v for k, v in threads.items() if k.endswith(f":{proc.pid}")]
    assert main == [("fifo", DEFAULT_PRIORITY)], threads
    zenoh_threads = {k: v for k, v in threads.items()
                     if k.split(":")[0].split("-")[0] in ("net", "acc", "app", "rx", "tx")}
    assert zenoh_threads and all(v == ("fifo", DEFAULT_PRIORITY) for v in zenoh_threads.values()), threads
    # one thread (the log worker) sits below every thread of the loop, still real-time (GIL inversion)
    assert sorted(v for v in threads.values() if v != ("fifo", DEFAULT_PRIORITY)) == \
        [("fifo", BACKGROUND_PRIORITY)], threads
    # and it says what it is (top -H, ps -L, and the summary's CPU by thread)
    assert [k.split(":")[0] for k, v in threads.items() if v == ("fifo", BACKGROUND_PRIORITY)] == [LOG_THREAD]
    assert "real-time" not in err  # nothing to say when it worked
    assert json.loads(out.strip().splitlines()[-1])["realtime"]["policy"] == "fifo"


def test_rt_priority_zero_runs_every_thread_normally():
    proc = _plant("--rt-priority", "0")
    try:
        threads = _wait_for_threads(proc.pid)
    finally:
        out, err = _stop(proc)
    assert threads and all(policy == "other" for policy, _ in threads.values()), threads
    assert "real-time" not in err
    assert json.loads(out.strip().splitlines()[-1])["realtime"] == {"policy": "other", "priority": 0,
                                                                   "memory_locked": False}


@pytest.mark.skipif(shutil.which("setpriv") is None or not CAN_RT,
                    reason="needs root and setpriv (util-linux) to drop CAP_SYS_NICE")
def test_a_service_denied_real_time_says_so_once_and_runs_normally():
    proc = _plant(prefix=["setpriv", "--bounding-set=-sys_nice", "--inh-caps=-sys_nice"])
    try:
        threads = _wait_for_threads(proc.pid)
    finally:
        out, err = _stop(proc)
    assert threads and all(policy == "other" for policy, _ in threads.values()), threads
    lines = [ln for ln in err.splitlines() if "real-time" in ln]
    assert len(lines) == 1 and "not permitted" in lines[0] and "Traceback" not in err, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["realtime"]["policy"] == "other" and "not permitted" in summary["realtime"]["why_not"]


def test_foreground_priority_puts_every_thread_back_to_nice_zero():
    """The recorder's threads run at nice 10 during the loop and at 0 once it drains (as root)."""
    code = ("import os, threading, time\n"
            "from sdnloop.realtime import background_priority, foreground_priority\n"
            "def nices():\n"
            "    tids = os.listdir('/proc/self/task')\n"
            "    return sorted({os.getpriority(os.PRIO_PROCESS, int(x)) for x in tids})\n"
            "background_priority(10)\n"
            "t = threading.Thread(target=time.sleep, args=(1,)); t.start()  # a thread to see, not a wait\n"
            "before = nices()\n"
            "foreground_priority()\n"
            "print(before, nices())\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=30)
    before, after = out.stdout.strip().split("] [")
    assert before == "[10"
    assert after == ("0]" if CAN_RT else "10]"), out.stdout


def test_the_demo_passes_its_rt_priority_to_the_loop_services(tmp_path):
    r = subprocess.run([sys.executable, "-m", "sdnloop", "demo", "--json", "--no-plot", "--steps", "20",
                        "--rt-priority", "0", "--out", str(tmp_path / "d.mcap")],
                       capture_output=True, cwd=ROOT, env=SERVICE_ENV, timeout=120)
    assert r.returncode == 0, r.stderr.decode()
    services = json.loads(r.stdout)["services"]
    assert {n: s["realtime"]["policy"] for n, s in services.items() if n != "record"} == \
        dict.fromkeys(("controller", "pathsim", "actuator", "plant"), "other")
    bad = subprocess.run([sys.executable, "-m", "sdnloop", "demo", "--rt-priority", "1"],
                         capture_output=True, cwd=ROOT, env=SERVICE_ENV, timeout=60)
    err = bad.stderr.decode().strip()
    assert bad.returncode == 2 and len(err.splitlines()) == 1 and "rt_priority" in err, err


ZERO_DELAY_LOOP = scalar_plant_toml(1) + """\
[[flows]]
delay = "const:value=0"
[[flows]]
delay = "const:value=0"
[[flows]]
delay = "const:value=0"
[[flows]]
delay = "const:value=0"
[run]
steps = 200
time_scale = 0.01
seed = 3
"""


def test_the_services_report_where_their_cpu_went_and_the_shaper_sleeps_through_copies_it_forwards(tmp_path):
    scenario = tmp_path / "zero.toml"
    scenario.write_text(ZERO_DELAY_LOOP)
    r = subprocess.run([sys.executable, "-m", "sdnloop", "demo", "--json", "--no-plot", "--scenario",
                        str(scenario), "--out", str(tmp_path / "run.mcap")],
                       capture_output=True, cwd=ROOT, env=SERVICE_ENV, timeout=180)
    assert r.returncode == 0, r.stderr.decode()[-2000:]
    services = json.loads(r.stdout)["services"]
    for name in ("plant", "controller", "pathsim", "actuator"):
        split = services[name]["run_cpu_by_thread_s"]
        # the clock thread, the Zenoh callbacks, Zenoh's receiving thread and the log worker
        assert {"main", "callbacks", "zenoh_rx", "log"} <= set(split), (name, split)
        assert split["callbacks"] > 0 and split["zenoh_rx"] > 0, (name, split)
        assert sum(split.values()) <= services[name]["cpu_s"] + 0.05, (name, split)  # a part of the whole
    assert {"main", "writer"} <= set(services["record"]["run_cpu_by_thread_s"])
    # the actuator's clock thread waits for each deadline (200 and the run's end), spinning before it:
    # that spin is a part of the thread's CPU, reported apart
    actuator = services["actuator"]
    assert actuator["run_spin_waits"] >= 200, actuator
    assert set(actuator["run_spin_cpu_by_thread_s"]) <= {"main"}, actuator
    assert 0 <= actuator["run_spin_cpu_s"] <= actuator["run_cpu_by_thread_s"]["main"] + 0.01, actuator
    # Every copy of a zero-delay flow is forwarded by the callback that takes it in, so nothing wakes
    # the shaper's scheduler but its own 50 ms wait: a handful of wake-ups per second of the run, not
    # one per copy (up to 800 copies in 2 s: four per command; a sample a busy host kept from the
    # controller past its deadline has none, so the count is the log's, not 800).
    pathsim = services["pathsim"]
    shaped = sum(len(tl.records) for tl in read_run(tmp_path / "run.mcap").flows().values())
    assert 400 < shaped <= 800, shaped  # enough copies for the wake-ups below to say something
    assert pathsim["admitted"] == pathsim["due_on_arrival_error_count"] == shaped, pathsim
    assert pathsim["release_error_count"] == 0, pathsim  # the scheduler released none
    assert pathsim["run_wakeups_by_thread"]["main"] <= 2 * pathsim["run_s"] / 0.05 + 20, pathsim
