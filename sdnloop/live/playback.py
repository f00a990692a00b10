"""Playback of a log's records at a pace, with pause, step, seek and rate: the rule of ``sdnloop replay``.

The playhead is a log position ``p`` (log time, as the records were logged). While playing it
moves with the clock ``c`` at ``rate`` log seconds per clock second (rate 1: the pace they were
logged at), from the last instant it was set (the anchor ``(c_a, p_a)``: start, resume, seek, a
rate change, a pass wrap):

    p(c) = p_a + rate * (c - c_a)                  (paused: p(c) = p_a)

and record ``i``, logged at ``t_i``, is due once ``t_i <= p(c)``. Positions in and out (status,
seek) are model seconds of the run, ``(p - t0) / time_scale`` (:class:`LogTimebase`: k = 0 at 0;
negative before ``t0``, the services' start-up). Only records in the window
``[start, end)`` (:class:`sdnloop.log.selection.LogWindow`) play; a pass ends when ``p`` reaches the
window's end (with no ``end``: the last record's time), then the next pass starts at ``start``
(``passes`` of them, ``None``: forever). ``step`` sends the next record and leaves the playback
paused at its time; ``seek`` moves the playhead (and the next record to send) to a position.

Sans-IO: fed clock values and commands, it says which records are due and when it next needs to
wake; :mod:`sdnloop.live.replay` does the sending, the keys and the Zenoh control.
"""

from __future__ import annotations

import math
from bisect import bisect_left
from collections.abc import Sequence
from dataclasses import asdict, dataclass

from sdnloop.errors import InputError
from sdnloop.log.selection import LogTimebase, LogWindow

#: A pass lasts at least this many clock seconds, so a looped window of one instant does not spin.
MIN_PASS_S = 1e-3


@dataclass(frozen=True)
class PlaybackStatus:
    """Where the playback is: ``state`` (``playing``, ``paused``, ``done``), positions in model
    seconds of the run (from its ``t0``), the rate, records sent and passes completed."""

    state: str
    position_s: float
    start_s: float
    end_s: float
    rate: float
    sent: int
    passes_done: int
    passes: int | None

    def to_dict(self) -> dict:
        return asdict(self)


