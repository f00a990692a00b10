"""What a service used: its CPU and memory since it began, for its summary.
"""

from __future__ import annotations

import os
import resource
import time


class Usage:
    """CPU and memory of this process since construction (getrusage and /proc)."""

    def __init__(self) -> None:
        self.t_wall = time.monotonic()
        self.cpu0 = self._cpu()

    @staticmethod
    def _cpu() -> float:
        ru = resource.getrusage(resource.RUSAGE_SELF)
        return ru.ru_utime + ru.ru_stime

    def report(self) -> dict[str, float]:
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
                "rss_mib": round(rss_kib / 1024.0, 2), "max_rss_mib": round(maxrss / 1024.0, 2)}
