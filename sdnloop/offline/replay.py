"""``sdnloop replay LOG``: publish a run's records again on their Zenoh keys, at the original pace.

Like ``ros2 bag play``: the records of the run (the paper's loop of Section III-A: samples ``x_k``,
commands, per-flow copies, arrivals, applications) go out in log-time order, spaced as they were
recorded, the gaps divided by ``--rate``. Each record is sent where the live services sent it,
inside a log envelope on ``sdnloop/<loop>/log/<source>`` (so ``sdnloop record`` can record a replay,
and any subscriber sees the run unfold). ``--wire`` also sends the packets themselves: each sample
as a ``StateSample`` on ``sdnloop/<loop>/state`` and each delivered copy as a ``CommandCopy`` on
``sdnloop/<loop>/flow/<i>/rx`` at its release time, as the plant and the shapers did.

``--foxglove [HOST:PORT]`` also serves the records, as they go out and with their logged times, to
Foxglove (:mod:`sdnloop.offline.live_view`), with the derived ``/live/*`` series; each pass starts
those series over.

SIGINT (Ctrl-C) or SIGTERM ends a replay between two records, like a service: the summary (with the
signal) is printed and the exit code is 0. It is how ``--loop`` is meant to end.
"""

from __future__ import annotations

import fnmatch
import time

from sdnloop.errors import InputError
from sdnloop.log.contract import TOPIC_COMMAND, TOPIC_META, TOPIC_STATE, encode_envelope, flow_of_topic
from sdnloop.offline.live_flag import add_live_argument, parse_endpoint, require_live_extra
from sdnloop.result import Result


def configure_replay(parser) -> None:
    from sdnloop.session import add_session_arguments

    parser.add_argument("log", metavar="LOG.mcap", help="the run log to replay")
    parser.add_argument("--rate", type=float, default=1.0, help="speed factor (2 = twice as fast; default 1)")
    parser.add_argument("--topics", nargs="+", default=None, metavar="TOPIC",
                        help="only these topics (shell patterns allowed, e.g. '/flow/*/shaped')")
    parser.add_argument("--loop", action="store_true",
                        help="start again at the end, until SIGINT (Ctrl-C) or SIGTERM")
    parser.add_argument("--passes", type=int, default=None, metavar="N",
                        help="play the log N times (default 1; with --loop, forever)")
    parser.add_argument("--wire", action="store_true",
                        help="also publish the samples and delivered copies as wire packets")
    parser.add_argument("--start-delay", type=float, default=0.5, metavar="S",
                        help="seconds to let subscribers connect before the first record (default 0.5)")
    add_live_argument(parser)
    add_session_arguments(parser)


def playlist(run, topics: list[str] | None):
    """``[(log_time_ns, topic, source, record)]`` in log-time order (meta first among equals)."""
    rows = []
    for name, tl in run.topics.items():
        if topics and not any(fnmatch.fnmatchcase(name, pat) for pat in topics):
            continue
        for rec, t_ns, source in zip(tl.records, tl.log_time_ns, tl.sources, strict=True):
            rows.append((int(t_ns), name != TOPIC_META, name, source, rec))
    rows.sort(key=lambda r: (r[0], r[1]))
    return [(t, name, source, rec) for t, _, name, source, rec in rows]


def wire_packets(run, loop: str, name: str, rec):
    """The wire packets a live service sent for this record: ``[(key, bytes)]``."""
    from sdnloop.wire import CommandCopy, StateSample, encode, flow_rx_key, state_key

    if name == TOPIC_STATE:
        sample = StateSample(loop=loop, k=rec.k, t=rec.t, x=list(rec.x), seq=rec.seq)
        return [(state_key(loop), encode(sample))]
    flow = flow_of_topic(name)
    if flow is not None and rec.delay is not None:
        cmd = _commands(run).get(rec.k)
        if cmd is not None:
            copy = CommandCopy(loop=loop, k=rec.k, flow=flow, seq=rec.seq, t_send=cmd.t_send, u=list(cmd.u))
            return [(flow_rx_key(loop, flow), encode(copy))]
    return []


def _commands(run) -> dict:
    cached = getattr(run, "_replay_commands", None)
    if cached is None:
        cached = {c.k: c for c in run.records(TOPIC_COMMAND)}
        run._replay_commands = cached
    return cached


