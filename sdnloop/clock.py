"""Model time for the loop: ``t_model = (t_wall - t0_wall) / time_scale``.

The paper's sampling instants ``kh`` and application times ``kh + dh`` (Section III-A) are model
seconds. A live run maps them to the wall clock with ``time_scale`` (wall seconds per model second),
so the example with ``h = 1`` s can run at 10 ms a step; the simulator uses a virtual clock instead.
Both expose one interface, ``now()`` and ``sleep_until(t)``, so the same sans-IO cores run under
either (the SimPy idiom of a swappable environment).

``WallClock.sleep_until`` sleeps until ``spin_s`` wall seconds before the target, then spins for the
rest, releasing the GIL while it spins (micro-naps under the normal scheduler, ``sched_yield`` under
``SCHED_FIFO``), so a copy arriving just before its deadline is not held up. Why the spin is built
this way, and the measurements behind its default length: ``docs/timing.md``.

The spin's CPU is accounted apart (:class:`SpinMeter`, the thread's own CPU time around the spin
phase of each wait), because how long a wait spins depends on the race between the sleep's
wake-up and the target: a service's CPU per copy is its work plus that spin, and the two move for
different reasons (:mod:`sdnloop.service.usage` reports both).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

_PR_SET_TIMERSLACK = 29
_slack_set = threading.local()


def precise_timer_slack() -> None:
    """Ask Linux for 1 ns timer slack on the calling thread (once per thread; a no-op elsewhere)."""
    if getattr(_slack_set, "done", False):
        return
    _slack_set.done = True
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_TIMERSLACK, 1, 0, 0, 0)


class Clock(Protocol):
    """What the cores and services need from time: the model time now, and waiting for a time."""

    def now(self) -> float: ...

    def sleep_until(self, t_model: float) -> float: ...


SPIN_S = 100e-6  # default busy-wait before a deadline, wall seconds (run.spin)


@dataclass(frozen=True)
class SpinTotals:
    """What the spin phases of :meth:`WallClock.sleep_until` took: CPU and wall seconds, and how
    many waits there were (a wait that woke at or after its target spins for no time, and counts)."""

    cpu_s: float = 0.0
    wall_s: float = 0.0
    waits: int = 0

    def __add__(self, other: SpinTotals) -> SpinTotals:
        return SpinTotals(self.cpu_s + other.cpu_s, self.wall_s + other.wall_s, self.waits + other.waits)

    def __sub__(self, other: SpinTotals) -> SpinTotals:
        return SpinTotals(self.cpu_s - other.cpu_s, self.wall_s - other.wall_s, self.waits - other.waits)


class _ThreadSpin:
    """One thread's running totals (written by that thread alone, so its adds take no lock)."""

    __slots__ = ("cpu_s", "native_id", "waits", "wall_s")

    def __init__(self, native_id: int) -> None:
        self.native_id = native_id
        self.cpu_s = 0.0
        self.wall_s = 0.0
        self.waits = 0


class SpinMeter:
    """The CPU and wall time of the spin phases of the waits, per thread (its OS id) and in total.

    Each thread adds to its own totals; :meth:`by_thread` and :meth:`total` read them all. A
    thread's totals outlive the thread, so a snapshot at the end of a run still counts a thread
    that has ended. One meter serves a process (:data:`SPIN_METER`); a test makes its own.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._threads: list[_ThreadSpin] = []
        self._local = threading.local()

    def add(self, cpu_s: float, wall_s: float) -> None:
        """Account one wait's spin phase to the calling thread."""
        mine: _ThreadSpin | None = getattr(self._local, "totals", None)
        if mine is None:
            mine = self._local.totals = _ThreadSpin(threading.get_native_id())
            with self._lock:
                self._threads.append(mine)
        mine.cpu_s += cpu_s
        mine.wall_s += wall_s
        mine.waits += 1

    def by_thread(self) -> dict[int, SpinTotals]:
        """``{OS thread id: totals}`` of every thread that has waited."""
        with self._lock:
            threads = list(self._threads)
        out: dict[int, SpinTotals] = {}
        for t in threads:
            out[t.native_id] = out.get(t.native_id, SpinTotals()) + SpinTotals(t.cpu_s, t.wall_s, t.waits)
        return out

    def total(self) -> SpinTotals:
        return sum(self.by_thread().values(), SpinTotals())


#: The meter of this process's wall clocks (unless a clock is given its own).
SPIN_METER = SpinMeter()


