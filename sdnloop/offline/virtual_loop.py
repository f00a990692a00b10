"""The live loop's sans-IO cores driven by a virtual clock: ``x_{k+1} = A_h x_k + gamma_{k-d} B_h u_{k-d}``.

The same objects the Zenoh services wrap (Section III-A's loop, one object per box of the paper's
Fig. 2): ``Plant`` samples ``x_k`` at ``kh``; the controller's ``ControllerCore`` answers the sample
as the live controller does, with ``u_k`` (Lemma 1) in ``m`` copies, one per flow; each flow's
``Shaper`` draws its delay ``d_k^i ~ F_i``; the ``Actuator`` classifies each arrival and, at the
deadline ``(k+d)h``, applies the first on-time copy or a dropout, which the plant then holds for one
period. Nothing but time is simulated: a ``VirtualClock`` jumps from event to event, so a run is
deterministic by its seed and takes no wall time. Every record a live run writes is produced here
too (same topics, same per-source ``seq``), so ``sdnloop check`` reads a simulated log like a live
one.

Events at one instant happen in this order: copies due by then reach the actuator (a copy exactly
at its deadline is on time), the deadline's decision is taken, the plant is sampled and the
controller sends the new command, then the plant integrates the decided input over the period.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel

from actuator.deadline import Actuator, Apply
from controller.core import ControllerCore, Fault, PublishCopy, RecordCommand
from controller.policy import PredictorPolicy
from pathsim.draws import KeyedDelays
from pathsim.shaper import Shaper, shaped_extra
from sdnloop.clock import VirtualClock
from sdnloop.distributions import DelayDistribution
from sdnloop.impairments import FlowProcess
from sdnloop.log.contract import (
    TOPIC_APPLY,
    TOPIC_ARRIVAL,
    TOPIC_COMMAND,
    TOPIC_REJECT,
    TOPIC_STATE,
    Sequencer,
    flow_topic,
)
from sdnloop.plant import Plant
from sdnloop.wire import pack_state

# Record sink: (topic, record, log_time_ns, source)
Sink = Callable[[str, BaseModel, int, str], None]

SOURCES = {"plant": "plant", "controller": "controller", "pathsim": "pathsim", "actuator": "actuator"}


@dataclass
class VirtualRun:
    """What a virtual run produced, as arrays (the records went to the sink)."""

    x: np.ndarray  # (steps+1, n): x_0..x_steps
    applied: np.ndarray  # (decided,) bool, gamma_k for k = 0..decided-1
    delays: np.ndarray  # (steps, m): drawn delay of each copy, inf if lost
    counts: dict[str, int] = field(default_factory=dict)
    inputs: np.ndarray | None = None  # (steps, q): v_j, the input the plant held over [jh, (j+1)h)

    @property
    def dropout_rate(self) -> float | None:
        return float(1.0 - self.applied.mean()) if self.applied.size else None


class ReplayedNoise:
    """Stands in for the plant's generator: ``normal()`` returns recorded noise vectors in order."""

    def __init__(self, noise: np.ndarray) -> None:
        self._noise = np.asarray(noise, dtype=float)
        self._next = 0

    def normal(self, loc=0.0, scale=1.0, size=None) -> np.ndarray:
        out = self._noise[self._next]
        self._next += 1
        return out