def run_replay(args) -> Result:
    from sdnloop.log.reader import read_run
    from sdnloop.service.stop import StopFlag

    if not args.rate > 0:
        raise InputError(f"--rate: expected a number > 0, got {args.rate}")
    if args.passes is not None and args.passes < 1:
        raise InputError(f"--passes: expected a whole number >= 1, got {args.passes}")
    if args.start_delay < 0:
        raise InputError(f"--start-delay: expected seconds >= 0, got {args.start_delay}")
    if args.foxglove is not None:
        parse_endpoint(args.foxglove)
        require_live_extra()
    run = read_run(args.log)
    loop = run.meta.loop if run.meta is not None else "loop1"
    rows = playlist(run, args.topics)
    if not rows:
        raise InputError(f"--topics: no record of {args.log} matches {args.topics}")
    live = None
    if args.foxglove is not None:
        from sdnloop.offline.live_view import serve_live

        flows = run.meta.scenario.get("flows") if run.meta is not None else None
        live = serve_live(args.foxglove, "sdnloop replay", flows=len(flows) if isinstance(flows, list) else 0)
    # the live series need the run's meta at every pass, even when --topics leaves it out
    meta_row = [] if run.meta is None or any(r[1] == TOPIC_META for r in rows) else \
        [(rows[0][0], TOPIC_META, run.meta)]
    passes = args.passes if args.passes is not None else (None if args.loop else 1)
    t_begin = time.monotonic()
    # Its own handlers, not KeyboardInterrupt: they stop it between two puts, and also when started
    # in the background (which leaves SIGINT ignored) or told to stop by SIGTERM.
    stop = StopFlag()
    try:
        published, done_passes = _play(args, run, loop, rows, passes, stop, live, meta_row)
    finally:
        live_report = live.close() if live is not None else None
    stop.ignore_from_now_on()
    seconds = time.monotonic() - t_begin
    payload = {"log": str(args.log), "records": len(rows), "passes": done_passes, "rate": args.rate,
               "seconds": seconds, "published": dict(sorted(published.items()))}
    if live_report is not None:
        payload["live"] = live_report
    if stop.signal is not None:
        payload["signal"] = stop.signal
    head = (f"replayed {len(rows)} records x {done_passes} pass(es) of {args.log} at rate {args.rate:g} "
            f"in {seconds:.2f} s" + (f", stopped by signal {stop.signal}" if stop.signal is not None else ""))
    lines = [head] + [f"  {k}: {n}" for k, n in sorted(published.items())]
    if live_report is not None:
        lines.append(f"  live view {live_report['url']}: {live_report['records']} records, "
                     f"{live_report['derived']} derived, {live_report['dropped']} dropped")
    return Result(payload=payload, text="\n".join(lines))


def _play(args, run, loop: str, rows, passes: int | None, stop, live, meta_row) -> tuple[dict[str, int], int]:
    """Publish ``rows`` ``passes`` times (None: until stopped); ``(puts per key, passes done)``."""
    import zenoh

    from sdnloop.session import SessionOptions, control_publisher, open_session
    from sdnloop.wire import log_key

    published: dict[str, int] = {}
    done_passes = 0
    with open_session(SessionOptions.from_args(args)) as session:
        publishers: dict[str, zenoh.Publisher] = {}

        def put(key: str, payload: bytes) -> None:
            pub = publishers.get(key)
            if pub is None:
                pub = publishers[key] = control_publisher(session, key)
            pub.put(payload)
            published[key] = published.get(key, 0) + 1

        stop.wait(args.start_delay)
        t0_log = rows[0][0]
        while (passes is None or done_passes < passes) and not stop.is_set():
            start = time.perf_counter()
            if live is not None:
                for t_ns, name, rec in meta_row:
                    live.offer(name, rec, t_ns)
            for t_ns, name, source, rec in rows:
                target = start + (t_ns - t0_log) / 1e9 / args.rate
                remaining = target - time.perf_counter()
                if remaining > 0:
                    stop.wait(remaining)
                if stop.is_set():
                    break
                put(log_key(loop, source or "replay"), encode_envelope(name, rec, t_ns, time.time_ns()))
                if live is not None:
                    live.offer(name, rec, t_ns)
                if args.wire:
                    for key, payload in wire_packets(run, loop, name, rec):
                        put(key, payload)
            else:
                done_passes += 1
        time.sleep(0.2)  # let the last puts leave before the session closes
    return published, done_passes