def sent_by(k: int, h: float, now: float, t0: float = 0.0) -> bool:
    """Whether command ``u_k`` can have been sent by model time ``now``: ``t0 + kh <= now + h``.

    The controller sends ``u_k`` at ``t0 + kh``; one period of slack allows for the clocks of two
    hosts and the sample's trip. A copy stamped with a later ``k`` is not sent yet (a forgery, or a
    clock far off), so its ``k`` is not believed: the actuator rejects it (``future``) and the
    shaper counts its delay from its arrival instead of from ``kh``.
    """
    return t0 + k * h <= now + h


class WallClock:
    """Model time anchored at the wall instant ``t0_wall`` (Unix seconds), scaled by ``time_scale``.

    Internally it reads ``time.perf_counter`` (monotonic, high resolution) and keeps the offset to
    Unix time measured once at construction, so several processes given the same ``t0_wall`` agree on
    model time to within their system clocks' agreement (same host: the same clock). The spin phase
    of every wait is accounted to ``meter`` (default: the process's :data:`SPIN_METER`).
    """

    def __init__(self, t0_wall: float, time_scale: float = 1.0, spin_s: float = SPIN_S,
                 yield_s: float = 80e-6, spin_yields: bool = False, meter: SpinMeter | None = None) -> None:
        if not time_scale > 0:
            raise ValueError(f"time_scale: expected a number > 0, got {time_scale!r}")
        if spin_s < 0 or yield_s < 0:
            raise ValueError(f"spin_s, yield_s: expected numbers >= 0, got {spin_s!r}, {yield_s!r}")
        self.t0_wall = float(t0_wall)
        self.time_scale = float(time_scale)
        self.spin_s = float(spin_s)
        self.yield_s = float(yield_s)
        self.spin_yields = bool(spin_yields)
        self.meter = SPIN_METER if meter is None else meter
        # perf_counter value that corresponds to t0_wall: one reading of both clocks, back to back.
        self._perf_at_t0 = time.perf_counter() - (time.time() - self.t0_wall)

    def now(self) -> float:
        """Model seconds since t0 (negative before the run starts)."""
        return (time.perf_counter() - self._perf_at_t0) / self.time_scale

    def wall_of(self, t_model: float) -> float:
        """The Unix wall time of model instant ``t_model``."""
        return self.t0_wall + t_model * self.time_scale

    def wall_ns(self) -> int:
        """Unix wall clock now, integer nanoseconds (MCAP log times)."""
        return time.time_ns()

    def sleep_until(self, t_model: float, abort: Callable[[], bool] | None = None) -> float:
        """Block until model time ``t_model``; return the model time at wake-up (>= t_model).

        ``abort``, if given, is asked during the spin; once it returns True the wait ends early
        (the caller has something due sooner), and the time returned may be before ``t_model``.
        """
        precise_timer_slack()
        target = self._perf_at_t0 + t_model * self.time_scale
        remaining = target - time.perf_counter()
        if remaining > self.spin_s:
            time.sleep(remaining - self.spin_s)
        wall0 = time.perf_counter()
        if wall0 >= target:  # woke at or after the target: no spin (and no CPU clock to read)
            self.meter.add(0.0, 0.0)
            return (wall0 - self._perf_at_t0) / self.time_scale
        # the spin phase, accounted apart: its length is the race between the sleep's wake-up and
        # the target (or the abort), not the work of the caller
        cpu0 = time.thread_time()
        while True:
            remaining = target - time.perf_counter()
            if remaining <= 0 or (abort is not None and abort()):
                break
            if self.spin_yields:
                os.sched_yield()  # without the GIL: a waiting callback runs, then we are back at once
            elif remaining > self.yield_s:
                time.sleep(10e-6)  # a micro-nap: lets other threads have the GIL
        wall1 = time.perf_counter()
        self.meter.add(time.thread_time() - cpu0, wall1 - wall0)
        return (wall1 - self._perf_at_t0) / self.time_scale


class VirtualClock:
    """A clock that only moves when told to: ``sleep_until`` jumps straight to the target."""

    def __init__(self, t: float = 0.0) -> None:
        self._t = float(t)

    def now(self) -> float:
        return self._t

    def advance(self, dt: float) -> float:
        if dt < 0:
            raise ValueError(f"dt: expected a number >= 0, got {dt!r}")
        self._t += dt
        return self._t

    def sleep_until(self, t_model: float) -> float:
        """Jump to ``t_model`` (never backwards: time does not run back)."""
        self._t = max(self._t, float(t_model))
        return self._t
