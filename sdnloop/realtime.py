"""Real-time scheduling of the loop's services: their deadlines must not wait behind other work.

The paper's loop keeps two clocks (Section III-A): the sensor samples at ``kh`` and the actuator
decides at ``kh + dh``; every copy in between must cross two Zenoh hops before its deadline. On a
machine that also runs other work, the default scheduler (CFS) shares the CPU fairly, so a
service's wake-up or its Zenoh receive thread can wait milliseconds behind a busy process. Under
``SCHED_FIFO`` a runnable thread of the loop preempts every normal thread at once.

:func:`enter_realtime` puts the calling thread under ``SCHED_FIFO`` at ``priority`` and locks the
process's pages as they are touched (``mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT)``: no page
fault on the control path waits for a swapped-out page, and nothing is faulted in up front). A
service calls it on its main thread *before* it opens its Zenoh session: Linux threads inherit the
policy of the thread that creates them, so Zenoh's runtime threads, which run the subscriber
callbacks, are real-time too. Threads off the control path (log encoding) call
:func:`background_priority` when they start: below every thread of the loop.

The trade-off (a real-time thread that spins starves others; the kernel's throttling; the GIL shared
with the log thread) and why the defaults are safe: ``docs/timing.md``.

Where it is not permitted (not root, no ``CAP_SYS_NICE``, ``RLIMIT_RTPRIO`` too low, not Linux)
:func:`enter_realtime` changes nothing and says why; the service says so once and runs as before.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import resource
import sys
import threading
from dataclasses import dataclass

#: Default real-time priority of the loop's services (1..99; 0 turns real-time scheduling off).
#: At most 49: below the kernel's threaded interrupt handlers (50 where it threads them).
DEFAULT_PRIORITY = 20
MAX_PRIORITY = 49
#: Real-time priority of a real-time service's threads off the control path (see background_priority).
BACKGROUND_PRIORITY = 1
_MCL_CURRENT, _MCL_FUTURE, _MCL_ONFAULT = 1, 2, 4
_RT_RUNTIME = "/proc/sys/kernel/sched_rt_runtime_us"
#: The names the services give their threads off the control path (:func:`name_thread`): the log
#: worker and the recorder's file writer, so ``top -H``, ``ps -L`` and the usage split tell them apart.
LOG_THREAD = "sdnloop-log"
WRITER_THREAD = "sdnloop-writer"
_PR_SET_NAME = 15


@dataclass(frozen=True)
class RealTimeStatus:
    """What :func:`enter_realtime` achieved: the policy now in force and why, if not real-time."""

    policy: str  # "fifo" or "other"
    priority: int  # 0 under "other"
    memory_locked: bool
    why_not: str = ""  # empty when real-time scheduling took effect (or was not asked for)
    rt_throttle: str = ""  # the kernel's real-time throttling, as read from /proc

    @property
    def realtime(self) -> bool:
        return self.policy == "fifo"

    def as_dict(self) -> dict[str, object]:
        out: dict[str, object] = {"policy": self.policy, "priority": self.priority,
                                  "memory_locked": self.memory_locked}
        if self.why_not:
            out["why_not"] = self.why_not
        if self.rt_throttle:
            out["rt_throttle"] = self.rt_throttle
        return out

    def notice(self, service: str) -> str | None:
        """The one line a service prints about it, or None when there is nothing to say."""
        if self.why_not:
            return (f"sdnloop {service}: real-time scheduling not in effect ({self.why_not}); running at "
                    "normal priority (--rt-priority 0 turns the attempt off)")
        if self.realtime and self.rt_throttle == "off":
            return (f"sdnloop {service}: SCHED_FIFO with the kernel's real-time throttling off "
                    f"({_RT_RUNTIME} = -1): a runaway service could starve the machine")
        return None


def rt_throttle() -> str:
    """The kernel's real-time throttling: ``"95%"`` of each period, ``"off"``, or ``""`` if unknown."""
    try:
        with open(_RT_RUNTIME, encoding="ascii") as fh:
            runtime = int(fh.read().strip())
        with open("/proc/sys/kernel/sched_rt_period_us", encoding="ascii") as fh:
            period = int(fh.read().strip())
    except (OSError, ValueError):
        return ""
    return "off" if runtime < 0 else f"{100.0 * runtime / period:.0f}%"


