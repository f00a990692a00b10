"""sdnloop.service.usage: a service's CPU split by thread over the run, from /proc/self/task.

Real threads of this process: a thread that names itself as the log worker burns CPU inside the
window the usage marks, and its share is what the thread itself measured (CPU time, not wall time:
load on the machine stretches the loop but does not change the CPU it takes).
"""

from __future__ import annotations

import sys
import threading
import time

import pytest

from sdnloop.realtime import LOG_THREAD, WRITER_THREAD, name_thread
from sdnloop.service.usage import Usage, thread_class, threads_cpu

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


@linux_only
def test_the_split_counts_the_window_between_the_marks_and_keeps_threads_that_ended():
    usage = Usage()
    inside = threading.Event()
    go_on = threading.Event()
    burnt = threading.Event()
    marked = threading.Event()
    used: list[float] = []

    def worker() -> None:
        name_thread(LOG_THREAD)
        _burn(0.05)  # before the window: not counted
        inside.set()
        go_on.wait(10)
        used.append(_burn(0.15))
        burnt.set()
        marked.wait(10)  # alive at the end mark

    t = threading.Thread(target=worker)
    t.start()
    assert inside.wait(10)
    usage.mark_run_start()
    go_on.set()
    assert burnt.wait(10)
    usage.mark_run_end()  # the thread still runs here ...
    marked.set()
    t.join()  # ... and has ended by the report: its share was taken at the end mark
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