def run_virtual_loop(*, A_h, B_h, K, p_model: float, d: int, h: float, dists: Sequence, x0, steps: int,
                     seed: int, loop: str = "loop1", noise_std: float = 0.0, sink: Sink | None = None,
                     time_scale: float = 1.0, t0_wall: float = 0.0, noise_rng=None) -> VirtualRun:
    """Run ``steps`` periods (samples ``x_0..x_steps``) and return the trace; records go to ``sink``.

    ``dists`` holds one delay distribution per flow, drawn as the live shaper draws them
    (:class:`pathsim.draws.KeyedDelays` of ``seed``), or a ``k -> delay`` function per flow
    (:class:`pathsim.draws.ReplayedDelays`). ``seed`` also seeds the plant's noise.
    Log times are ``t0_wall + t * time_scale`` in Unix nanoseconds, as a live run at that scale.
    ``noise_rng`` replaces the plant's noise generator (``resim`` replays a log's noise with it).
    """
    A_h = np.atleast_2d(np.asarray(A_h, dtype=float))
    B_h = np.atleast_2d(np.asarray(B_h, dtype=float))
    n, q = B_h.shape
    m = len(dists)
    streams = np.random.SeedSequence(seed).spawn(m + 1)
    clock = VirtualClock(0.0)
    plant = Plant(A_h, B_h, x0, noise_std, noise_rng or np.random.default_rng(streams[m]))
    # the controller's own core, fed each sample as the plant puts it on the wire (unsigned)
    controller = ControllerCore(loop, PredictorPolicy(A_h, B_h, K, p_model, d), m, steps)
    shapers = [Shaper(i + 1, KeyedDelays(dists[i], seed, i + 1)
                      if isinstance(dists[i], DelayDistribution | FlowProcess) else dists[i],
                      transmit=dists[i].transmit if isinstance(dists[i], FlowProcess) else 0.0)
               for i in range(m)]
    # a late_window beyond the horizon: every late copy is classified late, none as a replay
    actuator = Actuator(loop, m, q, d, h, t0=0.0, late_window=steps + d + 1)
    seqs = {name: Sequencer() for name in SOURCES}

    def emit(source: str, topic: str, t_event: float, **fields) -> None:
        if sink is None:  # nobody records: skip building (and validating) the record
            return
        record = seqs[source].make(topic, **fields)
        sink(topic, record, round((t0_wall + t_event * time_scale) * 1e9), SOURCES[source])

    xs = np.empty((steps + 1, n))
    held = np.zeros((steps, q))
    delays = np.full((steps, m), np.inf)
    applied: list[bool] = []
    sent: dict[int, bytes] = {}  # a copy's packet, by id of the held decision, until it is released

    def deliver_until(t: float) -> None:
        """Every copy released by ``t``, in release order (ties: flow order), to the actuator."""
        due = sorted((dec for s in shapers for dec in s.pop_due(t)), key=lambda dec: (dec.t_out, dec.flow))
        for dec in due:
            assert dec.t_out is not None  # a released copy was held, not lost
            clock.sleep_until(dec.t_out)
            arrival = actuator.on_copy(sent.pop(id(dec)), clock.now())
            if arrival.rejected:  # the second copy of a duplicated (k, flow), as the live actuator
                emit("actuator", TOPIC_REJECT, clock.now(), reason=arrival.status, k=arrival.k,
                     flow=arrival.flow, t=arrival.t_arrive, detail=arrival.reason)
            else:
                emit("actuator", TOPIC_ARRIVAL, clock.now(), k=dec.k, flow=dec.flow, t_arrive=clock.now(),
                     on_time=arrival.on_time)

    xs[0] = plant.x
    for j in range(steps + 1):
        t = j * h
        deliver_until(t)
        clock.sleep_until(t)
        v = None
        if j >= d:
            decision = actuator.decide(j - d, clock.now())
            ok = isinstance(decision, Apply)
            applied.append(ok)
            emit("actuator", TOPIC_APPLY, t, k=decision.k, t_deadline=decision.t_deadline,
                 t_applied=decision.t_applied, applied=ok, flow=decision.flow, u=list(decision.u))
            v = np.array(decision.u) if ok else None
        emit("plant", TOPIC_STATE, t, k=j, t=t, x=plant.x.tolist())
        if j == steps:
            break
        copies: dict[int, bytes] = {}  # flow -> its copy of u_j
        for e in controller.on_sample(pack_state(loop, j, j, t, plant.x.tolist()), t):
            if isinstance(e, PublishCopy):
                copies[e.flow] = e.payload
            elif isinstance(e, RecordCommand):
                emit("controller", TOPIC_COMMAND, t, k=e.k, t_send=e.t_send, u=e.u, x_hat=e.x_hat)
            elif isinstance(e, Fault):  # the loop has diverged beyond floats (the plant's samples pass)
                raise FloatingPointError(f"controller at k={j}: {e.kind} {e.detail}")
        for shaper in shapers:
            for dec in shaper.admit_copies(j, t):  # a duplicate carries the same copy
                if dec.delay is not None:
                    if not dec.duplicate:
                        delays[j, shaper.flow - 1] = dec.delay
                    sent[id(dec)] = copies[shaper.flow]
                emit("pathsim", flow_topic(shaper.flow), t, k=j, flow=shaper.flow, t_in=t, delay=dec.delay,
                     t_out=dec.t_out, t_recv=t, t_release=dec.t_out, **shaped_extra(dec))
        if v is not None:
            held[j] = v
        xs[j + 1] = plant.step(v)
    counts = {"states": steps + 1, "commands": steps, "decided": len(applied),
              "dropouts": int(len(applied) - sum(applied))}
    return VirtualRun(x=xs, applied=np.array(applied, dtype=bool), delays=delays, counts=counts, inputs=held)
