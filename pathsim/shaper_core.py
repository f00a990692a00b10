"""pathsim's rules for a copy: copy ``i`` of ``u_k`` leaves flow ``i`` at ``t_in + d_k^i``, ``d_k^i ~ F_i``.

Theory of operation. The controller sends ``m`` copies of ``u_k`` at ``kh``, one per flow (Section
II); flow ``i`` delays its copy by its own draw ``d_k^i`` (:class:`pathsim.shaper.Shaper`, one per
flow), counted from ``t_in = kh`` when ``k`` is believed (:func:`sdnloop.clock.sent_by`), so the
time the sample and the command took to reach the shaper is not added to the emulated delay. A
held copy is released ``lead`` before ``t_out`` (the hop to the actuator), so it *arrives* at
``t_out``.

What becomes of a copy that arrived on flow ``i`` at ``t_recv``:

===================  ===================================================  ==========================
rule                 condition                                            effect
===================  ===================================================  ==========================
not served           flow ``i`` is not one of this instance's flows        none
refused              authentication on: unreadable, a copy of another      ``refused_copy``
                     flow presented as flow ``i``'s, or its tag for this
                     shaper (link ``tx/<i>``) fails
unparsed             authentication off: no ``k`` or ``t_send`` to read    :class:`Forward` at once,
                     (the actuator rejects it)                             ``forwarded_unparsed``
repeat               a ``(k, i)`` carried before, or older than the        ``refused_copy``
                     shaper's window (:meth:`Shaper.repeat`)               (``duplicate``)
future               ``k`` not sent yet by ``t_recv`` (``sent_by``): its     shaped as below, from
                     delay counts from ``t_recv``, and it is not           ``t_in = t_recv``
                     remembered (it cannot make later genuine copies
                     repeats)
lost                 its draw is ``inf``                                   :class:`Shaped`, never
                                                                          released
due now              ``t_out - lead <= t_recv`` (a zero delay, or it came    :class:`Release` at once
                     late through software)
held                 otherwise; a duplicating flow holds a second copy     :class:`Wake` at its
                     of the same bytes at its duplicate's own draw         release time
===================  ===================================================  ==========================

Authentication on, an admitted copy's hop tag is replaced by the shaper's own (link ``rx/<i>``,
:func:`sdnloop.wire.retag_copy`) when it is checked, so the copy it releases proves to the actuator
that it came through this shaper, and the release path only puts bytes.

At a release time (:meth:`ShaperCore.on_tick`) every held copy that is due leaves, flow by flow in
release order; at the end of the run (:meth:`ShaperCore.on_stop`) each copy still held is recorded
as never released. A released copy is recorded (:class:`Shaped`) with the time its driver stamped
just before the put, so a copy cannot appear to arrive before its release.

This module is sans-IO like :mod:`actuator.deadline` and :mod:`sdnloop.plant_core`. The check
(:meth:`ShaperCore.check`: served flow, tags, ``k``, ``sent_by``) reads nothing that changes,
so a driver calls it outside its lock; everything else
(:meth:`ShaperCore.on_copy`, ``on_tick``, ``on_stop``) owns the shapers and the held copies and is
called under one lock. No sockets, no clock.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

from pathsim.shaper import ShapeDecision, Shaper, shaped_extra
from sdnloop.clock import sent_by
from sdnloop.effects import Fault  # the shaper's refusals are the same event as every role's
from sdnloop.log.contract import flow_topic
from sdnloop.wire import TAG_BYTES, LinkMacs, WireError, peek_copy, retag_copy, tx_link

COUNTS = ("admitted", "lost", "released", "forwarded_unparsed", "refused", "unreleased_at_stop")


# Events and effects are named tuples: a few are built for every copy, and a frozen dataclass
# costs about a microsecond more to build than a tuple.

# -- what the check makes of a copy ---------------------------------------------------------
class Arrival(NamedTuple):
    """A copy that passed the check: its bytes, when it came, its ``k`` and the ``t_in`` it is
    shaped from (``kh`` when ``believed``, else ``t_recv``)."""

    flow: int
    payload: bytes
    t_recv: float
    k: int
    t_in: float
    believed: bool


class Refused(NamedTuple):
    """A copy the check turned away, never shaped or forwarded: why, as the event's detail."""

    flow: int
    detail: dict[str, Any]
    t_recv: float


