"""The plant's rules for its input and its samples: ``x_{j+1} = A_h x_j + B_h v_j`` (eq. (3)).

Theory of operation. The sensor takes ``x_j`` at ``jh`` for ``j = 0..steps+d`` (Section II). The
actuator applies ``v_j = gamma_{j-d} u_{j-d}`` at ``jh``, the deadline of ``k = j - d``, and sends it
as an apply packet; the plant holds it over the interval ``[jh, (j+1)h)`` and integrates it exactly
(zero-order hold, :class:`sdnloop.plant.Plant`) once every earlier interval is integrated. Then it
packs the next sample ``x_{j+1}`` at once, so that at ``(j+1)h`` only its tag and the put are left.

What becomes of an apply for ``k`` (interval ``j = k + d``):

=================  ====================================================  ===============
rule               condition                                             effect
=================  ====================================================  ===============
unreadable         not an apply packet, or ``u`` of the wrong length      ``bad_apply``
wrong loop         another loop's id                                     ``bad_apply``
out of range       ``j >= steps + d``: no sample is taken after it       ``bad_apply``
late               ``j`` already integrated (it came after ``(j+1)h``,     ``apply_late``
                   or repeats one that was integrated): changes nothing
bad tag            fails the actuator's tag (link ``apply``,             ``bad_apply``
                   authentication on); checked last, the cheap checks
                   first
held               ``j`` ahead of the first interval not integrated yet  none
                   (an earlier apply is still out): kept until it is;
                   a second apply for a held ``j`` replaces the first
in order           integrated with every held interval that follows it    none
=================  ====================================================  ===============

At the sampling instant ``jh`` (:meth:`PlantCore.on_tick`) the interval ``[(j-1)h, jh)`` must be
integrated: if its apply is not in, the plant integrates zero input, as a real plant would with a
silent actuator, and records ``apply_missing`` (an apply for it arriving after that is late); any
held intervals after it follow. Before ``j = d`` no command can have arrived
(``u_{-d} = ... = u_{-1} = 0``), so those intervals are integrated at the start.

This module is sans-IO, like :mod:`actuator.deadline`: the core is fed an apply's bytes with the
model time it arrived, and each sampling instant, and returns effects (:class:`PublishSample`,
:class:`RecordSample`, :class:`Fault`, :class:`Wake`, :class:`Done`) for its driver to carry out in
order. No sockets, no clock, no lock: a driver with several threads calls it under one lock.
"""

from __future__ import annotations

from dataclasses import dataclass

from sdnloop.effects import Fault
from sdnloop.plant import Plant
from sdnloop.wire import (
    TAG_BYTES,
    ApplyPacket,
    LinkMacs,
    WireError,
    encode,
    mac_failure,
    pack_state,
    unpack_apply,
)

FAULTS = ("bad_apply", "apply_missing", "apply_late")  # the kinds of Fault the plant counts


class _TagLater:
    """Packs a sample as tagged with a placeholder tag: the real one is made at its instant."""

    def tag(self, link: str, data: bytes) -> bytes:
        return bytes(TAG_BYTES)


_TAGGED_LATER = _TagLater()


@dataclass(frozen=True)
class PublishSample:
    """Put sample ``x_j`` on the state key: ``payload``, packed when prepared, tagged at its instant."""

    j: int
    payload: bytes


@dataclass(frozen=True)
class RecordSample:
    """Record sample ``x_j`` (the state topic), taken at model time ``t = jh``."""

    j: int
    t: float
    x: list[float]


@dataclass(frozen=True)
class Wake:
    """Call :meth:`PlantCore.on_tick` for sample ``j`` at model time ``t = jh``, its instant."""

    j: int
    t: float


@dataclass(frozen=True)
class Done:
    """The last sample ``x_{steps+d}`` is out: the run is over for the plant."""

    samples: int


Effect = PublishSample | RecordSample | Fault | Wake | Done


