"""Which records of a run log: a window of its time, and topic patterns.

The window is ``[first + start, first + end)`` in log time.

``first`` is the log time of the log's first record; ``start`` and ``end`` are seconds of log time
from it (``sdnloop replay --start-offset/--duration``, ``sdnloop convert --start/--end``). The window
is half-open, so two windows that meet (``[0, 5)`` and ``[5, end)``) share no record and together
hold every one. ``end = None``: to the end of the log.

Topics are chosen by shell patterns (``/flow/*/shaped``): a topic is kept if it matches one of
``topics`` (all when none is given) and none of ``exclude``.
"""

from __future__ import annotations

import fnmatch
import math
from bisect import bisect_left
from collections.abc import Sequence
from dataclasses import dataclass

from sdnloop.errors import InputError


@dataclass(frozen=True)
class LogWindow:
    """Log times ``start_ns <= t < end_ns`` (``end_ns`` None: no end)."""

    start_ns: int
    end_ns: int | None = None

    @classmethod
    def from_offsets(cls, first_ns: int, start_s: float = 0.0, end_s: float | None = None, *,
                     start_flag: str = "--start", end_flag: str = "--end") -> LogWindow:
        """The window ``[first + start_s, first + end_s)``; :class:`InputError` naming the flag if bad."""
        if not (math.isfinite(start_s) and start_s >= 0):
            raise InputError(f"{start_flag}: expected seconds >= 0 from the first record, got {start_s}")
        if end_s is not None and not (math.isfinite(end_s) and end_s > start_s):
            raise InputError(f"{end_flag}: expected seconds > {start_s:g} ({start_flag}), got {end_s}")
        start = first_ns + round(start_s * 1e9)
        return cls(start, None if end_s is None else first_ns + round(end_s * 1e9))

    def contains(self, t_ns: int) -> bool:
        return t_ns >= self.start_ns and (self.end_ns is None or t_ns < self.end_ns)

    def slice(self, sorted_times_ns: Sequence[int]) -> tuple[int, int]:
        """``(lo, hi)``: the records of ``sorted_times_ns[lo:hi]`` are those in the window."""
        lo = bisect_left(sorted_times_ns, self.start_ns)
        hi = len(sorted_times_ns) if self.end_ns is None else bisect_left(sorted_times_ns, self.end_ns)
        return lo, max(lo, hi)


@dataclass(frozen=True)
class TopicFilter:
    """Keep a topic matching any of ``topics`` (None: every topic) and none of ``exclude``."""

    topics: tuple[str, ...] | None = None
    exclude: tuple[str, ...] = ()

    @classmethod
    def of(cls, topics: list[str] | None, exclude: list[str] | None) -> TopicFilter:
        return cls(tuple(topics) if topics else None, tuple(exclude or ()))

    def keeps(self, topic: str) -> bool:
        if self.topics is not None and not any(fnmatch.fnmatchcase(topic, p) for p in self.topics):
            return False
        return not any(fnmatch.fnmatchcase(topic, p) for p in self.exclude)
