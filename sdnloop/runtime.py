"""What every live service of the loop shares: its log stream, the run's ``t0``, stopping.

The paper's timing (Section III-A) is a common time base: samples at ``kh``, deadlines at
``kh + dh``. Every service therefore maps model time through the same ``t0`` (the wall instant of
model time 0, Unix seconds; see :mod:`sdnloop.clock`). The launcher passes ``--t0`` to each process;
a service started by hand without it asks the plant (the clock-driven sensor, which chooses ``t0``)
on the start key ``sdnloop/<loop>/start``.

Logging: a service never writes files. :class:`ServiceLog` numbers its records per topic (from 0,
as :class:`sdnloop.log.contract.Sequencer` does) and puts them, each in its envelope, one envelope per line,
on ``sdnloop/<loop>/log/<source>`` with ``CongestionControl.BLOCK``; the recorder writes them into
the run's one MCAP file. A service ends with a ``stopped`` event carrying its record counts, so the
recorder knows when it has everything.
"""

from __future__ import annotations

import collections
import contextlib
import faulthandler
import json
import os
import queue
import resource
import select
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import zenoh

from sdnloop.clock import WallClock
from sdnloop.errors import InputError, SdnloopError
from sdnloop.log.contract import TOPIC_EVENT
from sdnloop.realtime import background_priority
from sdnloop.scenario import Scenario
from sdnloop.wire import (
    KeyMaterial,
    Signer,
    WireError,
    log_key,
    pack_log,
    pack_start,
    signature_failure,
    start_context,
    start_key,
    unpack_start,
)

#: Most log records in one Zenoh message. A log message is JSON Lines: one envelope
#: (sdnloop.log.contract.LogEnvelope) per line; batching keeps the message rate low under load.
MAX_BATCH = 1024
#: Most bytes of records in one log batch (far below sdnloop.wire.MAX_LOG_BYTES).
BATCH_BYTES = 1 << 20
#: Signed start answers the plant gives per second at most (each costs it a signing).
START_ANSWERS_PER_S = 50
#: Most bytes of log batches a service keeps while no recorder listens (about 300 000 records);
#: they go out, oldest first, when a recorder comes. What does not fit is counted, not kept.
HOLD_BYTES = 64 << 20
#: Records the log thread encodes between two offers of the GIL: a batch of a fast loop holds
#: hundreds, and encoding them in one go would keep the control path's threads waiting.
YIELD_EVERY = 16
#: One compact encoder for every envelope (json.dumps with options builds a new one per call).
_ENCODE = json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode
LOG_NICE = 10  # nice value of the log threads and the recorder (0 = the loop's own)


@dataclass
class LiveConfig:
    """One service's view of the run: scenario, loop id, length, time base, seed, options."""

    scenario: Scenario
    loop: str
    steps: int
    time_scale: float
    seed: int
    t0: float | None = None  # wall instant of model time 0; None: agree on the start key
    keys: KeyMaterial | None = None  # this service's identity and the keyring; None: authentication off
    options: dict[str, Any] = field(default_factory=dict)

    def clock(self, t0: float, *, spin: bool = True) -> WallClock:
        """The run's time base from ``t0``, busy-waiting ``run.spin`` before each deadline (none
        with ``spin=False``: a service whose wake-up lateness moves nothing the rules judge)."""
        realtime = (self.options.get("realtime") or {}).get("policy") == "fifo"
        return WallClock(t0, self.time_scale, spin_s=self.scenario.run.spin if spin else 0.0,
                         spin_yields=realtime)

    def service_log(self, session: zenoh.Session, source: str, clock: WallClock,
                    signer: Signer | None = None) -> ServiceLog:
        """The log stream of service ``source``, sent in batches of ``run.log_batch``, each signed
        with ``signer`` (the service's identity under the run's context) when given."""
        return ServiceLog(session, self.loop, source, clock, batch_s=self.scenario.run.log_batch,
                          signer=signer)

    @property
    def end_time(self) -> float:
        """Model time after which no service has anything left to do: one period after the last
        sample ``x_{steps+d}`` (the effect of the last command ``u_{steps-1}``)."""
        return (self.steps + self.scenario.d + 1) * self.scenario.h


class StopRequested(SdnloopError):
    """SIGINT or SIGTERM arrived while a service was waiting."""


