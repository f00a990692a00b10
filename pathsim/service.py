"""The SDN flows as a Zenoh service: copy ``i`` of ``u_k`` leaves flow ``i`` at ``kh + d_k^i``.

Section II: copy ``i`` suffers a random delay ``d_k^i ~ F_i``, independent across packets and
flows, counted from the sending instant ``kh``. One :class:`pathsim.shaper.Shaper` per flow holds
each copy for it; the delay is a function of the run's seed, the flow and ``k`` alone
(:class:`pathsim.draws.KeyedDelays`), so junk, duplicates or a restart never shift a genuine copy's
delay, and ``simulate`` with the same seed draws the same delays. The service takes each copy off
``sdnloop/<loop>/flow/<i>/tx`` and puts the same bytes on ``.../flow/<i>/rx`` at
``t_in + d_k^i`` with ``t_in = kh``, so the time the sample and the command took to get here
(the controller's lag) is not added to the emulated delay: a copy whose draw puts it on time is
due at the instant the paper says, and one that reaches the shaper after that instant is forwarded
at once (late through software, which ``check`` attributes). A copy stamped more than one period
in the future is not trusted with its ``k``: its delay counts from its arrival. A lost copy is
never forwarded. Every copy is recorded on ``/flow/<i>/shaped`` with when it really came
(``t_recv``) and left (``t_release``). A duplicating flow forwards the same bytes a second time at
its duplicate's own draw (recorded with ``duplicate``), and a rate-limited flow's shaper runs the
link (:class:`pathsim.shaper.Shaper`): the rules are the core's, the service only times them.

Releases are kept precisely: one scheduler thread waits on a condition until the earliest pending
release is ``run.spin`` away, then sleeps-and-spins to it (:meth:`sdnloop.clock.WallClock.sleep_until`)
without the lock; a copy admitted meanwhile with a release earlier than the one the scheduler will
next look at ends its wait or cuts its spin short (only such a copy wakes it). A copy
whose release time has already come is forwarded from the receiving callback at once. Each copy is
released ``run.hop_allowance`` wall seconds before ``t_out`` (the shaper's ``lead``), the typical
latency of the hop to the actuator, so that it *arrives* when its draw says.
With authentication on, the shaper carries only the controller's genuine copies: it checks each
copy's signature against the controller's public key (it holds no key that could sign one), and a
copy that fails, or repeats a ``(k, flow)`` it already carried, is refused with a ``refused_copy``
event and its reason, never shaped or forwarded; so forged traffic neither reaches the actuator
through the emulated network nor appears in the shaped records. With authentication off it reads
only ``k`` and ``t_send`` (:func:`sdnloop.wire.peek_command`) and forwards a payload without them at
once (the actuator rejects it), counted.
"""

from __future__ import annotations

import math
import threading

import numpy as np
import zenoh

from pathsim.draws import KeyedDelays
from pathsim.shaper import ShapeDecision, Shaper, shaped_extra
from sdnloop.clock import sent_by
from sdnloop.log.contract import flow_topic
from sdnloop.service.lifecycle import Lifecycle
from sdnloop.session import control_publisher
from sdnloop.wire import (
    WireError,
    flow_of_key,
    flow_rx_key,
    flow_tx_all_key,
    peek_command,
    signature_failure,
    unpack_command,
)

SOURCE = "pathsim"


def source_name(flows: list[int] | None) -> str:
    """The name this instance's records carry: ``pathsim`` for all flows, ``pathsim-1-3`` for
    ``--flows 1,3``, so that several instances, each serving its own flows, number their records
    (``/run/event`` too) in separate sequences."""
    return SOURCE if not flows else "-".join([SOURCE, *(str(i) for i in sorted(flows))])


