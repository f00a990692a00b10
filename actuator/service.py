"""The actuator as a Zenoh service: at ``t0 + (k+d)h`` apply the first copy of ``u_k`` that arrived.

The rule itself (Section III-A) lives in :mod:`actuator.deadline`; this adapter only moves bytes and
time. Copies come in on ``sdnloop/<loop>/flow/*/rx`` and are classified at once
(:meth:`Actuator.on_copy`, stamped with the model time of arrival); the main thread sleeps-and-spins
to each deadline (:meth:`sdnloop.clock.WallClock.sleep_until`), calls :meth:`Actuator.decide`, and
drives the plant by putting the applied input on ``sdnloop/<loop>/apply``. Every arrival,
application and watchdog alarm is recorded; refusals as :mod:`actuator.rejects` says (a flood is
summarised, a few records a second).
"""

from __future__ import annotations

import threading

import numpy as np
import zenoh

from actuator.deadline import Actuator, Arrival, arrival_record, decision_events, decision_record
from actuator.rejects import RejectLog
from sdnloop.log.contract import TOPIC_APPLY, TOPIC_ARRIVAL, TOPIC_REJECT
from sdnloop.log.refusals import WINDOW_S
from sdnloop.service.lifecycle import Lifecycle
from sdnloop.service.stop import StopRequested, wait_until
from sdnloop.session import control_publisher
from sdnloop.wire import apply_key, flow_of_key, flow_rx_all_key, pack_apply


def run_actuator(life: Lifecycle) -> dict:
    """Decide ``k = 0..steps-1`` at their deadlines; return a summary."""
    cfg, session, stop, sc = life.cfg, life.session, life.stop, life.cfg.scenario
    clock, log = life.begin()
    start_k = 0
    if cfg.options.join:  # a run in progress: begin with the first deadline still ahead
        start_k = Actuator.first_k_ahead(clock.now(), sc.d, sc.h)
    core = Actuator(cfg.loop, sc.m, sc.q, sc.d, sc.h, 0.0,
                    watchdog_after=cfg.options.watchdog, safe_input=cfg.options.safe_input,
                    macs=life.macs, start_k=start_k, strategy=sc.dropout_strategy)
    lock = threading.Lock()
    apply_pub = control_publisher(session, apply_key(cfg.loop))
    apply_err: list[float] = []  # wall seconds, t_applied - t_deadline

    rejects = RejectLog(window_s=WINDOW_S / cfg.time_scale)  # a wall second, in model seconds
    rejects_lock = threading.Lock()  # the callbacks of several Zenoh threads note refusals

    def record(a: Arrival) -> None:
        topic, fields = arrival_record(a)
        if not a.rejected:
            log.emit(topic, **fields)
            return
        with rejects_lock:
            written = rejects.on_reject(a, fields)
        for rec in written:
            log.emit(TOPIC_REJECT, **rec)

    def summarised(rows) -> None:
        for rec in rows:
            log.emit(TOPIC_REJECT, **rec)

    def on_copy(sample: zenoh.Sample) -> None:
        via = flow_of_key(str(sample.key_expr))  # the flow a copy travels on must be the one it names
        payload = sample.payload.to_bytes()
        with lock:  # stamped under the lock: a copy the deadline thread decided without is stamped after it
            arrival = core.on_copy(payload, clock.now(), via=via)
        record(arrival)

    sub = session.declare_subscriber(flow_rx_all_key(cfg.loop), on_copy)
    life.started([apply_pub], m=sc.m, d=sc.d, h=sc.h, authenticated=cfg.keys is not None,
                 watchdog=cfg.options.watchdog, strategy=sc.strategy)
    stopped_early = False
    try:
        for k in range(start_k, cfg.steps):
            wait_until(clock, core.deadline(k), stop)
            with lock:
                dec = core.decide(k, clock.now())
            apply_pub.put(pack_apply(cfg.loop, k, k, dec.t_deadline, dec.t_applied, dec.applied, dec.flow,
                                     dec.u, life.macs))  # drives the plant (sdnloop.app.plant_service)
            apply_err.append((dec.t_applied - dec.t_deadline) * cfg.time_scale)
            log.emit(TOPIC_APPLY, **decision_record(dec))
            for e in decision_events(dec, cfg.time_scale):
                log.event(e.kind, e.detail, t=e.t)
            with rejects_lock:
                summarised(rejects.due(dec.t_applied))
        # late copies of the last commands are still recorded until the end of the run
        wait_until(clock, cfg.end_time, stop)
    except StopRequested:
        stopped_early = True
    life.usage.mark_run_end()  # before the callback threads end with their subscribers
    sub.undeclare()
    with rejects_lock:
        summarised(rejects.close())
    err = np.abs(np.array(apply_err)) if apply_err else np.zeros(1)
    with lock:
        summary = {"decided": core.next_k, "counts": dict(core.counts), "rejections": core.rejections,
                   "apply_error_median_us": float(np.median(err) * 1e6),
                   "apply_error_p99_us": float(np.percentile(err, 99) * 1e6),
                   "apply_error_max_us": float(err.max() * 1e6),
                   "stopped_early": stopped_early}
    return life.stopped(summary, [TOPIC_APPLY, TOPIC_ARRIVAL, TOPIC_REJECT])