class ServiceLog:
    """One service's log records, numbered and published to the recorder (thread-safe).

    :meth:`emit` only stamps the record's log time and queues it; one worker thread validates,
    numbers and publishes, one message per ``batch_s`` (``run.log_batch``): every message costs each
    process on its way a wake-up, which on a busy machine costs far more than the records in it, and
    a service killed by SIGKILL loses at most its last ``batch_s`` of records. So the control path
    never waits on logging: a slow recorder makes the BLOCK publisher wait in the worker, not in a
    deadline loop or a Zenoh callback. :meth:`close` drains the queue.
    """

    def __init__(self, session: zenoh.Session, loop: str, source: str,
                 clock: WallClock | None = None, *, batch_s: float, signer: Signer | None = None) -> None:
        self.loop = loop
        self.source = source
        self.signer = signer
        self.batches = 0  # numbered from 0: the recorder refuses a batch number it has seen
        self.clock = clock
        self.batch_s = batch_s
        self._closing = threading.Event()
        self._next_seq: dict[str, int] = {}
        self._emitted: dict[str, int] = {}
        self.invalid = 0
        self._lock = threading.Lock()
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._held: collections.deque[bytes] = collections.deque()  # batches no recorder has heard yet
        self._held_bytes = 0
        self.dropped_batches = 0  # did not fit in HOLD_BYTES while no recorder listened
        self._pub = session.declare_publisher(log_key(loop, source),
                                              congestion_control=zenoh.CongestionControl.BLOCK,
                                              reliability=zenoh.Reliability.RELIABLE,
                                              priority=zenoh.Priority.DATA)
        self._worker = threading.Thread(target=self._run, name=f"log-{source}", daemon=True)
        self._worker.start()

    def emit(self, topic: str, log_time_ns: int | None = None, **fields: Any) -> None:
        """Queue the record for ``topic`` with its log time (now unless given)."""
        t_ns = time.time_ns() if log_time_ns is None else log_time_ns
        with self._lock:
            self._emitted[topic] = self._emitted.get(topic, 0) + 1
            self._queue.put((topic, t_ns, fields))

    def _run(self) -> None:
        background_priority(LOG_NICE)  # off the control path: the loop's threads go first
        done = False
        while not done:
            batch = [self._queue.get()]
            while len(batch) < MAX_BATCH:  # whatever else is queued goes in the same message
                try:
                    batch.append(self._queue.get_nowait())
                except queue.Empty:
                    break
            lines = []
            for i, item in enumerate(batch):
                if i % YIELD_EVERY == YIELD_EVERY - 1:
                    time.sleep(0)  # let a waiting callback or deadline thread have the GIL
                if item is None:
                    done = True
                    continue
                topic, t_ns, fields = item
                try:
                    lines.append(self._envelope(topic, t_ns, fields))
                except (TypeError, ValueError) as exc:  # a bug, not an input error: say so, keep going
                    self.invalid += 1
                    print(f"sdnloop {self.source}: log record on {topic} dropped: {exc}", file=sys.stderr)
            self._publish(lines)
            if self._held:
                self._send(None)  # a recorder may have come: what waited goes out
            if not done and len(batch) < MAX_BATCH:
                # Let records gather: one message per batch_s instead of one per record, so this
                # thread, the recorder and the router wake up rarely; close() cuts the wait short.
                self._closing.wait(self.batch_s)

    def _publish(self, lines: list[bytes]) -> None:
        """One signed batch per at most BATCH_BYTES of records."""
        chunk: list[bytes] = []
        size = 0
        for line in [*lines, None]:
            if line is None or (chunk and size + len(line) > BATCH_BYTES):
                if chunk:
                    self._send(pack_log(self.loop, self.batches, b"\n".join(chunk), self.signer))
                    self.batches += 1
                chunk, size = [], 0
            if line is not None:
                chunk.append(line)
                size += len(line) + 1

    def _send(self, payload: bytes | None) -> None:
        """Publish ``payload`` if a recorder listens, after everything held for it; else hold it.

        A put with no subscriber is dropped by Zenoh, reliable or not, so a service started before
        its recorder, or running while the recorder is restarted, keeps its batches (up to
        HOLD_BYTES) until one listens. Batches keep their numbers, so the recorder sees them in
        order. What a recorder that is dying but not yet gone (its session still matched) misses
        is lost: docs/log-format.md states the bound."""
        if not self.recorder_listening:
            if payload is not None:
                if self._held_bytes + len(payload) <= HOLD_BYTES:
                    self._held.append(payload)
                    self._held_bytes += len(payload)
                else:
                    self.dropped_batches += 1
            return
        while self._held:
            held = self._held.popleft()
            self._held_bytes -= len(held)
            self._pub.put(held)
        if payload is not None:
            self._pub.put(payload)

    @property
    def recorder_listening(self) -> bool:
        """Whether a recorder subscribes to this stream now."""
        return self._pub.matching_status.matching

    @property
    def unsent_batches(self) -> int:
        """Batches no recorder received: still held at the end, or dropped for want of room."""
        return len(self._held) + self.dropped_batches

    def _envelope(self, topic: str, t_ns: int, fields: dict[str, Any]) -> bytes:
        """The record's :class:`~sdnloop.log.contract.LogEnvelope` as JSON, numbered.

        Built with the stdlib JSON encoder rather than the pydantic models (four times faster, and it
        runs for every record of the run); the recorder validates each envelope against the
        contract (:func:`~sdnloop.log.contract.decode_envelope`), so a malformed one cannot reach
        the log. NaN or infinity raises here.
        """
        seq = self._next_seq.get(topic, 0)
        text = _ENCODE({"topic": topic, "log_time_ns": t_ns, "publish_time_ns": t_ns,
                        "record": {"seq": seq, **fields}})
        self._next_seq[topic] = seq + 1  # used up only by a record that could be encoded
        return text.encode("utf-8")

    def close(self, timeout_s: float = 30.0) -> bool:
        """Publish everything queued (at most ``timeout_s``); True if the queue was drained."""
        self._queue.put(None)
        self._closing.set()
        self._worker.join(timeout_s)
        return not self._worker.is_alive()

    def event(self, kind: str, detail: str | dict = "", t: float | None = None) -> None:
        if isinstance(detail, dict):
            detail = json.dumps(detail, sort_keys=True, allow_nan=False, default=float)
        if t is None:
            t = self.clock.now() if self.clock is not None else 0.0
        self.emit(TOPIC_EVENT, kind=kind, detail=f"{self.source}: {detail}" if detail else self.source, t=t)

    def counts(self, topics: list[str]) -> dict[str, int]:
        """Records emitted so far per topic (what the recorder should end up with)."""
        with self._lock:
            return {t: self._emitted.get(t, 0) for t in topics}

    def wait_for_recorder(self, timeout_s: float, stop: StopFlag, others: list | None = None) -> bool:
        """Wait until a recorder subscribes to this stream (so early records are not lost) and every
        publisher in ``others`` has a subscriber (the next service of the loop is there); False if
        ``timeout_s`` passed first, which is recorded as a ``not_connected`` event."""
        pubs = [self._pub, *(others or [])]
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and not stop.is_set():
            if all(p.matching_status.matching for p in pubs):
                return True
            stop.wait(0.01)
        missing = [str(p.key_expr) for p in pubs if not p.matching_status.matching]
        if missing and not stop.is_set():
            self.event("not_connected", {"no_subscriber_yet": missing})
        return not missing


