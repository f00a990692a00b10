"""Stopping a service: the signal-safe stop flag, and waiting for a model instant while stoppable.

A service checks :class:`StopFlag` between steps and in every wait; SIGINT or SIGTERM sets it, and a
wait that sees it raises :class:`StopRequested`.
"""

from __future__ import annotations

import contextlib
import faulthandler
import os
import select
import signal

from sdnloop.clock import WallClock, precise_timer_slack
from sdnloop.errors import SdnloopError


class StopRequested(SdnloopError):
    """SIGINT or SIGTERM arrived while a service was waiting."""


class StopFlag:
    """Set by SIGINT/SIGTERM; the services check it between steps and in every wait. (It also
    makes SIGUSR1 print the stacks of a service that seems stuck.)

    Safe to set from a signal handler, which :class:`threading.Event` is not: Python runs a handler
    on the main thread between two bytecodes, and ``Event.set`` takes the lock that an interrupted
    ``Event.wait`` or ``is_set`` on that thread may hold, so the process waits for itself forever
    (python/cpython#126434 shows the same for multiprocessing.Event). Here the handler only stores a
    flag and writes a byte to a pipe; waiters ``select`` on the pipe, which stays readable once set.
    """

    def __init__(self, install: bool = True) -> None:
        self._set = False
        self._read_fd, self._write_fd = os.pipe()
        os.set_blocking(self._write_fd, False)
        self.signal: int | None = None
        if install:
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, self._handler)
            # `kill -USR1 <pid>`: every thread's Python stack to stderr, and the service goes on
            faulthandler.register(signal.SIGUSR1, all_threads=True)

    def _handler(self, signum, _frame) -> None:
        self.signal = signum
        self.set()

    def set(self) -> None:
        if not self._set:
            self._set = True
            with contextlib.suppress(BlockingIOError):  # the pipe is full: it is readable already
                os.write(self._write_fd, b"\0")

    def ignore_from_now_on(self) -> None:
        """The work is done: a SIGINT/SIGTERM arriving now has nothing left to stop. Ignore them, since
        interpreter shutdown would put back the default action (a late signal would then kill the
        finished process: exit -15 instead of 0)."""
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)

    def is_set(self) -> bool:
        return self._set

    def fileno(self) -> int:
        """A descriptor that is readable once the flag is set (for ``select`` alongside others)."""
        return self._read_fd

    def wait(self, timeout: float) -> bool:
        """Wait at most ``timeout`` seconds for the flag; True if it is set."""
        if not self._set:
            select.select([self._read_fd], [], [], max(timeout, 0.0))  # a signal retries it (PEP 475)
        return self._set


#: A wait on the flag shorter than this is not made: the clock's spin covers it.
_NOT_WORTH_A_WAIT_S = 1e-6


def wait_until(clock: WallClock, t_model: float, stop: StopFlag) -> float:
    """Wait for model time ``t_model``; raise :class:`StopRequested` if stopped meanwhile.

    One wake-up per wait: the sleep is a wait on the stop flag (so a signal ends it at once) until
    the clock's ``spin_s`` before ``t_model``, and :meth:`WallClock.sleep_until` spins the rest. A
    waiting thread's timer slack is 1 ns (:func:`sdnloop.clock.precise_timer_slack`; zero for a
    real-time thread anyway), so the wait on the flag wakes as precisely as a plain sleep. (Waiting
    on the flag to within 2 ms and then sleeping cost a second wake-up per step, 20-40 us of CPU
    each on this kind of VM.)
    """
    precise_timer_slack()
    while True:
        if stop.is_set():
            raise StopRequested("stop requested")
        remaining = (t_model - clock.now()) * clock.time_scale - clock.spin_s
        if remaining <= _NOT_WORTH_A_WAIT_S:
            return clock.sleep_until(t_model)
        stop.wait(min(remaining, 0.1))
