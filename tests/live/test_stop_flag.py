"""StopFlag under real signals: a SIGINT/SIGTERM must end every wait, whatever the main thread is
doing when it arrives.

The race this guards against: Python runs a signal handler on the main thread between two bytecodes,
so a handler that takes a lock the interrupted code holds (``threading.Event.set`` inside an
``Event.wait``) waits for itself forever. The child below spends nearly all its time inside
``StopFlag.wait`` and ``is_set``, and each signal lands at a random point of that.
"""

from __future__ import annotations

import random
import signal
import subprocess
import sys
import threading
import time

import pytest

from sdnloop.service.stop import StopFlag

CHILD = """
import sys
from sdnloop.service.stop import StopFlag
stop = StopFlag()
print("ready", flush=True)
n = 0
while not stop.is_set():
    stop.wait(0.0)
    n += 1
print("stopped", stop.signal, n, flush=True)
"""

TRIALS = 12  # children at once; with threading.Event as the flag, most of them hang


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_at_a_random_instant_of_a_busy_wait_loop_always_stops_it(sig):
    rng = random.Random(20261213)
    procs = [subprocess.Popen([sys.executable, "-c", CHILD], stdout=subprocess.PIPE, text=True)
             for _ in range(TRIALS)]
    try:
        for proc in procs:
            assert proc.stdout.readline().strip() == "ready"
        for proc in procs:
            time.sleep(rng.uniform(0.0, 0.01))  # not a wait: a random instant of its loop
            proc.send_signal(sig)
        hung, end = [], time.monotonic() + 10.0
        for i, proc in enumerate(procs):
            try:
                out, _ = proc.communicate(timeout=max(0.1, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                hung.append(i)
                continue
            word, signum, loops = out.split()
            assert (word, int(signum), proc.returncode) == ("stopped", int(sig), 0)
            assert int(loops) > 0
        assert not hung, f"children {hung} of {TRIALS} ignored {sig.name} for 10 s (hung in the handler)"
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()


def test_wait_returns_at_the_timeout_when_not_set_and_at_once_when_set():
    stop = StopFlag(install=False)
    t = time.monotonic()
    assert stop.wait(0.05) is False and not stop.is_set()
    assert time.monotonic() - t >= 0.05
    stop.set()
    stop.set()  # setting twice is harmless
    t = time.monotonic()
    assert stop.wait(10.0) is True and stop.is_set()
    assert time.monotonic() - t < 1.0


def test_set_from_another_thread_wakes_every_waiter():
    stop = StopFlag(install=False)
    woke: list[bool] = []
    waiting = threading.Barrier(5)  # the four waiters and this thread

    def waiter() -> None:
        waiting.wait(10)
        woke.append(stop.wait(30.0))

    waiters = [threading.Thread(target=waiter) for _ in range(4)]
    for w in waiters:
        w.start()
    # each is at its wait(); its last step into select cannot be seen from here, and need not be:
    # the flag's pipe stays readable once set, so a waiter wakes whether it got there first or not
    waiting.wait(10)
    stop.set()
    for w in waiters:
        w.join(5.0)
    assert woke == [True] * 4