def startup_budget(t0: float, cfg: LiveConfig) -> float:
    """Wall seconds a service may spend connecting before it must be ready: until shortly before
    ``t0``, or (joining a run in progress) two seconds."""
    return 2.0 if cfg.options.get("join") else t0 - time.time() - 0.2


def log_source(name: str, cfg: LiveConfig) -> str:
    """The name a service's records carry. A service joining a run in progress (a restart) gets its
    own, ``name-<pid>``, so its records, numbered from 0 again, do not collide with its predecessor's."""
    return f"{name}-{os.getpid()}" if cfg.options.get("join") else name


def role_of_source(source: str) -> str:
    """The service role a log source speaks for: its name up to the first ``-`` (a joining
    service's ``-<pid>``, :func:`log_source`; pathsim's ``-1-3`` for the flows it serves); the
    recorder accepts a source's batches only under that role's key."""
    return source.split("-", 1)[0]


class StopFlag:
    """Set by SIGINT/SIGTERM; the services check it between steps and in every wait. (It also
    makes SIGUSR1 print the stacks of a service that seems stuck.)

    Safe to set from a signal handler, which :class:`threading.Event` is not: Python runs a handler
    on the main thread between two bytecodes, and ``Event.set`` takes the lock that an interrupted
    ``Event.wait`` or ``is_set`` on that thread may hold, so the process waits for itself forever
    (python/cpython#126434 shows the same for multiprocessing.Event). Here the handler only stores a
    flag and writes a byte to a pipe; waiters ``select`` on the pipe, which stays readable once set.
    """

    def __init__(self, install: bool = True) -> None:
        self._set = False
        self._read_fd, self._write_fd = os.pipe()
        os.set_blocking(self._write_fd, False)
        self.signal: int | None = None
        if install:
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, self._handler)
            # `kill -USR1 <pid>`: every thread's Python stack to stderr, and the service goes on
            faulthandler.register(signal.SIGUSR1, all_threads=True)

    def _handler(self, signum, _frame) -> None:
        self.signal = signum
        self.set()

    def set(self) -> None:
        if not self._set:
            self._set = True
            with contextlib.suppress(BlockingIOError):  # the pipe is full: it is readable already
                os.write(self._write_fd, b"\0")

    def ignore_from_now_on(self) -> None:
        """The work is done: a SIGINT/SIGTERM arriving now has nothing left to stop. Ignore them, since
        interpreter shutdown would put back the default action (a late signal would then kill the
        finished process: exit -15 instead of 0)."""
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)

    def is_set(self) -> bool:
        return self._set

    def wait(self, timeout: float) -> bool:
        """Wait at most ``timeout`` seconds for the flag; True if it is set."""
        if not self._set:
            select.select([self._read_fd], [], [], max(timeout, 0.0))  # a signal retries it (PEP 475)
        return self._set


