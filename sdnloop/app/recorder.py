"""The record service: every service's log stream into the run's one MCAP file.

The run log is the evidence that the loop kept the paper's rules (Section III-A): each sample,
command, shaped copy, arrival and application. Services publish their records, numbered per topic,
on ``sdnloop/<loop>/log/<source>`` with ``CongestionControl.BLOCK`` (a full queue blocks the
sender instead of dropping), several records per message as JSON Lines when they queue up; the
recorder subscribes to ``sdnloop/<loop>/log/*``, queues what arrives (the Zenoh callback only
enqueues) and writes it from one thread through
:class:`sdnloop.log.writer.RunLogWriter`, which completes a chunk at least every
``flush_interval_s``, so a killed recorder loses at most that much (``sdnloop recover``).

Stopping: on SIGINT/SIGTERM; or once the sources named by ``--sources`` all reported ``stopped``;
or, by default, once the loop it records has ended (:func:`loop_ended`: every source that started
has sent its ``stopped`` event, and they were a whole loop), so a recorder started by hand ends
with its run. ``--keep-running`` leaves only the signals, for a recorder that outlives its runs.
Then the recorder writes out its whole backlog, keeps waiting for records still in flight until
every source that started has sent its ``stopped`` event or nothing has come for ``quiet_s`` (at
most ``drain_s``), and finalises the file. It counts gaps in every (source, topic)'s sequence
numbers as it goes.

With a live view (``--foxglove``, :class:`sdnloop.offline.live_view.LiveView`) every record written
is also offered to the view, after it went to the writer: an append to the view's bounded queue,
which never waits and never raises, so the file is written as without it. The summary's ``live``
says what the view served and dropped.
"""

from __future__ import annotations

import queue
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import TYPE_CHECKING

import zenoh

from sdnloop.errors import InputError, LogError
from sdnloop.log.contract import (
    RECORD_MODELS,
    TOPIC_EVENT,
    TOPIC_LOG_REJECT,
    TOPIC_META,
    RunEvent,
    decode_envelope,
    event_detail,
    make_meta,
    schema_bytes,
)
from sdnloop.log.recorder_core import (  # the rules, also named here as before
    BATCH_WINDOW,  # noqa: F401
    _admit_batch,
    _replayed,
    loop_ended,
)
from sdnloop.log.writer import RunLogWriter, wall_ns
from sdnloop.realtime import background_priority, foreground_priority
from sdnloop.service.lifecycle import Lifecycle
from sdnloop.service.log_stream import LOG_NICE
from sdnloop.wire import (
    MAX_LOG_BYTES,
    SIGNING_ROLES,
    WireError,
    check_loop,
    log_all_key,
    role_of_source,
    signature_failure,
    unpack_log,
)

if TYPE_CHECKING:
    from sdnloop.offline.live_view import LiveView

SOURCE = "recorder"


def default_log_path(loop: str) -> Path:
    return Path("logs") / f"{loop}-{time.strftime('%Y%m%d-%H%M%S')}.mcap"


