"""The start handshake: each service says it can take part with a Zenoh liveliness token, and one
wait, :func:`wait_ready`, for the ones a waiter needs.

A service declares ``sdnloop/<loop>/ready/<name>`` (:func:`ready_names`: ``record``, ``controller``,
``actuator``, ``plant``, and ``pathsim-<i>`` for each flow ``i`` a shaper serves) once it has done
everything it can do before the others (:meth:`sdnloop.service.lifecycle.Lifecycle.announce_ready`):

- the recorder, once it subscribes to the loop's log streams (early records wait in its inbox);
- the controller, the shapers and the actuator, started without ``--t0``: once their session is up,
  just before they ask the plant for ``t0``. Their cores, publishers and subscribers are bound to
  ``t0`` (a packet's signature covers the run's context), and follow within milliseconds of the
  answer: the plant's start delay covers that, and each one's ``started`` step waits for the
  subscribers it feeds until just before ``t0``. With ``--t0`` (or ``--join``): once their
  publishers and subscribers are declared;
- the plant, once it answers on the start key and subscribes to the applies: the others ask it for
  ``t0`` when its token comes (:func:`sdnloop.service.start.fetch_t0`).

The plant, started without ``--t0``, waits (``--wait-ready``, :data:`READY_WAIT_S` by default) for
the recorder, the controller, the shapers of all ``m`` flows and the actuator before it fixes
``t0 = now + run.start_delay``: a run started by hand works in whatever order and at whatever pace its
services come up. If the wait runs out it exits, naming who was not ready; the others keep asking
for ``t0`` (:func:`sdnloop.service.start.fetch_t0`), so the plant can simply be started again.
``sdnloop demo``'s launcher, the tests and the benchmarks wait for each service they start the same
way (:func:`wait_started`). Nothing here polls: the waiter subscribes to the loop's ready tokens,
with history, and sleeps in ``select`` until one comes or goes, the time is up, or a stop flag (or a
child's exit) says to give up.

Liveliness tokens are not signed (a token is a key and nothing else; the ACL of
``examples/secure`` decides who may declare which): anyone who reaches the bus can declare a fake
one. The most an outsider's fake ready token can do is make the plant fix ``t0`` before the service
it names is up: that service then finds the run started and is refused (``--join`` joins), and the
run's own rules still hold, since every packet and log batch is checked against its role's key and
the ``t0`` answer stays signed under the asker's nonce (:mod:`sdnloop.service.start`). A fake
``plant`` token only makes a service ask for ``t0`` sooner, and ask again.
"""

from __future__ import annotations

import contextlib
import os
import select
import threading
import time
from collections.abc import Iterable
from typing import Protocol

import zenoh

from sdnloop.wire import ready_all_key, ready_key

#: Wall seconds the plant waits by default for the loop's services to be ready (``--wait-ready``):
#: enough to start the others by hand after it, in any order.
READY_WAIT_S = 10.0
#: The roles the plant waits for by default (``--wait-for``); ``pathsim``: a shaper of every flow.
WAITED_ROLES = ("record", "controller", "pathsim", "actuator")
#: The roles a ready name may be made of.
ROLES = ("record", "controller", "pathsim", "actuator", "plant")


class _HasFileno(Protocol):
    def fileno(self) -> int: ...


#: What can end a wait early: a descriptor (or an object with ``fileno()``, a
#: :class:`sdnloop.service.stop.StopFlag`) that turns readable, e.g. a child's pidfd once it exits.
Waitable = int | _HasFileno


def ready_names(service: str, m: int, flows: Iterable[int] | None = None) -> list[str]:
    """The ready tokens service ``service`` declares: its name, or for a shaper ``pathsim-<i>`` for
    each flow it serves (``flows``; None: all ``m``)."""
    if service != "pathsim":
        return [service]
    return [f"pathsim-{i}" for i in (sorted(flows) if flows else range(1, m + 1))]


def loop_ready_names(roles: Iterable[str], m: int) -> list[str]:
    """The ready names of ``roles`` in a loop of ``m`` flows (``pathsim``: one per flow)."""
    return [name for role in roles for name in ready_names(role, m)]


def declare_ready(session: zenoh.Session, loop: str, names: Iterable[str]) -> list[zenoh.LivelinessToken]:
    """Declare the ready token of each of ``names``; they last until undeclared or the session ends."""
    liveliness = session.liveliness()
    return [liveliness.declare_token(ready_key(loop, name)) for name in names]


def wait_ready(session: zenoh.Session, loop: str, names: Iterable[str], timeout_s: float,
               stop: Waitable | Iterable[Waitable] | None = None) -> list[str]:
    """Wait until a ready token of every one of ``names`` is up in ``loop``, at most ``timeout_s``
    wall seconds, or until ``stop`` (one or several :data:`Waitable`) turns readable. Returns the
    names not ready (in the order given): empty when all are. Event driven: a liveliness subscriber
    with history reports the tokens already up and every one that comes or goes."""
    wanted = list(dict.fromkeys(names))
    if not wanted:
        return []
    up: set[str] = set()
    lock = threading.Lock()
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)
    closed = [False]

    def on_change(sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with lock:
            if sample.kind == zenoh.SampleKind.PUT:
                up.add(name)
            else:
                up.discard(name)
            if not closed[0]:  # wake the waiter; a full pipe is readable already
                with contextlib.suppress(BlockingIOError):
                    os.write(write_fd, b"\0")

    def missing() -> list[str]:
        with lock:
            return [n for n in wanted if n not in up]

    ends = _waitables(stop)
    sub = session.liveliness().declare_subscriber(ready_all_key(loop), on_change, history=True)
    try:
        end = time.monotonic() + timeout_s
        while missing() and (remaining := end - time.monotonic()) > 0:
            readable, _, _ = select.select([read_fd, *ends], [], [], remaining)
            if any(r != read_fd for r in readable):
                break  # stopped: say who was not ready by then
            if readable:
                os.read(read_fd, 4096)
        return missing()
    finally:
        sub.undeclare()
        with lock:  # no callback writes to the pipe once it is closed
            closed[0] = True
        os.close(read_fd)
        os.close(write_fd)


class _Process(Protocol):
    """A started process: a ``subprocess.Popen``, or a child of :mod:`sdnloop.app.forkserver`."""

    pid: int


def wait_started(session: zenoh.Session, loop: str, proc: _Process, names: Iterable[str],
                 timeout_s: float) -> list[str]:
    """:func:`wait_ready` for the service ``proc`` runs, cut short if it exits first (its pidfd
    turns readable): the names not ready; ``proc.poll()`` then tells whether it died."""
    try:
        pidfd = os.pidfd_open(proc.pid)
    except ProcessLookupError:  # it has ended, and been reaped, already
        return list(names)
    try:
        return wait_ready(session, loop, names, timeout_s, stop=pidfd)
    finally:
        os.close(pidfd)


def _waitables(stop: Waitable | Iterable[Waitable] | None) -> list[Waitable]:
    if stop is None:
        return []
    if isinstance(stop, int) or hasattr(stop, "fileno"):
        return [stop]  # type: ignore[list-item]
    return list(stop)  # type: ignore[arg-type]
