"""A progress line on stderr for ``sweep`` and ``simulate``: points and runs done, the rate, the ETA.

Redrawn in place on a terminal, else printed every 10 %; silent when asked (``--quiet``, ``--json``):
a script reading the JSON on stdout gets nothing else on either stream from it.
"""

from __future__ import annotations

import sys
import time


class Progress:
    def __init__(self, label: str, points: int, runs: int, quiet: bool) -> None:
        self.label, self.points, self.runs, self.quiet = label, points, runs, quiet
        self.t0 = time.monotonic()
        self.tty = sys.stderr.isatty()
        self.last_decile = -1

    def update(self, points_done: int, runs_done: int) -> None:
        if self.quiet:
            return
        frac = runs_done / self.runs if self.runs else points_done / max(self.points, 1)
        elapsed = time.monotonic() - self.t0
        bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
        rate = runs_done / elapsed if elapsed > 0 else 0.0
        eta = f"{elapsed * (1 - frac) / frac:.0f} s left" if 0 < frac < 1 else ""
        msg = (f"{self.label} [{bar}] {points_done}/{self.points} points, {runs_done}/{self.runs} runs, "
               f"{rate:.0f} runs/s, {elapsed:.1f} s {eta}").rstrip()
        done = points_done >= self.points
        if self.tty:
            sys.stderr.write("\r\x1b[K" + msg + ("\n" if done else ""))
        elif int(10 * frac) > self.last_decile or done:
            self.last_decile = int(10 * frac)
            sys.stderr.write(msg + "\n")
        sys.stderr.flush()
