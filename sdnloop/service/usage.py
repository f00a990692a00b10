"""What a service used: its CPU and memory since it began, and where its CPU went while the loop ran.

The loop's CPU per copy is a benchmark target (``bench/bench_realtime.py``), and a process total does
not say which part of a service costs it. So the summary also splits the CPU spent between
``started`` and the end by thread: the thread that runs the service's clock (``main``), the threads
that run its Zenoh subscriber callbacks (``callbacks``), Zenoh's own receive and transmit threads
(``zenoh_rx``, ``zenoh_tx``; the rest of its runtime is ``zenoh_other``), the log worker (``log``)
and the recorder's file writer (``writer``), told apart by the names they give themselves
(:func:`sdnloop.realtime.name_thread`), with how often each woke up (voluntary context switches:
on a VM every wake-up has a price of its own). The figures come from ``/proc/self/task`` (Linux;
elsewhere the split is absent): ``schedstat``'s nanoseconds on the CPU, and ``status``'s context
switches.

The split also says how much of each thread's CPU was the pre-deadline spin
(:class:`sdnloop.clock.SpinMeter`: the spinning thread's own CPU time around the spin phase of each
wait): ``run_spin_cpu_s`` and ``run_spin_cpu_by_thread_s`` are part of ``run_cpu_by_thread_s``,
and the rest is the service's work. The spin's length depends on the race between a sleep's
wake-up and its target, the work does not, so the two are reported apart.
"""

from __future__ import annotations

import os
import resource
import threading
import time
from dataclasses import dataclass, field

from sdnloop.clock import SPIN_METER, SpinMeter, SpinTotals
from sdnloop.realtime import LOG_THREAD, WRITER_THREAD

#: Names Zenoh gives its runtime threads (``rx-0``, ``tx-0``, ``net-0``, ``acc-0``, ``app-0``...).
_ZENOH_PREFIXES = {"rx-": "zenoh_rx", "tx-": "zenoh_tx"}
_NAMED = {LOG_THREAD: "log", WRITER_THREAD: "writer"}
#: Name prefixes of the rest of Zenoh's runtime (``net-0``, ``acc-0``, ``app-0``, its watchdog).
_ZENOH_OTHER = ("net-", "acc-", "app-", "Watchdog")


def thread_class(name: str, is_main: bool, process_name: str) -> str:
    """The class of a thread of a service, from its OS name (see the module's docstring)."""
    if is_main:
        return "main"
    if name in _NAMED:
        return _NAMED[name]
    for prefix, cls in _ZENOH_PREFIXES.items():
        if name.startswith(prefix):
            return cls
    if name.startswith(_ZENOH_OTHER):
        return "zenoh_other"
    if name == process_name:  # a Python thread that kept the process's name: Zenoh's callback threads
        return "callbacks"
    return "other"


def _read_threads() -> list[tuple[int, str, float, int]]:
    """``(OS thread id, class, CPU seconds, voluntary context switches)`` of each live thread of
    this process; empty where ``/proc/self/task`` cannot be read."""
    out: list[tuple[int, str, float, int]] = []
    pid = os.getpid()
    try:
        with open("/proc/self/comm", encoding="utf-8", errors="replace") as fh:
            process_name = fh.read().strip()
        tids = os.listdir("/proc/self/task")
    except OSError:
        return out
    for tid in tids:
        base = f"/proc/self/task/{tid}"
        try:
            with open(f"{base}/comm", encoding="utf-8", errors="replace") as fh:
                name = fh.read().strip()
            with open(f"{base}/schedstat", encoding="ascii") as fh:
                cpu_s = int(fh.read().split()[0]) / 1e9
            with open(f"{base}/status", encoding="ascii", errors="replace") as fh:
                wakes = next((int(line.split()[1]) for line in fh if line.startswith("voluntary_ctxt")), 0)
        except (OSError, ValueError, IndexError):
            continue  # a thread that ended meanwhile
        out.append((int(tid), thread_class(name, int(tid) == pid, process_name), cpu_s, wakes))
    return out


def _by_class(threads: list[tuple[int, str, float, int]]) -> dict[str, tuple[float, int]]:
    out: dict[str, tuple[float, int]] = {}
    for _, cls, cpu_s, wakes in threads:
        cpu0, wakes0 = out.get(cls, (0.0, 0))
        out[cls] = (cpu0 + cpu_s, wakes0 + wakes)
    return out