def run_record(life: Lifecycle, out: Path | None = None, *,
               expect_sources: set[str] | None = None, flush_interval_s: float = 1.0,
               quiet_s: float = 0.5, drain_s: float = 5.0, ready: threading.Event | None = None,
               live: LiveView | None = None, keep_running: bool = False) -> dict:
    """Record until stopped: by a signal, once every source in ``expect_sources`` has stopped, or
    (no ``expect_sources``) once the loop has ended (:func:`loop_ended`), unless ``keep_running``;
    ``live``: a started live view, offered every record written, closed (and reported) at the end."""
    cfg, session, stop = life.cfg, life.session, life.stop
    background_priority(LOG_NICE)  # the writing thread is not on the control path: the loop goes first
    path = Path(out) if out is not None else default_log_path(cfg.loop)
    path.parent.mkdir(parents=True, exist_ok=True)
    inbox: queue.SimpleQueue = queue.SimpleQueue()

    oversized = [0]

    def on_log(sample: zenoh.Sample) -> None:
        if len(sample.payload) > MAX_LOG_BYTES:  # not even copied: a flood of these cannot pile up
            oversized[0] += 1
            return
        inbox.put((str(sample.key_expr), sample.payload.to_bytes()))

    sub = session.declare_subscriber(log_all_key(cfg.loop), on_log)  # early records wait in the inbox
    try:
        t0 = life.t0 = life.agree_t0()  # the run's context: what every batch must be signed under
    except BaseException:
        sub.undeclare()
        raise
    for model in RECORD_MODELS:  # build the schemas now, not in the first busy second of the run
        schema_bytes(model)
    writer = RunLogWriter(path, flush_interval_s=flush_interval_s, source=SOURCE)
    options = {k: v for k, v in cfg.options.items() if isinstance(v, int | float | str | bool | list)}
    options["steps"] = cfg.steps
    meta = make_meta(cfg.scenario, loop=cfg.loop, seed=cfg.seed, t0=t0, time_scale=cfg.time_scale,
                     options=options)
    meta_ns = wall_ns()
    writer.write(TOPIC_META, meta, meta_ns)
    if live is not None:
        live.offer(TOPIC_META, meta, meta_ns)
    if ready is not None:
        ready.set()
    life.usage.mark_run_start()  # its CPU by thread counts the recording, not the start-up
    started_sources: set[str] = set()
    stopped_sources: set[str] = set()
    flows_of: dict[str, set[int]] = {}  # shaper source -> the flows it serves (its started event)
    all_flows = set(range(1, cfg.scenario.m + 1))
    ended_by: str | None = None

    def run_over() -> str | None:
        """Why the recording may end now (None: not yet)."""
        if stop.is_set():
            return "signal"
        if expect_sources:
            return "sources" if expect_sources <= stopped_sources else None
        if keep_running:
            return None
        ended = loop_ended(started_sources, stopped_sources, flows_of, cfg.scenario.m)
        return "loop_ended" if ended else None
    batches: dict[str, tuple[int, set[int]]] = {}  # source -> (highest batch number, numbers seen near it)
    verifiers: dict = {}
    rejected: dict[str, int] = defaultdict(int)
    reject_seq = 0

    def admit(key: str, payload: bytes) -> tuple[str, bytes] | None:
        """``(source, records)`` of a batch that is what it claims (its source's role signed it for
        this run, and its number is new), else None with a ``/recorder/reject`` record. A refused
        batch adds nothing to the log, so no one can forge what a service said, or its end."""
        nonlocal reject_seq
        source = key.rsplit("/", 1)[-1]
        batch, reason, detail = None, None, ""
        try:
            check_loop(source, "source")
            loop, batch, records, sig, signed = unpack_log(payload)
            if loop != cfg.loop:
                reason, detail = "wrong_loop", f"loop {loop!r}"
            elif role_of_source(source) not in SIGNING_ROLES:
                reason, detail = "unknown_source", f"no service role {role_of_source(source)!r}"
            else:  # a verifier per source (the source is signed), kept once a batch of it passed
                check = verifiers.get(source) or life.log_verifier(role_of_source(source), source)
                reason = signature_failure(signed, sig, check)
                if reason is None and _replayed(batches.get(source), batch):
                    reason, detail = "replayed", f"batch {batch} seen, or older than the window"
                if reason is None:
                    verifiers[source] = check
        except (WireError, InputError) as exc:
            reason, detail = "malformed", str(exc)
        if reason is None:
            assert batch is not None  # no reason to refuse it: it was unpacked
            batches[source] = _admit_batch(batches.get(source), batch)
            return source, records
        rejected[reason] += 1
        reject = {"seq": reject_seq, "reason": reason, "source": source[:64], "batch": batch,
                  "size": len(payload), "detail": detail[:200]}
        reject_ns = wall_ns()
        writer.write(TOPIC_LOG_REJECT, reject, reject_ns, source=SOURCE)
        if live is not None:
            live.offer(TOPIC_LOG_REJECT, reject, reject_ns)
        reject_seq += 1
        return None
    last_seq: dict[tuple[str, str], int] = {}
    gaps: dict[str, int] = defaultdict(int)
    bad = 0
    written = 0
    last_rx = time.monotonic()
    drain_deadline: float | None = None
    try:
        while True:
            if drain_deadline is None and (ended_by := run_over()) is not None:
                drain_deadline = time.monotonic() + drain_s
                foreground_priority()  # the loop is over: finishing the file is what is waited for
            if drain_deadline is not None and inbox.empty():  # a backlog is always written out first
                everyone_done = started_sources <= stopped_sources
                quiet = time.monotonic() - last_rx >= quiet_s
                if everyone_done or quiet or time.monotonic() > drain_deadline:
                    break
            try:
                key, payload = inbox.get(timeout=0.05)
            except queue.Empty:
                continue
            last_rx = time.monotonic()
            admitted = admit(key, payload)
            if admitted is None:
                continue
            source, records = admitted
            for line in records.split(b"\n"):  # JSON Lines: one envelope per line
                try:
                    topic, record, log_ns, pub_ns = decode_envelope(line)
                except LogError:
                    bad += 1
                    continue
                prev = last_seq.get((source, topic), -1)  # every source numbers from 0
                if record.seq != prev + 1:
                    gaps[f"{source}:{topic}"] += max(record.seq - prev - 1, 0)
                last_seq[(source, topic)] = max(record.seq, prev)
                writer.write(topic, record, log_ns, publish_time_ns=pub_ns, source=source)
                written += 1
                if live is not None:
                    live.offer(topic, record, log_ns)
                if topic == TOPIC_EVENT:
                    assert isinstance(record, RunEvent)  # decoded by its topic's model
                    if record.kind == "started":
                        started_sources.add(source)
                        if role_of_source(source) == "pathsim":  # a shaper without a list serves all
                            flows = event_detail(record)[1].get("flows")
                            flows_of[source] = ({f for f in flows if isinstance(f, int)}
                                                if isinstance(flows, list) else all_flows)
                    elif record.kind == "stopped":
                        stopped_sources.add(source)
    finally:
        life.usage.mark_run_end()  # before its callback thread ends with the subscriber
        sub.undeclare()
        try:
            writer.close()
        finally:
            live_report = live.close() if live is not None else None  # after the file is final
    summary = {"path": str(path), "ended_by": ended_by, "records": written, "bad_envelopes": bad,
               "gaps": dict(gaps),
               "rejected_batches": dict(rejected), "oversized_payloads": oversized[0],
               "sources_started": sorted(started_sources), "sources_stopped": sorted(stopped_sources),
               "missing_stopped": sorted(started_sources - stopped_sources), **life.usage.report()}
    if live_report is not None:
        summary["live"] = live_report
    return summary