def wait_until(clock: WallClock, t_model: float, stop: StopFlag, spin_margin_s: float = 0.002) -> float:
    """Wait for model time ``t_model``; raise :class:`StopRequested` if stopped meanwhile.

    The coarse part waits on the stop flag (so a signal ends it at once); the last ``spin_margin_s``
    wall seconds go to :meth:`WallClock.sleep_until` (sleep, then spin).
    """
    while True:
        if stop.is_set():
            raise StopRequested("stop requested")
        remaining = (t_model - clock.now()) * clock.time_scale
        if remaining <= spin_margin_s:
            return clock.sleep_until(t_model)
        stop.wait(min(remaining - spin_margin_s, 0.1))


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
    """Ask the start key for the run's ``t0`` until an answer for ``loop`` carries the plant's
    signature over this query's fresh nonce (any answer for ``loop`` when ``keys`` is None), bounded
    by ``timeout_s``. An answer that does not verify is ignored: anyone who reaches the bus can
    answer a query, and replay one they saw."""
    end = time.monotonic() + timeout_s
    refused = 0
    while time.monotonic() < end and not stop.is_set():
        nonce = os.urandom(16)
        verifier = keys.keyring.verifier("plant", start_context(loop, nonce)) if keys is not None else None
        # every queryable on the key, every reply: with Zenoh's defaults one nearest queryable answers
        # and replies on one key are consolidated, so an impostor's answer could hide the plant's
        for reply in session.get(start_key(loop), timeout=1.0, target=zenoh.QueryTarget.ALL,
                                 consolidation=zenoh.ConsolidationMode.NONE, payload=nonce):
            if reply.ok is None:
                continue
            try:
                got_loop, t0, sig, signed = unpack_start(reply.ok.payload.to_bytes())
            except WireError:
                refused += 1
                continue
            if got_loop != loop or signature_failure(signed, sig, verifier):
                refused += 1
                continue
            return t0
        stop.wait(0.1)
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


class Usage:
    """CPU and memory of this process since construction (getrusage and /proc)."""

    def __init__(self) -> None:
        self.t_wall = time.monotonic()
        self.cpu0 = self._cpu()

    @staticmethod
    def _cpu() -> float:
        ru = resource.getrusage(resource.RUSAGE_SELF)
        return ru.ru_utime + ru.ru_stime

    def report(self) -> dict[str, float]:
        cpu = self._cpu() - self.cpu0
        elapsed = max(time.monotonic() - self.t_wall, 1e-9)
        rss_kib = 0.0
        try:
            with open(f"/proc/{os.getpid()}/status", encoding="ascii") as fh:
                for line in fh:
                    if line.startswith("VmRSS:"):
                        rss_kib = float(line.split()[1])
        except OSError:
            pass
        maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return {"cpu_s": round(cpu, 4), "cpu_share": round(cpu / elapsed, 4),
                "rss_mib": round(rss_kib / 1024.0, 2), "max_rss_mib": round(maxrss / 1024.0, 2)}
