"""The plant and its sensor as a Zenoh service: ``x_{j+1} = A_h x_j + B_h v_j`` (eq. (3)).

Theory of operation. The sensor is clock driven (Section II): at ``t0 + j h`` it samples ``x_j`` and
publishes it on ``sdnloop/<loop>/state`` (the paper's ideal sensor channel) for ``j = 0..steps+d``.
The actuator applies ``v_j = gamma_{j-d} u_{j-d}`` at the same instant ``t0 + jh`` (the deadline of
``k = j - d``, an integer number of periods) and tells the plant on ``sdnloop/<loop>/apply``; the
plant integrates it exactly (zero-order hold, :class:`sdnloop.plant.Plant`) as soon as it is in,
and packs and signs the next sample ``x_{j+1}`` then, so that at ``t0 + (j+1) h`` only the put is
left (a signing costs about 100 us in a service that slept between samples, and it would sit on the
path of every copy of ``u_{j+1}``). An apply has a whole period to reach the plant: one that has
not arrived by the next sampling instant is a fault (recorded as an ``apply_missing`` event) and the
plant integrates zero input, as a real plant would with a silent actuator; one that comes after
that is late (``apply_late``) and changes nothing. Before ``j = d`` no command can have arrived:
``u_{-d} = ... = u_{-1} = 0``, so those periods are integrated at the start.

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
    applies: dict[int, tuple[float, ...]] = {}  # interval j -> the input held over [jh, (j+1)h)
    ready: dict[int, tuple[bytes, list[float]]] = {}  # j -> (x_j packed and signed, x_j): due at jh
    lock = threading.Lock()
    faults = {"bad_apply": 0, "apply_missing": 0, "apply_late": 0}
    next_interval = [0]  # the first period not integrated yet: an apply for an earlier one is late
    last = cfg.steps + sc.d

    def prepare(j: int, x) -> None:
        xs = [float(c) for c in x]
        ready[j] = (pack_state(cfg.loop, j, j, j * sc.h, xs, signer), xs)

    def integrate(v) -> None:
        """Hold ``v`` over the next period and prepare the sample after it (under ``lock``)."""
        plant.step(v)
        next_interval[0] += 1
        prepare(next_interval[0], plant.x)

    def integrate_known() -> None:
        """Every period whose input is known, in order (under ``lock``)."""
        while next_interval[0] < last and (next_interval[0] < sc.d or next_interval[0] in applies):
            integrate(applies.pop(next_interval[0], None))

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
        if j >= last:  # beyond the run: no sample after it is taken
            log.fault(faults, "bad_apply", {"k": k, "reason": "out_of_range"})
            return
        with lock:
            if j < next_interval[0]:  # the plant already integrated past it
                log.fault(faults, "apply_late", {"k": k, "t_applied": t_applied})
                return
            applies[j] = u
            integrate_known()

    with lock:  # before any apply can come in
        prepare(0, plant.x)
        published = (0, ready[0][1])  # (samples published, the last one's x): x_0 until one is
        integrate_known()  # the periods before any command can have come
    pub = control_publisher(session, state_key(cfg.loop))
    sub = session.declare_subscriber(apply_key(cfg.loop), on_apply)
    life.started([pub], t0=t0, steps=cfg.steps)
    stopped_early = False
    try:
        for j in range(last + 1):
            wait_until(clock, j * sc.h, stop)
            with lock:
                missing = j > 0 and next_interval[0] == j - 1  # the input for [(j-1)h, jh) is not in
                if missing:
                    integrate(None)
                    integrate_known()  # an apply for a later period may have come first
                payload, x = ready.pop(j)
            pub.put(payload)
            if missing:
                log.fault(faults, "apply_missing", {"k": j - 1 - sc.d, "t": clock.now()})
            log.emit(TOPIC_STATE, k=j, t=j * sc.h, x=x)
            published = (j + 1, x)
    except StopRequested:
        stopped_early = True
    summary = {"samples": published[0], "x_final": published[1], **faults,
               "stopped_early": stopped_early, "t0": t0}
    life.usage.mark_run_end()  # before the callback threads end with their subscribers
    sub.undeclare()
    summary = life.stopped(summary, [TOPIC_STATE])
    queryable.undeclare()
    return summary
