"""The decision-maker as a Zenoh service: ``u_k = K xhat_{k+d|k-1}``, replicated over ``m`` flows.

Section II: "at the beginning of each time slot kh, the designed control signal with a time stamp
is replicated and simultaneously transmitted to the actuator via distinct routing paths". On each
sample ``x_k`` (``sdnloop/<loop>/state``) the service runs :class:`controller.policy.PredictorPolicy`
(Lemma 1, eqs. (8)-(9)), stamps one send time ``t_send`` and puts copy ``i`` on
``sdnloop/<loop>/flow/<i>/tx``: one binary packet each (:func:`sdnloop.wire.pack_command`), signed
with the controller's Ed25519 key in the same call when keys are configured. The gain comes from
the design core at the dropout rate of the scenario's flows, or is given (``--K``), or designed for
another rate (``--design-p``).
"""

from __future__ import annotations

import threading
import time

import zenoh

from controller.design.loop_design import LoopDesign, design_loop
from controller.policy import PredictorPolicy
from sdnloop.log.contract import TOPIC_COMMAND
from sdnloop.service.config import LiveConfig
from sdnloop.service.lifecycle import Lifecycle
from sdnloop.session import control_publisher
from sdnloop.wire import WireError, flow_tx_key, pack_copies, signature_failure, state_key, unpack_state


def gain_for(cfg: LiveConfig) -> LoopDesign:
    """The loop's design (:func:`controller.design.loop_design.design_loop`) with the ``--K`` /
    ``--design-p`` override; :class:`InputError` when the scenario is not stabilizable and nothing
    overrides."""
    des = design_loop(cfg.scenario, K=cfg.options.get("K"), design_p=cfg.options.get("design_p"))
    des.require_gain()
    return des


def run_controller(life: Lifecycle) -> dict:
    """Answer every sample ``k < steps`` with ``m`` copies of ``u_k``; return a summary."""
    cfg, session, stop, sc = life.cfg, life.session, life.stop, life.cfg.scenario
    law = gain_for(cfg)
    K = law.require_gain()
    policy = PredictorPolicy(law.A_h, law.B_h, K, law.p_model, law.d)
    clock, log = life.begin()
    signer, verifier = life.signer, life.verifier("plant")  # only the plant's samples count
    pubs = [control_publisher(session, flow_tx_key(cfg.loop, i)) for i in range(1, sc.m + 1)]
    lock = threading.Lock()
    done = threading.Event()
    stats = {"commands": 0, "copies": 0, "bad_state": 0, "out_of_order": 0}
    seq = [0]

    def on_state(sample: zenoh.Sample) -> None:
        try:
            loop, k, _, _, x, sig, signed = unpack_state(sample.payload.to_bytes(), sc.n)
        except WireError as exc:
            log.fault(stats, "bad_state", str(exc))
            return
        failure = signature_failure(signed, sig, verifier)
        if failure:
            log.fault(stats, "bad_state", {"k": k, "reason": failure})
            return
        if loop != cfg.loop or k >= cfg.steps:
            # not answered: x_steps .. x_{steps+d} are the plant's last samples, for the record. Nor
            # does it end the run here: a forged sample with a huge k would stop the controller; the
            # answer to k = steps - 1, or the end of the run by the clock, ends it.
            return
        with lock:
            try:
                u, xhat = policy.on_state(k, x)
            except ValueError as exc:  # a sample older than one already answered
                log.fault(stats, "out_of_order", str(exc))
                return
            t_send = clock.now()
            u_list = u.tolist()
            try:  # the m copies share one signature: one signing per command
                payloads = pack_copies(cfg.loop, k, range(1, len(pubs) + 1), seq[0], t_send, u_list, signer)
            except WireError as exc:  # u is not finite: the loop has diverged beyond floats
                log.event("non_finite_command", {"k": k, "error": str(exc)})
                return
            for pub, payload in zip(pubs, payloads, strict=True):
                pub.put(payload)
            seq[0] += 1  # one number per command, carried by each of its copies
            stats["commands"] += 1
            stats["copies"] += len(pubs)
        log.emit(TOPIC_COMMAND, k=k, t_send=t_send, u=u_list, x_hat=xhat.tolist())
        if k == cfg.steps - 1:
            done.set()

    sub = session.declare_subscriber(state_key(cfg.loop), on_state)
    life.started(pubs, K=K.tolist(), p_model=law.p_model, gain=law.gain_source)
    # wait for the last sample (or the end of the run if samples stop coming), stoppable
    end_wall = clock.wall_of(cfg.end_time)
    while not done.is_set() and not stop.is_set() and time.time() < end_wall:
        stop.wait(0.05)
    life.usage.mark_run_end()  # before the callback threads end with their subscribers
    sub.undeclare()
    with lock:
        summary = {**stats, "K": K.tolist(), "p_model": law.p_model, "stopped_early": not done.is_set()}
    return life.stopped(summary, [TOPIC_COMMAND])