class PlantCore:
    """The sensor and the input rules of one loop's plant over ``steps + d`` periods of ``h``.

    ``plant`` is integrated in place; ``macs`` tags the samples (link ``state``) and checks the
    actuator's tag on an apply (``apply``; None: authentication off). Model time 0 is ``t0``.
    """

    def __init__(self, loop: str, plant: Plant, d: int, h: float, steps: int, *,
                 macs: LinkMacs | None = None) -> None:
        if d < 1 or steps < 0:
            raise ValueError(f"d, steps: expected d >= 1 and steps >= 0, got d={d}, steps={steps}")
        if not h > 0:
            raise ValueError(f"h: expected a number > 0, got {h!r}")
        self.loop, self.plant, self.d, self.h, self.steps = loop, plant, d, float(h), steps
        self.macs = macs
        self.last = steps + d  # the last sample's index: the intervals are 0..last-1
        self.integrated = 0  # the first interval not integrated yet: an apply for an earlier one is late
        self.next_j = 0  # the next sample to publish
        self.counts: dict[str, int] = dict.fromkeys(FAULTS, 0)
        self._applies: dict[int, tuple[float, ...]] = {}  # interval j -> the input held over it
        self._ready: dict[int, tuple[bytes, list[float]]] = {}  # j -> (x_j packed, x_j)
        self._prepare(0)
        self.x_published = self._ready[0][1]  # the last published sample's x: x_0 until one is
        self._integrate_known()  # the intervals before any command can have come

    # -- events in ---------------------------------------------------------------------------
    def on_apply(self, packet: bytes | ApplyPacket, now: float) -> list[Effect]:
        """An apply packet (its wire bytes, or an ``ApplyPacket`` as a tool or test builds it,
        unsigned) that arrived at model time ``now``: held and integrated in order, or refused."""
        try:
            if isinstance(packet, ApplyPacket):
                packet = encode(packet)
            apply, tag, tagged = unpack_apply(packet, self.plant.q)
            loop, k, t_applied, u = apply.loop, apply.k, apply.t_applied, apply.u
        except WireError as exc:
            return self._fault("bad_apply", str(exc), now)
        if loop != self.loop:
            return self._fault("bad_apply", f"loop {loop!r}, expected {self.loop!r}", now)
        j = k + self.d  # the interval [jh, (j+1)h) this input is held over
        if j >= self.last:  # beyond the run: no sample after it is taken
            return self._fault("bad_apply", {"k": k, "reason": "out_of_range"}, now)
        if j < self.integrated:  # the plant already integrated past it
            return self._fault("apply_late", {"k": k, "t_applied": t_applied}, now)
        failure = mac_failure(self.macs, "apply", tagged, tag)  # last, the cheap checks first:
        if failure:  # only the actuator moves the plant
            return self._fault("bad_apply", {"k": k, "reason": failure}, now)
        self._applies[j] = u
        self._integrate_known()
        return []

    def on_tick(self, j: int, now: float) -> list[Effect]:
        """The sampling instant ``jh``, reached at model time ``now``: publish ``x_j``, integrating
        zero over the interval before it if its apply is missing. ``j`` must come in order."""
        if j != self.next_j:
            raise ValueError(f"j: expected to sample j={self.next_j} next, got {j}")
        effects: list[Effect] = []
        missing = j > 0 and self.integrated == j - 1  # the input for [(j-1)h, jh) is not in
        if missing:
            self._integrate(None)
            self._integrate_known()  # an apply for a later interval may have come first
        payload, x = self._ready.pop(j)
        if self.macs is not None:  # tagged now, under the link's key as it is at the sampling instant
            payload = payload[:-TAG_BYTES] + self.macs.tag("state", payload[:-TAG_BYTES])
        effects.append(PublishSample(j, payload))  # first: the put is what the controller waits for
        if missing:
            effects += self._fault("apply_missing", {"k": j - 1 - self.d, "t": now}, now)
        effects.append(RecordSample(j, j * self.h, x))
        self.next_j, self.x_published = j + 1, x
        effects.append(Done(self.next_j) if j == self.last else self.next_wake)
        return effects

    # -- the integrator ----------------------------------------------------------------------
    @property
    def next_wake(self) -> Wake:
        """The next sampling instant (``x_0`` at model time 0 first), as a :class:`Wake`."""
        return Wake(self.next_j, self.next_j * self.h)

    def _prepare(self, j: int) -> None:
        xs = [float(c) for c in self.plant.x]
        self._ready[j] = (pack_state(self.loop, j, j, j * self.h, xs,
                                   None if self.macs is None else _TAGGED_LATER), xs)

    def _integrate(self, v: tuple[float, ...] | None) -> None:
        """Hold ``v`` (None: zero) over the next interval and prepare the sample after it."""
        self.plant.step(v)
        self.integrated += 1
        self._prepare(self.integrated)

    def _integrate_known(self) -> None:
        """Every interval whose input is known, in order: zero before ``d``, else its apply."""
        while self.integrated < self.last and (self.integrated < self.d or self.integrated in self._applies):
            self._integrate(self._applies.pop(self.integrated, None))

    def _fault(self, kind: str, detail: str | dict, t: float) -> list[Effect]:
        self.counts[kind] += 1
        return [Fault(kind, detail, t)]
