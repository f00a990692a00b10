"""The plant and its sensor as a Zenoh service: ``x_{j+1} = A_h x_j + B_h v_j`` (eq. (3)).

The plant writes the run's ``/run/meta``, the first record of its signed log stream. Without
``--t0`` it also fixes the run's ``t0``: it waits for the loop's services to be ready
(:mod:`sdnloop.service.ready`), then picks ``t0 = now + run.start_delay`` and answers the others on
the start key.

Theory of operation. The sensor is clock driven (Section II): at ``t0 + j h`` it samples ``x_j`` and
publishes it on ``sdnloop/<loop>/state`` (the paper's ideal sensor channel) for ``j = 0..steps+d``.
The actuator applies ``v_j = gamma_{j-d} u_{j-d}`` at the same instant ``t0 + jh`` and tells the
plant on ``sdnloop/<loop>/apply``. The rules (which interval an apply is for, refused, late or
missing applies, exact integration in order, the next sample packed as soon as its
input is in) live in :mod:`sdnloop.plant_core`; this adapter only moves bytes and time: it feeds
the core each apply with its arrival time and each sampling instant, and carries out the effects
it returns (put a sample, record it, record a fault, sleep to the next instant).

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

import zenoh

from sdnloop.discretize import discretize
from sdnloop.errors import SdnloopError
from sdnloop.log.contract import TOPIC_META, TOPIC_STATE, make_meta
from sdnloop.plant import Plant, noise_generator
from sdnloop.plant_core import Effect, Fault, PlantCore, PublishSample, RecordSample, Wake
from sdnloop.service.lifecycle import Lifecycle
from sdnloop.service.ready import READY_WAIT_S, WAITED_ROLES, loop_ready_names, wait_ready
from sdnloop.service.start import serve_t0
from sdnloop.service.stop import StopRequested, wait_until
from sdnloop.session import control_publisher
from sdnloop.wire import apply_key, state_key


def _wait_for_loop(life: Lifecycle) -> None:
    """Wait (``--wait-ready``) for the ready tokens of the roles in ``--wait-for`` (by default the
    recorder, the controller, the shapers of all flows and the actuator). On a timeout the plant
    names the missing ones and exits (:class:`SdnloopError`: one line on stderr) rather than run a
    loop with a hole in it; the services that are up keep asking for ``t0``, so starting the plant
    again finishes the start."""
    cfg = life.cfg
    opts = cfg.options
    wait_s = opts.wait_ready if opts.wait_ready is not None else READY_WAIT_S
    names = loop_ready_names(opts.wait_for if opts.wait_for is not None else WAITED_ROLES, cfg.scenario.m)
    if not wait_s or not names:
        return
    not_ready = wait_ready(life.session, cfg.loop, names, wait_s, life.stop)
    if life.stop.is_set():
        raise StopRequested("stop requested")
    if not_ready:
        raise SdnloopError(f"not ready within {wait_s:g} s: {', '.join(not_ready)} (start them, then the "
                           "plant again; --wait-ready S waits longer, --wait-for LIST names fewer)")


def run_plant(life: Lifecycle) -> dict:
    """Sample, publish and integrate until ``x_{steps+d}``; return a summary."""
    cfg, session, stop, sc = life.cfg, life.session, life.stop, life.cfg.scenario
    arr = sc.arrays()
    A_h, B_h = discretize(arr["A"], arr["B"], sc.h)
    rng = noise_generator(cfg.seed)
    plant = Plant(A_h, B_h, arr["x0"], noise_std=sc.run.process_noise, rng=rng)
    if cfg.t0 is not None:
        t0 = cfg.t0
    else:  # the loop's services first: a run started by hand works in any order, at any pace
        _wait_for_loop(life)
        delay = cfg.options.start_delay
        t0 = time.time() + (delay if delay is not None else sc.run.start_delay)
    clock, log = life.begin(t0=t0, spin=False)  # no busy-wait: see the module's docstring
    # the run's meta, first in the plant's signed stream: the plant fixes t0, so it says what the run is
    meta = make_meta(sc, loop=cfg.loop, seed=cfg.seed, t0=t0, time_scale=cfg.time_scale,
                     options={"steps": cfg.steps, "strategy": sc.strategy},  # what a dropout applied
                     authenticated=cfg.keys is not None, run_id=life.run_id)
    log.emit(TOPIC_META, **meta.model_dump(mode="json", exclude={"seq"}))
    # for services started without --t0 (authenticated, they learn it from its key announcement)
    queryable = serve_t0(session, cfg.loop, t0) if cfg.keys is None else None
    # before any apply can come in: the core integrates the periods before d at once
    core = PlantCore(cfg.loop, plant, sc.d, sc.h, cfg.steps, macs=life.macs)
    lock = threading.Lock()  # the core is fed from the apply callbacks and the sampling loop
    pub = control_publisher(session, state_key(cfg.loop))

    def carry_out(effects: list[Effect]) -> Wake | None:
        """Do what the core asked, in order; the next wake-up, or None once done."""
        wake = None
        for e in effects:
            if isinstance(e, PublishSample):
                pub.put(e.payload)
            elif isinstance(e, Fault):
                log.event(e.kind, e.detail, t=e.t)
            elif isinstance(e, RecordSample):
                log.emit(TOPIC_STATE, k=e.j, t=e.t, x=e.x)
            elif isinstance(e, Wake):
                wake = e
        return wake

    def on_apply(sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        with lock:  # stamped under the lock: an apply the clock thread integrated without is stamped after it
            effects = core.on_apply(payload, clock.now())
        carry_out(effects)

    sub = session.declare_subscriber(apply_key(cfg.loop), on_apply)
    life.started([pub], t0=t0, steps=cfg.steps)
    stopped_early = False
    wake: Wake | None = core.next_wake
    try:
        while wake is not None:
            wait_until(clock, wake.t, stop)
            with lock:
                effects = core.on_tick(wake.j, clock.now())
            wake = carry_out(effects)
    except StopRequested:
        stopped_early = True
    with lock:
        summary = {"samples": core.next_j, "x_final": core.x_published, **core.counts,
                   "stopped_early": stopped_early, "t0": t0}
    life.usage.mark_run_end()  # before the callback threads end with their subscribers
    sub.undeclare()
    summary = life.stopped(summary, [TOPIC_STATE])
    if queryable is not None:
        queryable.undeclare()
    return summary
