"""The SDN flows as a Zenoh service: copy ``i`` of ``u_k`` leaves flow ``i`` at ``t + d_k^i``.

Section II: copy ``i`` suffers a random delay ``d_k^i ~ F_i``, independent across packets and
flows. One :class:`pathsim.shaper.Shaper` per flow draws it (seeded per flow from the run's seed);
the service takes each copy off ``sdnloop/<loop>/flow/<i>/tx`` and puts the same bytes on
``.../flow/<i>/rx`` at ``t_in + delay``; a lost copy is never forwarded. ``t_in`` is the copy's own
send stamp ``t_send`` (the paper measures ``d_k^i`` from the sending instant ``kh``), clamped to
the receive time if the stamp is in the future or more than one period old. Every admission is
recorded on ``/flow/<i>/shaped``.

Releases are kept precisely: one scheduler thread waits on a condition until the earliest pending
release is close, then sleeps-and-spins to it (:meth:`sdnloop.clock.WallClock.sleep_until`). A copy
whose release time has already come (a zero delay) is forwarded from the receiving callback at once.
The shaper reads only ``k`` and ``t_send`` of a copy (:func:`sdnloop.wire.peek_command`): a network
schedules what it carries, the actuator judges it. A payload without them is still forwarded, at
once (the actuator rejects it), and counted.
"""

from __future__ import annotations

import threading

import numpy as np
import zenoh

from pathsim.shaper import ShapeDecision, Shaper
from sdnloop.log.contract import TOPIC_EVENT, flow_topic
from sdnloop.runtime import (
    LiveConfig,
    StopFlag,
    Usage,
    check_not_started,
    fetch_t0,
    log_source,
    startup_budget,
)
from sdnloop.session import control_publisher
from sdnloop.wire import WireError, flow_of_key, flow_rx_key, peek_command

SOURCE = "pathsim"
SPIN_MARGIN_S = 0.002  # wall seconds before a release at which the scheduler stops waiting and spins


def source_name(flows: list[int] | None) -> str:
    """The name this instance's records carry: ``pathsim`` for all flows, ``pathsim-1-3`` for
    ``--flows 1,3``, so that several instances, each serving its own flows, number their records
    (``/run/event`` too) in separate sequences."""
    return SOURCE if not flows else "-".join([SOURCE, *(str(i) for i in sorted(flows))])


def run_pathsim(cfg: LiveConfig, session: zenoh.Session, stop: StopFlag) -> dict:
    """Shape every flow of the scenario until the end of the run; return a summary."""
    usage = Usage()
    sc = cfg.scenario
    t0 = cfg.t0 if cfg.t0 is not None else fetch_t0(session, cfg.loop, stop)
    clock = cfg.clock(t0)
    only = cfg.options.get("flows")  # serve a subset of the flows (e.g. one pathsim per flow)
    flows = [i for i in range(1, sc.m + 1) if not only or i in only]
    log = cfg.service_log(session, log_source(source_name(only), cfg), clock)
    shapers = {i: Shaper(i, sc.flows[i - 1].distribution, np.random.default_rng([cfg.seed, 1000 + i]))
               for i in flows}
    pubs = {i: control_publisher(session, flow_rx_key(cfg.loop, i)) for i in flows}
    cond = threading.Condition()
    payloads: dict[int, bytes] = {}  # id(ShapeDecision) -> the bytes to forward
    # wall seconds, actual release - scheduled release: for copies held by the scheduler, and for
    # copies already due when they came in (zero or tiny delays: their error is the trip to pathsim)
    release_err: list[float] = []
    due_on_arrival_err: list[float] = []
    stats = {"admitted": 0, "lost": 0, "released": 0, "forwarded_unparsed": 0, "unreleased_at_stop": 0}
    shaped_topics = [flow_topic(i) for i in flows]

    def release(d: ShapeDecision, data: bytes, errors: list[float]) -> None:
        pubs[d.flow].put(data)
        errors.append((clock.now() - d.t_out) * cfg.time_scale)
        stats["released"] += 1

    def on_copy(sample: zenoh.Sample) -> None:
        now = clock.now()
        flow = flow_of_key(str(sample.key_expr))
        data = sample.payload.to_bytes()
        if flow not in shapers:
            return  # a flow this instance does not serve
        try:
            k, t_send = peek_command(data)
        except WireError as exc:
            pubs[flow].put(data)
            with cond:
                stats["forwarded_unparsed"] += 1
            log.event("forwarded_unparsed", {"flow": flow, "reason": str(exc)}, t=now)
            return
        t_in = t_send if now - sc.h <= t_send <= now else now
        with cond:
            d = shapers[flow].admit(k, t_in)
            stats["admitted"] += 1
            if d.lost:
                stats["lost"] += 1
            else:
                payloads[id(d)] = data
                if d.t_out <= now:  # due already (a zero delay): forward from here, at once
                    for due in shapers[flow].pop_due(now):
                        release(due, payloads.pop(id(due)), due_on_arrival_err)
                else:
                    cond.notify()
        log.emit(flow_topic(flow), k=d.k, flow=flow, t_in=d.t_in, delay=d.delay, t_out=d.t_out)

    sub = session.declare_subscriber(f"sdnloop/{cfg.loop}/flow/*/tx", on_copy)
    log.wait_for_recorder(startup_budget(t0, cfg), stop, others=list(pubs.values()))
    if not cfg.options.get("join"):
        check_not_started(clock, SOURCE, slack_s=sc.h * cfg.time_scale)
    log.event("started", {"flows": flows, "delays": [sc.flows[i - 1].delay for i in flows]}, t=clock.now())
    end = cfg.end_time
    with cond:
        while not stop.is_set() and clock.now() < end:
            nexts = [t for t in (s.next_release() for s in shapers.values()) if t is not None]
            t_next = min(nexts) if nexts else None
            if t_next is None or (t_next - clock.now()) * cfg.time_scale > SPIN_MARGIN_S:
                wait = 0.05 if t_next is None else (t_next - clock.now()) * cfg.time_scale - SPIN_MARGIN_S
                cond.wait(min(max(wait, 0.0), 0.05))
                continue
            cond.release()  # spin without the lock, so the receiving callback is not held up
            try:
                clock.sleep_until(t_next)
            finally:
                cond.acquire()
            now = clock.now()
            for s in shapers.values():
                for d in s.pop_due(now):
                    release(d, payloads.pop(id(d)), release_err)
        stats["unreleased_at_stop"] = sum(len(s) for s in shapers.values())
    sub.undeclare()
    summary = {**stats, "flows": flows, **_error_stats("release_error", release_err),
               **_error_stats("due_on_arrival_error", due_on_arrival_err),
               "stopped_early": stop.is_set(), **usage.report()}
    log.event("stopped", {**summary, "records": log.counts([*shaped_topics, TOPIC_EVENT])})
    log.close()
    return summary


def _error_stats(name: str, errors: list[float]) -> dict[str, float | int | None]:
    """Count, median, p99 and max of ``|errors|`` in microseconds (None when there are none)."""
    if not errors:
        return {f"{name}_count": 0, f"{name}_median_us": None, f"{name}_p99_us": None, f"{name}_max_us": None}
    err = np.abs(np.array(errors)) * 1e6
    return {f"{name}_count": int(err.size), f"{name}_median_us": float(np.median(err)),
            f"{name}_p99_us": float(np.percentile(err, 99)), f"{name}_max_us": float(err.max())}