class Unparsed(NamedTuple):
    """A payload without ``k`` or ``t_send`` (authentication off): forwarded at once, counted."""

    flow: int
    payload: bytes
    reason: str
    t_recv: float

    @property
    def forward(self) -> Forward:
        """What to put before anything else: the payload as it came (the actuator rejects it)."""
        return Forward(self.flow, self.payload)


Checked = Arrival | Refused | Unparsed


# -- effects --------------------------------------------------------------------------------
class Forward(NamedTuple):
    """Put ``payload`` on flow ``flow``'s rx key now (a payload forwarded unparsed: no record)."""

    flow: int
    payload: bytes


class Shaped(NamedTuple):
    """A ``/flow/<i>/shaped`` record: what the shaper did with one copy, when it came
    (``t_recv``) and when it left (``t_release``; None: lost, or still held at the end)."""

    decision: ShapeDecision
    t_recv: float
    t_release: float | None

    @property
    def topic(self) -> str:
        return flow_topic(self.decision.flow)

    def fields(self) -> dict[str, Any]:
        d = self.decision
        return dict(k=d.k, flow=d.flow, t_in=d.t_in, delay=d.delay, t_out=d.t_out,
                    t_recv=self.t_recv, t_release=self.t_release, **shaped_extra(d))


class Release(NamedTuple):
    """Put a held copy's bytes on its flow's rx key now, then record :meth:`shaped` with the
    time stamped just before the put. ``t_due = t_out - lead`` is when it was due to leave;
    ``on_arrival``: it was due already when it came in (its error is the trip here)."""

    decision: ShapeDecision
    payload: bytes
    t_recv: float
    t_due: float
    on_arrival: bool

    @property
    def flow(self) -> int:
        return self.decision.flow

    def shaped(self, t_release: float) -> Shaped:
        return Shaped(self.decision, self.t_recv, t_release)


class Wake(NamedTuple):
    """A copy is held until model time ``t``: call :meth:`ShaperCore.on_tick` then, if the
    driver would not look at the releases by then."""

    t: float


Effect = Forward | Shaped | Release | Fault | Wake