def enter_realtime(priority: int) -> RealTimeStatus:
    """Put the calling thread (and the threads it creates from now on) under ``SCHED_FIFO``.

    ``priority`` 0 asks for nothing. Never raises: the status says what happened.
    """
    if priority == 0:
        return RealTimeStatus("other", 0, False)
    if not BACKGROUND_PRIORITY < priority <= MAX_PRIORITY:
        raise ValueError(f"priority: expected 0 (off) or {BACKGROUND_PRIORITY + 1}..{MAX_PRIORITY}, "
                         f"got {priority!r}")
    if not sys.platform.startswith("linux") or not hasattr(os, "sched_setscheduler"):
        return RealTimeStatus("other", 0, False, f"SCHED_FIFO is a Linux feature; this is {sys.platform}")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))  # 0: the calling thread
    except PermissionError:
        limit = resource.getrlimit(resource.RLIMIT_RTPRIO)[0]
        return RealTimeStatus("other", 0, False, f"not permitted: needs root or CAP_SYS_NICE, or "
                              f"RLIMIT_RTPRIO >= {priority} (it is {limit})")
    except OSError as exc:
        return RealTimeStatus("other", 0, False, f"sched_setscheduler: {exc.strerror}")
    return RealTimeStatus("fifo", priority, _lock_memory(), rt_throttle=rt_throttle())


def _lock_memory() -> bool:
    """Lock the process's pages as they are faulted in; only where no lock limit can make a later
    allocation fail (root, or an unlimited RLIMIT_MEMLOCK)."""
    unlimited = resource.getrlimit(resource.RLIMIT_MEMLOCK)[0] == resource.RLIM_INFINITY
    if not (unlimited or os.geteuid() == 0):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.mlockall(_MCL_CURRENT | _MCL_FUTURE | _MCL_ONFAULT) == 0
    except (OSError, AttributeError):
        return False


def background_priority(nice: int) -> str:
    """Give the calling thread, which does work off the control path (log encoding), the lowest
    priority that cannot hold up the control path; returns the policy it ends up with.

    In a real-time process that is ``SCHED_FIFO`` priority 1, not ``SCHED_OTHER``: every thread of a
    Python process takes turns on one lock (the GIL), and a normal thread that holds it can be
    preempted by any other busy process for milliseconds, while the real-time thread that waits for
    the lock waits with it (a priority inversion: with three busy loops competing, applies 8-22 ms
    late in 2 of 2 demo runs with the log thread at ``SCHED_OTHER``, none in 2 of 2 at FIFO 1). At
    priority 1 the holder keeps its core until it hands the lock over (``sys.setswitchinterval``),
    and every thread of the loop (priority >= 2) still preempts it. Elsewhere: ``SCHED_OTHER`` at
    ``nice``, so the work takes only the CPU the loop leaves. A no-op where not permitted.
    """
    with contextlib.suppress(OSError, AttributeError):
        if os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(BACKGROUND_PRIORITY))
            return "fifo"
    with contextlib.suppress(OSError, AttributeError):
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
    return "other"


def name_thread(name: str) -> None:
    """Give the calling thread ``name`` in the OS (Linux keeps 15 bytes); a no-op elsewhere."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None).prctl(_PR_SET_NAME, name.encode("ascii", "replace")[:15], 0, 0, 0)


def foreground_priority() -> None:
    """Every thread of this process back to nice 0, where permitted (lowering a nice value needs
    root or CAP_SYS_NICE): the recorder runs at nice 10 while the loop runs, but once the loop has
    stopped, its draining and closing is what everyone waits for, and a nice-10 process on a busy
    machine gets about a tenth of a normal one's CPU."""
    with contextlib.suppress(OSError):
        for tid in os.listdir("/proc/self/task"):
            with contextlib.suppress(OSError, ValueError):
                os.setpriority(os.PRIO_PROCESS, int(tid), 0)


def thread_policies(pid: int | str = "self") -> dict[str, tuple[str, int]]:
    """``{thread name: (policy, rt priority)}`` of every thread of a process, from ``/proc`` (for
    tests and benchmarks; names repeat, the last one wins). Empty where ``/proc`` is unreadable."""
    names = {0: "other", 1: "fifo", 2: "rr", 3: "batch", 5: "idle", 6: "deadline"}
    out: dict[str, tuple[str, int]] = {}
    base = f"/proc/{pid}/task"
    with contextlib.suppress(OSError):
        for tid in os.listdir(base):
            try:
                with open(f"{base}/{tid}/stat", encoding="utf-8", errors="replace") as fh:
                    stat = fh.read()
            except OSError:
                continue
            name = stat[stat.index("(") + 1: stat.rindex(")")]
            fields = stat[stat.rindex(")") + 2:].split()
            # fields[0] is field 3 (state): rt_priority is field 40, policy field 41
            out[f"{name}:{tid}"] = (names.get(int(fields[38]), "?"), int(fields[37]))
    return out
