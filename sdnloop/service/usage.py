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
"""

from __future__ import annotations

import os
import resource
import threading
import time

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


def threads_cpu() -> dict[str, tuple[float, int]]:
    """``{class: (CPU seconds, voluntary context switches)}`` summed over this process's live
    threads; empty where ``/proc/self/task`` cannot be read."""
    out: dict[str, tuple[float, int]] = {}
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
        cls = thread_class(name, int(tid) == pid, process_name)
        cpu0, wakes0 = out.get(cls, (0.0, 0))
        out[cls] = (cpu0 + cpu_s, wakes0 + wakes)
    return out


class Usage:
    """CPU and memory of this process since construction (getrusage and /proc)."""

    def __init__(self) -> None:
        self.t_wall = time.monotonic()
        self.cpu0 = self._cpu()
        self._run_start: tuple[float, dict[str, tuple[float, int]]] | None = None
        self._run_end: tuple[float, dict[str, tuple[float, int]]] | None = None
        self._lock = threading.Lock()

    @staticmethod
    def _cpu() -> float:
        ru = resource.getrusage(resource.RUSAGE_SELF)
        return ru.ru_utime + ru.ru_stime

    def mark_run_start(self) -> None:
        """The loop runs from now on: the per-thread split counts from here."""
        with self._lock:
            self._run_start = (time.monotonic(), threads_cpu())
            self._run_end = None

    def mark_run_end(self) -> None:
        """The loop's part is over: called before the subscribers are undeclared, since a callback
        thread that has ended is no longer in ``/proc`` (and its CPU with it)."""
        with self._lock:
            if self._run_start is not None and self._run_end is None:
                self._run_end = (time.monotonic(), threads_cpu())

    def by_thread(self) -> dict[str, object]:
        """CPU seconds and wake-ups per thread class between :meth:`mark_run_start` and
        :meth:`mark_run_end` (or now); empty before the start or where /proc cannot be read."""
        with self._lock:
            start, end = self._run_start, self._run_end
        if start is None:
            return {}
        t_start, before = start
        t_end, after = end if end is not None else (time.monotonic(), threads_cpu())
        if not after:
            return {}
        cpu = {c: round(s - before.get(c, (0.0, 0))[0], 4) for c, (s, _) in sorted(after.items())}
        wakes = {c: w - before.get(c, (0.0, 0))[1] for c, (_, w) in sorted(after.items())}
        return {"run_s": round(t_end - t_start, 3), "run_cpu_by_thread_s": cpu,
                "run_wakeups_by_thread": wakes}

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
