"""Which records of a run log: a window of its time, and topic patterns.

A window is ``[start, end)`` in log time (the wall clock a record was logged at, ns); the user gives
its ends as time values (``sdnloop convert --start/--end``, ``sdnloop replay --start-offset/--duration``,
replay's seek), one syntax, read here by :meth:`TimeValue.parse`:

    10, 10s   model seconds from the run's t0 (k = 0):  log = t0 + 10 time_scale
    10k       period index k:                            log = t0 + 10 h time_scale
    10w       wall seconds from the log's first record:  log = first + 10

(``t0``, ``time_scale`` and ``h`` from the log's ``/run/meta``; :class:`LogTimebase`). The model
forms are the default because steps, ``k`` and the scenario's ``h`` are what a user sees; ``w`` is
for a cut by the recorder's own clock. A position is >= 0 in its unit and a start lies in the log;
no start: the log's first record, so the services' start-up before ``t0`` (negative model seconds)
is kept. The window is half-open, so two windows that meet (``[0, 5)`` and ``[5, end)``) share no
record and together hold every one. ``end = None``: to the end of the log.

Topics are chosen by shell patterns (``/flow/*/shaped``): a topic is kept if it matches one of
``topics`` (all when none is given) and none of ``exclude``.
"""

from __future__ import annotations

import fnmatch
import math
import re
from bisect import bisect_left
from collections.abc import Sequence
from dataclasses import dataclass, field

from sdnloop.errors import InputError
from sdnloop.log.contract import RunMeta

#: What each suffix of a time value counts, as error messages name it.
UNITS = {"s": "model seconds", "k": "a period index k", "w": "wall seconds from the log's first record"}
#: The forms, for an error line.
FORMS = "model seconds (10 or 10s), a period index (10k) or wall seconds from the log's first record (10w)"
_TIME_VALUE = re.compile(r"\s*([+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)\s*([skwSKW]?)\s*")


@dataclass(frozen=True)
class LogWindow:
    """Log times ``start_ns <= t < end_ns`` (``end_ns`` None: no end)."""

    start_ns: int
    end_ns: int | None = None

    @classmethod
    def from_offsets(cls, first_ns: int, start_s: float = 0.0, end_s: float | None = None, *,
                     start_flag: str = "--start", end_flag: str = "--end") -> LogWindow:
        """The window ``[first + start_s, first + end_s)``, in wall seconds from the first record
        ``first_ns`` (the ``w`` form); :class:`InputError` naming the flag if bad."""
        if not (math.isfinite(start_s) and start_s >= 0):
            raise InputError(f"{start_flag}: expected wall seconds >= 0 from the first record, got {start_s}")
        if end_s is not None and not (math.isfinite(end_s) and end_s > start_s):
            raise InputError(f"{end_flag}: expected wall seconds > {start_s:g} ({start_flag}), got {end_s}")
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
class TimeValue:
    """A time as the user gave it: ``value`` in ``unit`` (``s`` model seconds, ``k`` a period index,
    ``w`` wall seconds from the log's first record). A position or a length, as it is used;
    ``text`` is what was typed, so an error line echoes it as given."""

    value: float
    unit: str = "s"
    text: str | None = field(default=None, compare=False)

    @classmethod
    def parse(cls, text: str | float, flag: str) -> TimeValue:
        """``10``, ``10s``, ``10k``, ``10w`` (a JSON number: model seconds); :class:`InputError`
        naming ``flag`` and the forms if it is none of them."""
        shown = str(text)[:40]
        if isinstance(text, int | float) and not isinstance(text, bool):
            value, unit = float(text), "s"
        else:
            m = _TIME_VALUE.fullmatch(text) if isinstance(text, str) else None
            if m is None:
                raise InputError(f"{flag}: expected {FORMS}, got {shown!r}")
            value, unit = float(m.group(1)), m.group(2).lower() or "s"
        if not math.isfinite(value):
            raise InputError(f"{flag}: expected {FORMS}, got {shown!r}")
        if unit == "k" and not value.is_integer():
            raise InputError(f"{flag}: expected a whole period index such as 10k, got {shown!r}")
        return cls(value, unit, shown.strip())

    def __str__(self) -> str:
        return self.text or f"{self.value:g}{'' if self.unit == 's' else self.unit}"


