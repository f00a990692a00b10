"""Agreeing on the run's ``t0``: the plant announces it, the others learn it; late starts refused.

The paper's timing (Section III-A) is a common time base: samples at ``kh``, deadlines at
``kh + dh``. Every service therefore maps model time through the same ``t0`` (the wall instant of
model time 0, Unix seconds; see :mod:`sdnloop.clock`). It is given (``--t0``), or the plant (the
clock-driven sensor, which chooses ``t0`` once the loop's services are ready, see
:mod:`sdnloop.service.ready`) makes it known:

- authenticated, in its key announcement (:mod:`sdnloop.wire.run_keys`), signed once by the plant's
  identity for that ``t0`` and the run id it drew, and answered to every query without another
  signing: a flood of queries costs the plant a reply each, not a signature, so nobody's ``t0``
  waits on a budget. A service takes the first plant announcement whose ``t0`` it may run from
  (:func:`t0_acceptable`: not begun, or still running when it joins), so one replayed from an
  earlier run is refused;
- without authentication, as an unsigned start answer on ``sdnloop/<loop>/start``.
"""

from __future__ import annotations

import time
from typing import NoReturn

import zenoh

from sdnloop.clock import WallClock
from sdnloop.errors import InputError, SdnloopError
from sdnloop.service.key_exchange import KeyExchange
from sdnloop.service.ready import wait_ready
from sdnloop.service.stop import StopFlag, StopRequested
from sdnloop.wire import WireError, pack_start, start_key, unpack_start

#: Wall seconds a service waits for the plant's ``t0`` before it gives up.
T0_TIMEOUT_S = 60.0


def t0_acceptable(t0: float, *, joining: bool, run_wall_s: float, slack_s: float) -> bool:
    """Whether a service may run from wall instant ``t0``: not begun more than ``slack_s`` ago, or,
    joining, a run of ``run_wall_s`` wall seconds that is not over."""
    now = time.time()
    return t0 + run_wall_s > now if joining else t0 - now > -slack_s


def serve_t0(session: zenoh.Session, loop: str, t0: float) -> zenoh.Queryable:
    """Answer queries on the start key with the run's ``t0``, unsigned (a run without
    authentication; with it, the plant's key announcement carries ``t0``)."""
    answer = pack_start(loop, t0)

    def reply(query: zenoh.Query) -> None:
        query.reply(query.key_expr, answer)

    return session.declare_queryable(start_key(loop), reply)


def fetch_t0(session: zenoh.Session, loop: str, stop: StopFlag, timeout_s: float = T0_TIMEOUT_S) -> float:
    """Ask the start key for the run's ``t0``, once the plant's ready token is up, until an answer
    for ``loop`` comes (a run without authentication), bounded by ``timeout_s``."""
    end = time.monotonic() + timeout_s
    refused = 0
    while time.monotonic() < end and not stop.is_set():
        # the plant declares its token once it answers: wait for that, not in a loop of queries
        if wait_ready(session, loop, ["plant"], end - time.monotonic(), stop):
            break  # the time is up, or stopped
        for reply in session.get(start_key(loop), timeout=1.0, target=zenoh.QueryTarget.ALL,
                                 consolidation=zenoh.ConsolidationMode.NONE):
            if reply.ok is None:
                continue
            try:
                (got_loop, t0), _, _ = unpack_start(reply.ok.payload.to_bytes())
            except WireError:
                refused += 1
                continue
            if got_loop == loop:
                return t0
            refused += 1
        stop.wait(0.1)  # a token but no answer (a fake token, or a plant that left)
    _give_up(loop, stop, timeout_s, f" ({refused} answers were not a start answer for this loop)"
             if refused else "")


def t0_from_plant(exchange: KeyExchange, stop: StopFlag, timeout_s: float = T0_TIMEOUT_S) -> float:
    """The run's ``t0`` from the plant's key announcement, taken by ``exchange``'s keys (which ask
    until it comes, at most ``timeout_s``)."""
    exchange.wait_for_plant(timeout_s, stop)
    t0 = exchange.keys.t0
    if t0 is None:
        refused = sum(exchange.keys.refused.values())
        _give_up(exchange.keys.loop, stop, timeout_s,
                 f" ({refused} announcements were refused: {exchange.keys.refused})" if refused else "")
    return t0


def _give_up(loop: str, stop: StopFlag, timeout_s: float, why: str) -> NoReturn:
    if stop.is_set():
        raise StopRequested("stop requested")
    raise InputError(f"--t0: not given and no plant made it known for loop {loop!r} within "
                     f"{timeout_s:g} s{why}")


def check_not_started(clock: WallClock, service: str, slack_s: float = 0.0) -> None:
    """Refuse to join a run whose ``t0`` has passed: its first deadlines are already missed."""
    late_s = clock.now() * clock.time_scale
    if late_s > slack_s:
        raise SdnloopError(f"{service}: the run started {late_s:.3f} s ago (t0={clock.t0_wall:.3f}); "
                           "start the services before t0 (a later --t0, or a larger run.start_delay)")
