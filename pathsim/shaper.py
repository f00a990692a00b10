"""The per-flow shaper: copy i of u_k sent at t leaves the flow at t + d_k^i, d_k^i ~ F_i (Section II).

Theory of operation:
1. ``admit(k, t_in)`` takes copy ``k``'s delay ``delays(k)``, a function of ``(seed, flow, k)`` alone
   (:class:`pathsim.draws.KeyedDelays`): i.i.d. across ``k`` and flows, and no other traffic moves it.
2. A lost copy (draw = inf) is reported and dropped; it is never held, so it is never released.
3. A kept copy is filed in a heap keyed by (t_out, counter); the counter orders ties by admission (SimPy).
4. ``pop_due(now)`` returns every copy with t_out - lead <= now, earliest first; ``next_release()`` peeks.
   ``lead`` (0 by default) is the next hop's own latency: released that much early, a copy reaches
   the actuator at t_out, the instant its draw says, not t_out plus the hop.
5. No queue of its own and no I/O or clock: copies overtake freely; the caller supplies t_in and now.
6. ``repeat(k)`` says whether copy ``k`` was admitted before (or is older than the last ``window``
   admitted): a network carries a packet once, so a replay is not shaped, recorded or forwarded twice.
7. Duplication: ``delays.duplicate(k)`` (when the draws have one) is the delay of a second copy of
   ``k`` (``inf``: none); it is held and released like a copy, marked ``duplicate``.
8. A rate limit: each copy (then its delivered duplicate) is serialised on the link before its
   delay, ``dep = max(t_in, dep_prev) + transmit`` and ``t_out = dep + d``; ``delay`` reports
   ``t_out - t_in``, the link included, so a replay of the recorded delays needs no link.
"""

from __future__ import annotations

import heapq
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class ShapeDecision:
    """What the shaper did with copy ``flow`` of command ``k``: held for ``delay``, or lost (None)."""

    k: int
    flow: int
    t_in: float
    delay: float | None
    t_out: float | None
    duplicate: bool = False  # the second copy of (k, flow) that duplication made

    def __post_init__(self) -> None:
        if (self.delay is None) != (self.t_out is None):
            raise ValueError("delay and t_out are both set or both None (a lost copy)")
        if self.delay is not None and not (math.isfinite(self.delay) and self.delay >= 0):
            raise ValueError(f"delay: expected a finite number >= 0, got {self.delay}")

    @property
    def lost(self) -> bool:
        return self.delay is None


def shaped_extra(d: ShapeDecision) -> dict[str, bool]:
    """The ``/flow/<i>/shaped`` fields a copy has only when it is a duplicate (docs/log-format.md),
    so a log without duplication reads exactly as before."""
    return {"duplicate": True} if d.duplicate else {}


class Shaper:
    """Delays every copy admitted on one flow by its own draw ``delays(k)`` (``inf``: lost)."""

    def __init__(self, flow: int, delays: Callable[[int], float], lead: float = 0.0,
                 window: int = 1000, transmit: float = 0.0) -> None:
        if flow < 1:
            raise ValueError(f"flow: expected a flow number >= 1, got {flow}")
        if not (math.isfinite(lead) and lead >= 0):
            raise ValueError(f"lead: expected a finite number >= 0, got {lead!r}")
        if not (math.isfinite(transmit) and transmit >= 0):
            raise ValueError(f"transmit: expected a finite number >= 0, got {transmit!r}")
        self.lead = float(lead)
        self.transmit = float(transmit)
        self._link_free = -math.inf  # when the link has sent the last copy given to it
        self.flow = flow
        self.delays = delays
        # decided once: a flow that never duplicates pays nothing per copy for the possibility
        self._duplicate = delays.duplicate if getattr(delays, "duplicates", False) else None  # type: ignore[attr-defined]
        self._pending: list[tuple[float, int, ShapeDecision]] = []
        self._counter = itertools.count()
        self.window = int(window)
        self._seen: set[int] = set()  # ks admitted, pruned to the last `window` below the newest
        self._newest = -1
        self.admitted = 0
        self.lost = 0
        self.released = 0

    def repeat(self, k: int) -> bool:
        """True if copy ``k`` was admitted already, or is too old to tell (``window`` behind the newest)."""
        return k in self._seen or k < self._newest - self.window

    def admit(self, k: int, t_in: float, remember: bool = True) -> ShapeDecision:
        """Copy ``k``'s delay; hold it for release at ``t_in + delay`` unless it is lost.
        ``remember=False``: a ``k`` the caller does not believe (stamped in the future) is shaped
        but not remembered, so it cannot make :meth:`repeat` refuse every genuine copy after it."""
        return self.admit_copies(k, t_in, remember)[0]

    def admit_copies(self, k: int, t_in: float, remember: bool = True) -> list[ShapeDecision]:
        """:meth:`admit`, and the duplicate's decision after it when copy ``k`` has a delivered one."""
        delay = self.delays(k)
        self.admitted += 1
        if remember:
            self._seen.add(k)
            if k > self._newest:
                self._newest = k
                if len(self._seen) > 2 * self.window:
                    self._seen = {j for j in self._seen if j >= k - self.window}
        draws = [(delay, False)] + ([(self._duplicate(k), True)] if self._duplicate is not None else [])
        out = []
        for draw, is_dup in draws:
            # the copy takes the link whether or not the path loses it after; so a duplicate is
            # always sent second, as the design's law of the first arrival has it
            sent = self._on_link(t_in) if not (is_dup and math.isinf(draw)) else t_in
            if math.isinf(draw):
                if not is_dup:  # a duplicate that is not there (or lost) leaves no trace
                    self.lost += 1
                    out.append(ShapeDecision(k, self.flow, t_in, None, None))
                continue
            t_out = sent + draw
            decision = ShapeDecision(k, self.flow, t_in, t_out - t_in if self.transmit else draw, t_out,
                                     duplicate=is_dup)
            heapq.heappush(self._pending, (t_out - self.lead, next(self._counter), decision))
            out.append(decision)
        return out

    def _on_link(self, t_in: float) -> float:
        """When a copy handed to the link at ``t_in`` has been sent (``t_in`` with no rate limit)."""
        if not self.transmit:
            return t_in
        self._link_free = max(t_in, self._link_free) + self.transmit
        return self._link_free

    def pop_due(self, now: float) -> list[ShapeDecision]:
        """Every held copy with ``t_out - lead <= now``, in release order (ties: admission order)."""
        due = []
        while self._pending and self._pending[0][0] <= now:
            due.append(heapq.heappop(self._pending)[2])
        self.released += len(due)
        return due

    def next_release(self) -> float | None:
        """The earliest pending release ``t_out - lead``, or None when nothing is held."""
        return self._pending[0][0] if self._pending else None

    def __len__(self) -> int:
        return len(self._pending)
