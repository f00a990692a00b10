"""Agreeing on the run's ``t0``: the plant answers on the start key, the others ask; late starts refused.

The paper's timing (Section III-A) is a common time base: samples at ``kh``, deadlines at
``kh + dh``. Every service therefore maps model time through the same ``t0`` (the wall instant of
model time 0, Unix seconds; see :mod:`sdnloop.clock`). It is given (``--t0``), or a service asks the
plant (the clock-driven sensor, which chooses ``t0`` once the loop's services are ready, see
:mod:`sdnloop.service.ready`) on the start key ``sdnloop/<loop>/start`` when the plant's ready token
says it answers there.
"""

from __future__ import annotations

import collections
import os
import time

import zenoh

from sdnloop.clock import WallClock
from sdnloop.errors import InputError, SdnloopError
from sdnloop.service.ready import wait_ready
from sdnloop.service.stop import StopFlag, StopRequested
from sdnloop.wire import (
    KeyMaterial,
    WireError,
    pack_start,
    signature_failure,
    start_context,
    start_key,
    unpack_start,
)

#: Signed start answers the plant gives per second at most (each costs it a signing).
START_ANSWERS_PER_S = 50


def serve_t0(session: zenoh.Session, loop: str, t0: float,
             keys: KeyMaterial | None = None) -> zenoh.Queryable:
    """Answer queries on the start key with the run's ``t0``, signed by the plant's identity under
    the query's nonce (its payload, up to 64 bytes) when ``keys`` are given (the plant does this):
    an answer recorded earlier does not verify for a new query."""
    identity = keys.identity if keys is not None else None
    unsigned = pack_start(loop, t0)
    answered: collections.deque[float] = collections.deque()  # when the last signed answers went out

    def reply(query: zenoh.Query) -> None:
        if identity is None:
            query.reply(query.key_expr, unsigned)
            return
        nonce = query.payload.to_bytes() if query.payload is not None else b""
        if not 16 <= len(nonce) <= 64:
            return  # not a query of ours: a signed answer needs the asker's fresh nonce
        # each signed answer costs the plant's process a signing: a flood of queries is answered at
        # START_ANSWERS_PER_S at most (a service asks once a second until it has t0)
        now = time.monotonic()
        while answered and now - answered[0] > 1.0:
            answered.popleft()
        if len(answered) >= START_ANSWERS_PER_S:
            return
        answered.append(now)
        query.reply(query.key_expr, pack_start(loop, t0, identity.signer(start_context(loop, nonce))))

    return session.declare_queryable(start_key(loop), reply)


def fetch_t0(session: zenoh.Session, loop: str, stop: StopFlag, keys: KeyMaterial | None = None,
             timeout_s: float = 60.0) -> float:
    """Ask the start key for the run's ``t0``, once the plant's ready token is up, until an answer
    for ``loop`` carries the plant's signature over this query's fresh nonce (any answer for
    ``loop`` when ``keys`` is None), bounded by ``timeout_s``. An answer that does not verify is
    ignored: anyone who reaches the bus can answer a query, and replay one they saw."""
    end = time.monotonic() + timeout_s
    refused = 0
    while time.monotonic() < end and not stop.is_set():
        # the plant declares its token once it answers: wait for that, not in a loop of queries
        if wait_ready(session, loop, ["plant"], end - time.monotonic(), stop):
            break  # the time is up, or stopped
        nonce = os.urandom(16)
        verifier = keys.keyring.verifier("plant", start_context(loop, nonce)) if keys is not None else None
        # every queryable on the key, every reply: with Zenoh's defaults one nearest queryable answers
        # and replies on one key are consolidated, so an impostor's answer could hide the plant's
        for reply in session.get(start_key(loop), timeout=1.0, target=zenoh.QueryTarget.ALL,
                                 consolidation=zenoh.ConsolidationMode.NONE, payload=nonce):
            if reply.ok is None:
                continue
            try:
                (got_loop, t0), sig, signed = unpack_start(reply.ok.payload.to_bytes())
            except WireError:
                refused += 1
                continue
            if got_loop != loop or signature_failure(signed, sig, verifier):
                refused += 1
                continue
            return t0
        stop.wait(0.1)  # a token but no answer that verified (a fake token, or a plant that left)
    if stop.is_set():
        raise StopRequested("stop requested")
    why = f" ({refused} answers were not a signed start answer for this loop)" if refused else ""
    raise InputError(f"--t0: not given and no plant answered on {start_key(loop)} "
                     f"within {timeout_s:g} s{why}")


def check_not_started(clock: WallClock, service: str, slack_s: float = 0.0) -> None:
    """Refuse to join a run whose ``t0`` has passed: its first deadlines are already missed."""
    late_s = clock.now() * clock.time_scale
    if late_s > slack_s:
        raise SdnloopError(f"{service}: the run started {late_s:.3f} s ago (t0={clock.t0_wall:.3f}); "
                           "start the services before t0 (a later --t0, or a larger run.start_delay)")
