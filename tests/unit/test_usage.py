"""sdnloop.service.usage: a service's CPU split by thread over the run, from /proc/self/task.

Real threads of this process: a thread that names itself as the log worker burns CPU inside the
window the usage marks, and its share is what the thread itself measured (CPU time, not wall time:
load on the machine stretches the loop but does not change the CPU it takes).
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable

import pytest

from sdnloop.clock import SPIN_METER, SpinMeter, SpinTotals
from sdnloop.realtime import LOG_THREAD, WRITER_THREAD, name_thread
from sdnloop.service.usage import Usage, spin_by_class, thread_class, threads_cpu

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc/self/task is Linux's")


@pytest.mark.parametrize(("name", "is_main", "cls"), [
    ("python", True, "main"),
    ("python", False, "callbacks"),  # zenoh-python's callback threads keep the process's name
    (LOG_THREAD, False, "log"),
    (WRITER_THREAD, False, "writer"),
    ("rx-0", False, "zenoh_rx"),
    ("tx-1", False, "zenoh_tx"),
    ("net-0", False, "zenoh_other"),
    ("acc-0", False, "zenoh_other"),
    ("Watchdog Confir", False, "zenoh_other"),
    ("something", False, "other"),
])
def test_every_thread_of_a_service_has_one_class(name, is_main, cls):
    assert thread_class(name, is_main, "python") == cls


def _burn(cpu_s: float) -> float:
    """Spin until this thread has used ``cpu_s`` of CPU; the CPU it used."""
    start = time.thread_time()
    while time.thread_time() - start < cpu_s:
        sum(range(1000))
    return time.thread_time() - start


def _window_with_a_log_thread(usage: Usage, before: Callable[[], object], inside: Callable[[], object],
                              main_inside: Callable[[], object] = lambda: None) -> None:
    """A thread named as the log worker runs ``before``, then, once the usage's window is open,
    ``inside`` (while the main thread runs ``main_inside``); it is alive at the end mark and has
    ended by the return."""
    ready, go_on, done, marked = (threading.Event() for _ in range(4))

    def worker() -> None:
        name_thread(LOG_THREAD)
        before()
        ready.set()
        go_on.wait(10)
        inside()
        done.set()
        marked.wait(10)  # alive at the end mark

    t = threading.Thread(target=worker)
    t.start()
    assert ready.wait(10)
    usage.mark_run_start()
    main_inside()
    go_on.set()
    assert done.wait(10)
    usage.mark_run_end()  # the thread still runs here ...
    marked.set()
    t.join()  # ... and has ended by the report: its share was taken at the end mark


@linux_only
def test_the_split_counts_the_window_between_the_marks_and_keeps_threads_that_ended():
    usage = Usage()
    used: list[float] = []
    _window_with_a_log_thread(usage, lambda: _burn(0.05), lambda: used.append(_burn(0.15)))
    split = usage.by_thread()
    assert split["run_cpu_by_thread_s"]["log"] == pytest.approx(used[0], abs=0.02)
    assert split["run_wakeups_by_thread"]["log"] >= 0
    assert split["run_s"] > 0
    assert "main" in split["run_cpu_by_thread_s"]
    report = usage.report()
    assert report["run_cpu_by_thread_s"] == split["run_cpu_by_thread_s"]  # in the service's summary


def test_no_split_before_the_run_has_started():
    assert Usage().by_thread() == {}
    assert "run_cpu_by_thread_s" not in Usage().report()


@linux_only
def test_this_process_threads_are_read_with_the_main_thread_among_them():
    now = threads_cpu()
    assert now["main"][0] > 0 and now["main"][1] >= 0


@linux_only
def test_the_spin_in_the_window_is_reported_by_the_class_of_the_thread_that_spun():
    meter = SpinMeter()
    usage = Usage(meter)
    meter.add(1.0, 2.0)  # before the window: not counted

    def main_spins() -> None:
        meter.add(0.25, 0.5)
        meter.add(0.125, 0.25)

    _window_with_a_log_thread(usage, lambda: None, lambda: meter.add(0.5, 1.0), main_spins)
    meter.add(4.0, 8.0)  # after the window: not counted
    split = usage.by_thread()
    assert split["run_spin_cpu_s"] == 0.875
    assert split["run_spin_wall_s"] == 1.75
    assert split["run_spin_waits"] == 3
    assert split["run_spin_cpu_by_thread_s"] == {"log": 0.5, "main": 0.375}
    assert usage.report()["run_spin_cpu_s"] == 0.875  # in the service's summary


def test_a_spin_by_a_thread_of_no_known_class_is_other():
    start = {1: SpinTotals(1.0, 1.0, 1)}
    end = {1: SpinTotals(1.5, 2.0, 3), 2: SpinTotals(0.25, 0.5, 1)}
    assert spin_by_class(start, end, {1: "main"}) == {"main": SpinTotals(0.5, 1.0, 2),
                                                       "other": SpinTotals(0.25, 0.5, 1)}


def test_a_usage_reads_the_process_meter_unless_given_its_own():
    assert Usage().meter is SPIN_METER