def threads_cpu() -> dict[str, tuple[float, int]]:
    """``{class: (CPU seconds, voluntary context switches)}`` summed over this process's live
    threads; empty where ``/proc/self/task`` cannot be read."""
    return _by_class(_read_threads())


@dataclass(frozen=True)
class _Mark:
    """One end of the run window: the time, each thread class's CPU and wake-ups, the class of each
    live thread, and the spin meter's totals per thread."""

    t: float
    classes: dict[str, tuple[float, int]]
    class_of: dict[int, str]
    spin: dict[int, SpinTotals] = field(default_factory=dict)

    @classmethod
    def now(cls, meter: SpinMeter) -> _Mark:
        spin = meter.by_thread()  # read first: a spin that ends between the two readings is in the CPU too
        threads = _read_threads()
        return cls(time.monotonic(), _by_class(threads), {tid: c for tid, c, _, _ in threads}, spin)


def spin_by_class(start: dict[int, SpinTotals], end: dict[int, SpinTotals],
                  class_of: dict[int, str]) -> dict[str, SpinTotals]:
    """The spin between two snapshots of a meter, summed by the class of the thread that spun
    (``other`` for a thread whose class is not known)."""
    out: dict[str, SpinTotals] = {}
    for tid, totals in end.items():
        cls = class_of.get(tid, "other")
        out[cls] = out.get(cls, SpinTotals()) + (totals - start.get(tid, SpinTotals()))
    return out


class Usage:
    """CPU and memory of this process since construction (getrusage and /proc)."""

    def __init__(self, meter: SpinMeter | None = None) -> None:
        self.t_wall = time.monotonic()
        self.cpu0 = self._cpu()
        self.meter = SPIN_METER if meter is None else meter
        self._run_start: _Mark | None = None
        self._run_end: _Mark | None = None
        self._lock = threading.Lock()

    @staticmethod
    def _cpu() -> float:
        ru = resource.getrusage(resource.RUSAGE_SELF)
        return ru.ru_utime + ru.ru_stime

    def mark_run_start(self) -> None:
        """The loop runs from now on: the per-thread split counts from here."""
        with self._lock:
            self._run_start = _Mark.now(self.meter)
            self._run_end = None

    def mark_run_end(self) -> None:
        """The loop's part is over: called before the subscribers are undeclared, since a callback
        thread that has ended is no longer in ``/proc`` (and its CPU with it)."""
        with self._lock:
            if self._run_start is not None and self._run_end is None:
                self._run_end = _Mark.now(self.meter)

    def by_thread(self) -> dict[str, object]:
        """CPU seconds and wake-ups per thread class between :meth:`mark_run_start` and
        :meth:`mark_run_end` (or now), and how much of that CPU was the pre-deadline spin (in total,
        by thread class, its wall seconds and the number of waits); empty before the start or
        where /proc cannot be read."""
        with self._lock:
            start, end = self._run_start, self._run_end
        if start is None:
            return {}
        if end is None:
            end = _Mark.now(self.meter)
        if not end.classes:
            return {}
        before = start.classes
        cpu = {c: round(s - before.get(c, (0.0, 0))[0], 4) for c, (s, _) in sorted(end.classes.items())}
        wakes = {c: w - before.get(c, (0.0, 0))[1] for c, (_, w) in sorted(end.classes.items())}
        spin = spin_by_class(start.spin, end.spin, {**start.class_of, **end.class_of})
        total = sum(spin.values(), SpinTotals())
        return {"run_s": round(end.t - start.t, 3), "run_cpu_by_thread_s": cpu,
                "run_wakeups_by_thread": wakes, "run_spin_cpu_s": round(total.cpu_s, 4),
                "run_spin_wall_s": round(total.wall_s, 4), "run_spin_waits": total.waits,
                "run_spin_cpu_by_thread_s": {c: round(t.cpu_s, 4) for c, t in sorted(spin.items())
                                             if t.waits}}

    def report(self) -> dict[str, object]:
        cpu = self._cpu() - self.cpu0
        elapsed = max(time.monotonic() - self.t_wall, 1e-9)
        rss_kib = 0.0
        try:
            with open(f"/proc/{os.getpid()}/status", encoding="ascii") as fh:
                for line in fh:
                    if line.startswith("VmRSS:"):
                        rss_kib = float(line.split()[1])
        except OSError:
            pass
        maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return {"cpu_s": round(cpu, 4), "cpu_share": round(cpu / elapsed, 4),
                "rss_mib": round(rss_kib / 1024.0, 2), "max_rss_mib": round(maxrss / 1024.0, 2),
                **self.by_thread()}