class ShaperCore:
    """One pathsim instance's flows: a :class:`Shaper` for each (flow number -> shaper, in the
    order releases are taken at a tick), the period ``h``, and the run's link ``macs`` (None:
    authentication off)."""

    def __init__(self, shapers: dict[int, Shaper], h: float, macs: LinkMacs | None = None) -> None:
        if not h > 0:
            raise ValueError(f"h: expected a number > 0, got {h!r}")
        self.shapers, self.h, self.macs = shapers, float(h), macs
        self.counts: dict[str, int] = dict.fromkeys(COUNTS, 0)
        self._held: dict[int, tuple[bytes, float]] = {}  # id(ShapeDecision) -> (bytes, t_recv)

    # -- the check: reads nothing that changes, so it runs outside the driver's lock -----------
    def check(self, flow: int | None, payload: bytes, now: float) -> Checked | None:
        """What copy ``payload``, arrived on flow ``flow`` at model time ``now``, is (None: a flow
        this instance does not serve, or a key that names none)."""
        if flow not in self.shapers:
            return None
        try:
            k, named, _, tagged = peek_copy(payload)
        except WireError as exc:
            if self.macs is not None:  # refused, not forwarded: it carries genuine copies only
                return Refused(flow, {"reason": "malformed", "detail": str(exc)[:120]}, now)
            return Unparsed(flow, payload, str(exc), now)
        if self.macs is not None:
            why = _refusal(payload, flow, k, named, tagged, self.macs)
            if why is not None:
                return Refused(flow, why, now)
            payload = retag_copy(payload, flow, self.macs)  # released as this shaper's
        believed = sent_by(k, self.h, now)  # a k not sent yet: its delay counts from its arrival
        return Arrival(flow, payload, now, k, k * self.h if believed else now, believed)

    # -- the rest: owns the shapers and the held copies, under the driver's lock ---------------
    def on_copy(self, copy: Checked) -> list[Effect]:
        """A checked copy: refused, counted (an unparsed one was forwarded already:
        :attr:`Unparsed.forward`), or admitted, recorded if lost, released if due now."""
        if isinstance(copy, Refused):
            self.counts["refused"] += 1
            return [Fault("refused_copy", {"flow": copy.flow, **copy.detail}, copy.t_recv)]
        if isinstance(copy, Unparsed):
            self.counts["forwarded_unparsed"] += 1
            return [Fault("forwarded_unparsed", {"flow": copy.flow, "reason": copy.reason}, copy.t_recv)]
        shaper, now = self.shapers[copy.flow], copy.t_recv
        if shaper.repeat(copy.k):  # a network carries a packet once
            self.counts["refused"] += 1
            return [Fault("refused_copy", {"flow": copy.flow, "k": copy.k, "reason": "duplicate"}, now)]
        decisions = shaper.admit_copies(copy.k, copy.t_in, remember=copy.believed)
        self.counts["admitted"] += 1
        effects: list[Effect] = []
        due_now = False
        earliest_held = math.inf
        for d in decisions:
            if d.lost:
                self.counts["lost"] += 1
                effects.append(Shaped(d, now, None))
                continue
            self._held[id(d)] = (copy.payload, now)  # a duplicate forwards the same bytes again
            assert d.t_out is not None  # not lost: both delay and t_out are set
            t_release = d.t_out - shaper.lead
            if t_release <= now:
                due_now = True
            else:
                earliest_held = min(earliest_held, t_release)
        if due_now:  # due already (a zero delay, or it came late): forward at once
            effects += self._releases(shaper, now, on_arrival=True)
        if earliest_held < math.inf:
            effects.append(Wake(earliest_held))
        return effects

    def next_release(self) -> float | None:
        """The earliest release time of a held copy over every flow (None: nothing is held)."""
        nexts = [t for t in (s.next_release() for s in self.shapers.values()) if t is not None]
        return min(nexts) if nexts else None

    def on_tick(self, now: float) -> list[Effect]:
        """Model time ``now`` reached: every held copy due by then, flow by flow in release order."""
        out: list[Effect] = []
        for s in self.shapers.values():
            t = s.next_release()
            if t is not None and t <= now:  # most ticks release on one flow: skip the others cheaply
                out += self._releases(s, now, on_arrival=False)
        return out

    def on_stop(self) -> list[Effect]:
        """The end of the run: each copy still held is recorded as never released."""
        self.counts["unreleased_at_stop"] = sum(len(s) for s in self.shapers.values())
        return [Shaped(d, self._held.pop(id(d))[1], None)
                for s in self.shapers.values() for d in s.pop_due(math.inf)]

    def _releases(self, shaper: Shaper, now: float, on_arrival: bool) -> list[Effect]:
        out: list[Effect] = []
        for d in shaper.pop_due(now):
            payload, t_recv = self._held.pop(id(d))
            assert d.t_out is not None  # a released copy was held, not lost
            out.append(Release(d, payload, t_recv, d.t_out - shaper.lead, on_arrival))
        self.counts["released"] += len(out)
        return out


def _refusal(data: bytes, flow: int, k: int, named: int, tagged: bool,
             macs: LinkMacs) -> dict[str, Any] | None:
    """Why a copy read on flow ``flow``'s tx key is not a genuine copy of that flow (None if it
    is): the cheap checks first, then its tag for this shaper, which covers every byte before it
    (so a copy that passes is the controller's, whole and well formed)."""
    if named != flow:
        return {"k": k, "reason": "bad_flow", "detail": f"copy of flow {named} on flow {flow}'s key"}
    if not tagged or len(data) < 2 * TAG_BYTES:
        return {"k": k, "reason": "unsigned"}
    failure = macs.failure(tx_link(flow), data[:-TAG_BYTES], data[-TAG_BYTES:])
    if failure:
        return {"k": k, "reason": failure}
    return None