def run_pathsim(life: Lifecycle) -> dict:
    """Shape every flow of the scenario until the end of the run; return a summary."""
    cfg, session, stop, sc = life.cfg, life.session, life.stop, life.cfg.scenario
    only = cfg.options.get("flows")  # serve a subset of the flows (e.g. one pathsim per flow)
    flows = [i for i in range(1, sc.m + 1) if not only or i in only]
    clock, log = life.begin(source=source_name(only))
    lead = sc.run.hop_allowance / cfg.time_scale  # model seconds: the hop to the actuator
    shapers = {i: Shaper(i, KeyedDelays(sc.flows[i - 1].process, cfg.seed, i), lead=lead,
                         transmit=sc.flows[i - 1].process.transmit) for i in flows}
    pubs = {i: control_publisher(session, flow_rx_key(cfg.loop, i)) for i in flows}
    cond = threading.Condition()
    held: dict[int, tuple[bytes, float]] = {}  # id(ShapeDecision) -> (the bytes to forward, t_recv)
    # when the scheduler next looks at the releases (the one it spins to, or the end of its wait): only
    # a copy held with an earlier release wakes it (a copy forwarded at once needs no scheduler)
    next_look = [math.inf]
    cut_short = [False]
    # wall seconds, actual release - scheduled release: for copies held by the scheduler, and for
    # copies already due when they came in (zero or tiny delays, or late: their error is the trip here)
    release_err: list[float] = []
    due_on_arrival_err: list[float] = []
    stats = {"admitted": 0, "lost": 0, "released": 0, "forwarded_unparsed": 0, "refused": 0,
             "unreleased_at_stop": 0}
    verifier = life.verifier("controller")  # only the controller's copies are carried
    shaped_topics = [flow_topic(i) for i in flows]

    def record(d: ShapeDecision, t_recv: float, t_release: float | None) -> None:
        log.emit(flow_topic(d.flow), k=d.k, flow=d.flow, t_in=d.t_in, delay=d.delay, t_out=d.t_out,
                 t_recv=t_recv, t_release=t_release, **shaped_extra(d))

    def release(d: ShapeDecision, errors: list[float]) -> None:
        data, t_recv = held.pop(id(d))
        now = clock.now()  # stamped before the put: the copy cannot arrive before its release time
        pubs[d.flow].put(data)
        assert d.t_out is not None  # a released copy was held, not lost
        errors.append((now - (d.t_out - lead)) * cfg.time_scale)
        stats["released"] += 1
        record(d, t_recv, now)

    def on_copy(sample: zenoh.Sample) -> None:
        now = clock.now()
        flow = flow_of_key(str(sample.key_expr))
        if flow not in shapers:
            return  # a flow this instance does not serve
        data = sample.payload.to_bytes()
        if verifier is not None:
            why = _refusal(data, flow, verifier)
            if why is not None:
                with cond:
                    stats["refused"] += 1
                log.event("refused_copy", {"flow": flow, **why}, t=now)
                return
        try:
            k, _ = peek_command(data)
        except WireError as exc:
            pubs[flow].put(data)
            with cond:
                log.fault(stats, "forwarded_unparsed", {"flow": flow, "reason": str(exc)}, t=now)
            return
        believed = sent_by(k, sc.h, now)  # a k not sent yet: its delay counts from its arrival
        t_in = k * sc.h if believed else now  # the paper's sending instant kh, when believed
        with cond:
            if shapers[flow].repeat(k):
                stats["refused"] += 1
                log.event("refused_copy", {"flow": flow, "k": k, "reason": "duplicate"}, t=now)
                return
            decisions = shapers[flow].admit_copies(k, t_in, remember=believed)
            stats["admitted"] += 1
            due_now = False
            earliest_held = math.inf
            for d in decisions:
                if d.lost:
                    stats["lost"] += 1
                    record(d, now, None)
                    continue
                held[id(d)] = (data, now)  # a duplicate forwards the same bytes again
                assert d.t_out is not None  # not lost: both delay and t_out are set
                t_release = d.t_out - lead
                if t_release <= now:
                    due_now = True
                else:
                    earliest_held = min(earliest_held, t_release)
            if due_now:  # due already (a zero delay, or it came late): forward at once
                for due in shapers[flow].pop_due(now):
                    release(due, due_on_arrival_err)
            if earliest_held < next_look[0]:  # the scheduler would look too late: wake it
                cut_short[0] = True  # (if it spins to a later release, it comes back for this one)
                cond.notify()

    sub = session.declare_subscriber(flow_tx_all_key(cfg.loop), on_copy)
    life.started(list(pubs.values()), flows=flows, delays=[sc.flows[i - 1].label for i in flows],
                 delay_from="kh", hop_allowance_s=sc.run.hop_allowance)
    end = cfg.end_time
    with cond:
        while not stop.is_set() and clock.now() < end:
            nexts = [t for t in (s.next_release() for s in shapers.values()) if t is not None]
            t_next = min(nexts) if nexts else None
            margin_s = max(clock.spin_s, 50e-6)  # wall s before a release: let the lock go, spin
            now = clock.now()
            if t_next is None or (t_next - now) * cfg.time_scale > margin_s:
                wait = 0.05 if t_next is None else min((t_next - now) * cfg.time_scale - margin_s, 0.05)
                next_look[0] = now + wait / cfg.time_scale
                cond.wait(wait)  # a copy admitted with an earlier release notifies
                continue
            next_look[0], cut_short[0] = t_next, False
            cond.release()  # spin without the lock, so the receiving callback is not held up
            try:
                clock.sleep_until(t_next, abort=lambda: cut_short[0])
            finally:
                cond.acquire()
            now = clock.now()
            for s in shapers.values():
                for d in s.pop_due(now):
                    release(d, release_err)
        stats["unreleased_at_stop"] = sum(len(s) for s in shapers.values())
        for s in shapers.values():  # still held at the end: recorded as never released
            for d in s.pop_due(math.inf):
                record(d, held.pop(id(d))[1], None)
    life.usage.mark_run_end()  # before the callback threads end with their subscribers
    sub.undeclare()
    summary = {**stats, "flows": flows, **_error_stats("release_error", release_err),
               **_error_stats("due_on_arrival_error", due_on_arrival_err),
               "stopped_early": stop.is_set()}
    return life.stopped(summary, shaped_topics)


def _refusal(data: bytes, flow: int, verifier) -> dict | None:
    """Why a payload on flow ``flow``'s tx key is not a genuine copy of that flow (None if it is)."""
    try:
        _, k, got_flow, _, _, _, sig, signed = unpack_command(data)
    except WireError as exc:  # bad_flow: a genuine copy presented as another flow's
        return {"reason": "bad_flow" if exc.reason == "bad_flow" else "malformed", "detail": str(exc)[:120]}
    failure = signature_failure(signed, sig, verifier)
    if failure:
        return {"k": k, "reason": failure}
    if got_flow != flow:
        return {"k": k, "reason": "bad_flow", "detail": f"copy of flow {got_flow} on flow {flow}'s key"}
    return None


def _error_stats(name: str, errors: list[float]) -> dict[str, float | int | None]:
    """Count, median, p99 and max of ``|errors|`` in microseconds (None when there are none)."""
    if not errors:
        return {f"{name}_count": 0, f"{name}_median_us": None, f"{name}_p99_us": None, f"{name}_max_us": None}
    err = np.abs(np.array(errors)) * 1e6
    return {f"{name}_count": int(err.size), f"{name}_median_us": float(np.median(err)),
            f"{name}_p99_us": float(np.percentile(err, 99)), f"{name}_max_us": float(err.max())}