@dataclass(frozen=True)
class LogTimebase:
    """A log's clocks: log time (wall ns), its run's model seconds and period indices ``k``.

    Model time 0 (``k = 0``) is the run's ``t0``; a model second lasts ``time_scale`` wall seconds
    and a period ``h`` model seconds, so ``log_ns = t0_ns + model_s * time_scale * 1e9`` and
    ``model_s = k h``. A log begins before ``t0`` (the services' start-up: negative model seconds).
    """

    first_ns: int
    last_ns: int
    t0_ns: int
    time_scale: float = 1.0
    h: float | None = None

    @classmethod
    def of_log(cls, meta: RunMeta, first_ns: int, last_ns: int) -> LogTimebase:
        h = meta.scenario.get("h")
        return cls(first_ns, last_ns, round(meta.t0 * 1e9), meta.time_scale,
                   float(h) if isinstance(h, int | float) and h > 0 else None)

    @property
    def ns_per_model_s(self) -> float:
        return self.time_scale * 1e9

    def model_s(self, t_ns: float) -> float:
        """Model seconds of log time ``t_ns``."""
        return (t_ns - self.t0_ns) / self.ns_per_model_s

    def k_at(self, t_ns: float) -> int | None:
        """The period log time ``t_ns`` falls in (None without ``h``, or before ``t0``)."""
        if self.h is None or self.model_s(t_ns) < 0:  # before t0: the start-up, no period yet
            return None
        return int(self.in_unit(t_ns, "k"))

    def _unit_ns(self, v: TimeValue, flag: str) -> float:
        if v.unit == "w":
            return 1e9
        if v.unit == "k":
            if self.h is None:
                raise InputError(f"{flag}: {v} counts periods, but the log's /run/meta gives no h; "
                                 f"give model seconds ({v.value:g}) or wall seconds ({v.value:g}w)")
            return self.h * self.ns_per_model_s
        return self.ns_per_model_s

    def position_ns(self, v: TimeValue, flag: str) -> int:
        """The log time of position ``v``."""
        origin = self.first_ns if v.unit == "w" else self.t0_ns
        return origin + round(v.value * self._unit_ns(v, flag))

    def length_ns(self, v: TimeValue, flag: str) -> int:
        """The log time a length ``v`` spans."""
        return round(v.value * self._unit_ns(v, flag))

    def in_unit(self, t_ns: float, unit: str) -> float:
        """Log time ``t_ns`` as a number in ``unit`` (for ``k``: the period it falls in, negative
        before ``t0``)."""
        if unit == "k" and self.h is not None:  # k h itself is in period k (despite rounding)
            return float(math.floor(self.model_s(t_ns) / self.h + 1e-9))
        if unit == "w":
            return (t_ns - self.first_ns) / 1e9
        return self.model_s(t_ns)

    def describe(self, t_ns: int, unit: str = "s") -> str:
        """Log time ``t_ns`` in ``unit``, then in the model's other unit: ``model second 20.5
        (k = 20)``, ``k = 20 (model second 20.5)``, ``wall second 1.25 from the log's first record
        (model second 20.5, k = 20)``."""
        parts = self._parts(t_ns)
        head = parts.pop(unit if unit in parts else "s")
        parts.pop("w", None)  # wall seconds only when asked in them: the model's units say more
        return f"{head} ({', '.join(parts.values())})" if parts else head

    def _parts(self, t_ns: int) -> dict[str, str]:
        k = self.k_at(t_ns)
        parts = {"s": f"model second {_num(self.model_s(t_ns))}"}
        if k is not None:
            parts["k"] = f"k = {k}"
        parts["w"] = f"wall second {_num(self.in_unit(t_ns, 'w'))} from the log's first record"
        return parts

    def window(self, start: str | float | None = None, end: str | float | None = None, *,
               duration: str | float | None = None, start_flag: str = "--start",
               end_flag: str = "--end") -> LogWindow:
        """The window from ``start`` (None: the log's first record) to ``end``, or for ``duration``
        (None for both: to the log's end); :class:`InputError` naming the flag if it is bad, or if
        it begins outside the log (the valid range named in the unit it was given in)."""
        lo = self.first_ns
        if start is not None:
            v = TimeValue.parse(start, start_flag)
            lo = self.position_ns(v, start_flag)
            if v.value < 0 or lo > self.last_ns:  # the model clock starts at t0: no negative start
                # the bound rounded down, so that the bound itself, typed back, is accepted
                last = math.floor(self.in_unit(self.last_ns, v.unit) * 1000) / 1000
                if last < 0:  # a log that ended in the start-up: only wall seconds reach into it
                    raise InputError(f"{start_flag}: the log ends before t0 (at "
                                     f"{self.describe(self.last_ns)}); expected wall seconds from its "
                                     f"first record (such as 0.5w), got {v}")
                raise InputError(f"{start_flag}: expected {UNITS[v.unit]} in [0, {_num(last)}] (the log's "
                                 f"last record is at {self._also(self.last_ns, v.unit)}), got {v}")
        hi: int | None = None
        if duration is not None:
            d = TimeValue.parse(duration, end_flag)
            hi = lo + self.length_ns(d, end_flag)
            if not d.value > 0:
                raise InputError(f"{end_flag}: expected a length > 0 in {FORMS}, got {d}")
        elif end is not None:
            e = TimeValue.parse(end, end_flag)
            hi = self.position_ns(e, end_flag)
            if e.value < 0:
                raise InputError(f"{end_flag}: expected {UNITS[e.unit]} >= 0, got {e}")
            if hi <= lo:
                after = f"{start_flag} {start}" if start is not None else "the log's first record"
                raise InputError(f"{end_flag}: expected {UNITS[e.unit]} > {_num(self.in_unit(lo, e.unit))} "
                                 f"({after} is at {self._also(lo, e.unit)}), got {e}")
        return LogWindow(lo, hi)

    def _also(self, t_ns: int, unit: str) -> str:
        """Log time ``t_ns`` in the model's units other than ``unit`` (in wall seconds if it has none:
        before ``t0``, or without ``h``)."""
        parts = self._parts(t_ns)
        parts.pop(unit, None)
        if len(parts) > 1:
            parts.pop("w", None)
        return ", ".join(parts.values())


def _num(x: float) -> str:
    """A time for a message: up to 6 decimals, no trailing zeros (``10``, ``10.0001``, ``403.931853``)."""
    text = f"{x:.6f}".rstrip("0").rstrip(".")
    return "0" if text == "-0" else text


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
