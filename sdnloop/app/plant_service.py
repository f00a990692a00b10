"""The plant and its sensor as a Zenoh service: ``x_{j+1} = A_h x_j + B_h v_j`` (eq. (3)).

Theory of operation. The sensor is clock driven (Section II): at ``t0 + j h`` it samples ``x_j`` and
publishes it on ``sdnloop/<loop>/state`` (the paper's ideal sensor channel) for ``j = 0..steps+d``.
The actuator applies ``v_j = gamma_{j-d} u_{j-d}`` at the same instant ``t0 + jh`` (the deadline of
``k = j - d``, an integer number of periods) and tells the plant on ``sdnloop/<loop>/apply``; the
plant integrates it exactly (zero-order hold, :class:`sdnloop.plant.Plant`) when it takes the next
sample, one period later. So an apply has a whole period to reach the plant; one that has not
arrived by then is a fault (recorded as an ``apply_missing`` event) and the plant sees zero input,
as a real plant would with a silent actuator. Before ``j = d`` no command can have arrived:
``u_{-d} = ... = u_{-1} = 0``.

The sensor sleeps to ``t0 + jh`` without the busy-wait the actuator and the shaper use
(``run.spin``): the sample it publishes is ``x(jh)`` whenever it wakes, and the shaper counts each
copy's delay from ``kh``, not from when the copy reached it, so the sensor's wake-up lateness
(tens of microseconds) only matters once it nears ``dh``, where ``check`` attributes it
(``controller`` stage). A spin here would cost a busy-wait of ``run.spin`` per sample, more
CPU than everything else the plant does.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import zenoh

from sdnloop.discretize import discretize
from sdnloop.log.contract import TOPIC_STATE
from sdnloop.plant import Plant
from sdnloop.service.lifecycle import Lifecycle
from sdnloop.service.start import serve_t0
from sdnloop.service.stop import StopRequested, wait_until
from sdnloop.session import control_publisher
from sdnloop.wire import WireError, apply_key, pack_state, signature_failure, state_key, unpack_apply


def run_plant(life: Lifecycle) -> dict:
    """Sample, publish and integrate until ``x_{steps+d}``; return a summary."""
    cfg, session, stop, sc = life.cfg, life.session, life.stop, life.cfg.scenario
    arr = sc.arrays()
    A_h, B_h = discretize(arr["A"], arr["B"], sc.h)
    rng = np.random.default_rng([cfg.seed, 0])
    plant = Plant(A_h, B_h, arr["x0"], noise_std=sc.run.process_noise, rng=rng)
    start_delay = cfg.options.get("start_delay", sc.run.start_delay)
    t0 = cfg.t0 if cfg.t0 is not None else time.time() + start_delay
    clock, log = life.begin(t0=t0, spin=False)  # no busy-wait: see the module's docstring
    signer, verifier = life.signer, life.verifier("actuator")  # only the actuator moves the plant
    queryable = serve_t0(session, cfg.loop, t0, cfg.keys)  # for services started without --t0
    applies: dict[int, tuple[float, ...]] = {}
    lock = threading.Lock()
    faults = {"bad_apply": 0, "apply_missing": 0, "apply_late": 0}
    last_j = [0]

    def on_apply(sample: zenoh.Sample) -> None:
        try:
            loop, k, _, _, t_applied, _, _, u, sig, signed = unpack_apply(sample.payload.to_bytes(), sc.q)
        except WireError as exc:
            log.fault(faults, "bad_apply", str(exc))
            return
        if loop != cfg.loop:
            log.fault(faults, "bad_apply", f"loop {loop!r}, expected {cfg.loop!r}")
            return
        failure = signature_failure(signed, sig, verifier)
        if failure:
            log.fault(faults, "bad_apply", {"k": k, "reason": failure})
            return
        j = k + sc.d  # the interval [jh, (j+1)h) this input is held over
        if j > last:  # beyond the run: nothing would ever take it out of `applies`
            log.fault(faults, "bad_apply", {"k": k, "reason": "out_of_range"})
            return
        with lock:
            if j < last_j[0]:  # the plant already integrated past it
                log.fault(faults, "apply_late", {"k": k, "t_applied": t_applied})
                return
            applies[j] = u

    last = cfg.steps + sc.d
    pub = control_publisher(session, state_key(cfg.loop))
    sub = session.declare_subscriber(apply_key(cfg.loop), on_apply)
    life.started([pub], t0=t0, steps=cfg.steps)
    stopped_early = False
    try:
        for j in range(last + 1):
            wait_until(clock, j * sc.h, stop)
            if j > 0:
                with lock:
                    v = applies.pop(j - 1, None)
                    last_j[0] = j
                if v is None and j - 1 - sc.d >= 0:
                    log.fault(faults, "apply_missing", {"k": j - 1 - sc.d, "t": clock.now()})
                plant.step(v)
            x = [float(c) for c in plant.x]
            pub.put(pack_state(cfg.loop, j, j, j * sc.h, x, signer))
            log.emit(TOPIC_STATE, k=j, t=j * sc.h, x=x)
    except StopRequested:
        stopped_early = True
    summary = {"samples": plant.k + 1, "x_final": plant.x.tolist(), **faults,
               "stopped_early": stopped_early, "t0": t0}
    life.usage.mark_run_end()  # before the callback threads end with their subscribers
    sub.undeclare()
    summary = life.stopped(summary, [TOPIC_STATE])
    queryable.undeclare()
    return summary