class Playback:
    """The playhead over ``times_ns`` (log times, sorted), for the records in ``window``. Positions
    are model seconds of ``timebase`` (default: a run whose model clock is its log clock from the
    first of ``times_ns``, as in a virtual log with ``t0 = 0`` and ``time_scale = 1``)."""

    def __init__(self, times_ns: Sequence[int], window: LogWindow, *, rate: float = 1.0,
                 passes: int | None = 1, paused: bool = False, now: float = 0.0,
                 timebase: LogTimebase | None = None) -> None:
        if not times_ns:
            raise InputError("log: no record to play")
        if passes is not None and passes < 1:
            raise InputError(f"passes: expected a whole number >= 1, got {passes}")
        self.timebase = timebase or LogTimebase(int(times_ns[0]), int(times_ns[-1]), int(times_ns[0]))
        first = self.timebase.t0_ns
        self._unit = self.timebase.ns_per_model_s  # log ns per model second
        self._t = [int(t) - first for t in times_ns]  # ns from t0: exact in a float
        self._lo, self._hi = window.slice(times_ns)
        if self._lo == self._hi:
            raise InputError("window: no record of the log lies in it")
        self._start = float(window.start_ns - first)
        self._end = float(self._t[self._hi - 1] if window.end_ns is None else window.end_ns - first)
        self.rate = _check_rate(rate)
        self.passes = passes
        self.passes_done = 0
        self.sent = 0
        self.paused = paused
        self.finished = False
        self._cursor = self._lo  # the next record to send
        self._pos = self._start  # p_a, ns
        self._anchor = now  # c_a, clock seconds
        self._pass_began = now

    # -- what the playhead says ------------------------------------------------------------------
    def position_ns(self, now: float) -> float:
        """``p(now)``, ns from ``t0``, held at the window's end."""
        if self.paused or self.finished:
            return self._pos
        return min(self._pos + self.rate * (now - self._anchor) * 1e9, max(self._end, self._pos))

    def due(self, now: float) -> list[int]:
        """The indices (into ``times_ns``) of the records due by ``now``, in order; wraps passes."""
        out: list[int] = []
        if self.paused or self.finished:
            return out
        while True:
            pos = self._pos + self.rate * (now - self._anchor) * 1e9
            while self._cursor < self._hi and self._t[self._cursor] <= pos:
                out.append(self._cursor)
                self._cursor += 1
            if self._cursor < self._hi or pos < self._end:
                break
            # the pass is over at the clock instant the playhead reached the end
            ended = self._anchor + (self._end - self._pos) / self.rate / 1e9
            if not self._end_pass():
                break
            self._anchor = max(ended, self._pass_began + MIN_PASS_S)
            self._pass_began = self._anchor
            if self._anchor > now:
                break
        self.sent += len(out)
        return out

    def next_wake(self, now: float) -> float | None:
        """The clock instant the next record (or the pass's end) is due; None while paused or done."""
        if self.paused or self.finished:
            return None
        target = self._t[self._cursor] if self._cursor < self._hi else self._end
        return self._anchor + max(0.0, target - self._pos) / self.rate / 1e9

    def status(self, now: float) -> PlaybackStatus:
        state = "done" if self.finished else "paused" if self.paused else "playing"
        return PlaybackStatus(state, self.position_ns(now) / self._unit, self._start / self._unit,
                              self._end / self._unit, self.rate, self.sent, self.passes_done, self.passes)

    # -- commands ----------------------------------------------------------------------------------
    def pause(self, now: float) -> None:
        if not self.paused:
            self._rebase(now)
            self.paused = True

    def resume(self, now: float) -> None:
        if self.paused:
            self.paused = False
            self._anchor = now

    def toggle(self, now: float) -> None:
        if self.paused:
            self.resume(now)
        else:
            self.pause(now)

    def step(self, now: float) -> list[int]:
        """Pause, and send the next record: ``[index]`` (``[]`` once the last pass is over)."""
        if self.finished:
            return []
        self.pause(now)
        if self._cursor == self._hi:
            if not self._end_pass():
                return []
            self._pass_began = now
        i = self._cursor
        self._cursor += 1
        self._pos = max(self._pos, float(self._t[i]))
        self.sent += 1
        return [i]

    def seek(self, now: float, position_s: float) -> None:
        """Move the playhead to ``position_s`` (model seconds, held in the window)."""
        if not math.isfinite(position_s):
            raise InputError(f"seek: expected a position in model seconds, got {position_s}")
        target = min(max(position_s * self._unit, self._start), self._end)
        self._cursor = bisect_left(self._t, target, self._lo, self._hi)
        self._pos = target
        self._anchor = now

    def seek_by(self, now: float, seconds: float) -> None:
        """Move the playhead ``seconds`` model seconds on (negative: back)."""
        self.seek(now, self.position_ns(now) / self._unit + seconds)

    def set_rate(self, now: float, rate: float) -> None:
        rate = _check_rate(rate)
        self._rebase(now)
        self.rate = rate

    # -- inside ------------------------------------------------------------------------------------
    def _rebase(self, now: float) -> None:
        self._pos = self.position_ns(now)
        self._anchor = now

    def _end_pass(self) -> bool:
        """Count the pass; True if another starts (the playhead back at the window's start)."""
        self.passes_done += 1
        if self.passes is not None and self.passes_done >= self.passes:
            self.finished = True
            self._pos = self._end
            return False
        self._cursor = self._lo
        self._pos = self._start
        return True


def _check_rate(rate: float) -> float:
    if not (isinstance(rate, int | float) and math.isfinite(rate) and rate > 0):
        raise InputError(f"rate: expected a number > 0, got {rate!r}")
    return float(rate)
