"""``sdnloop replay LOG``: publish a run's records again on their Zenoh keys, at the original pace.

Like ``ros2 bag play``: the records of the run (the paper's loop of Section III-A: samples ``x_k``,
commands, per-flow copies, arrivals, applications) go out in log-time order, spaced as they were
recorded, the gaps divided by ``--rate``. Each record is sent where the live services sent it,
inside a log envelope on ``sdnloop/<loop>/log/<source>`` (so ``sdnloop record`` can record a replay,
and any subscriber sees the run unfold). ``--wire`` also sends the packets themselves: each sample
as a ``StateSample`` on ``sdnloop/<loop>/state`` and each delivered copy as a ``CommandCopy`` on
``sdnloop/<loop>/flow/<i>/rx`` at its release time, as the plant and the shapers did.

``--foxglove [HOST:PORT]`` also serves the records, as they go out and with their logged times, to
Foxglove (:mod:`sdnloop.live.live_view`), with the derived ``/live/*`` series; each pass starts
those series over.

``--start-offset T`` and ``--duration D`` play only the window ``[T, T + D)``: model seconds of the
run from its ``t0`` (``30``), periods (``30k``) or wall seconds from the log's first record (``3w``),
read by :class:`sdnloop.log.selection.LogTimebase`; ``--exclude`` leaves topics out, ``--start-paused``
waits for a resume. While it runs it can be paused, stepped (one record at a time), sought and
sped up or slowed down: from the keys when stdin is a terminal, and by a Zenoh query on
``sdnloop/<loop>/replay/control`` (:mod:`sdnloop.live.replay_control`); the pace is the rule of
:mod:`sdnloop.live.playback`. A progress line goes to stderr when it is a terminal.

With ``--connect``, nothing is sent until the session holds a link to a peer or router: a peer's
session opens even where nothing listens, so the replay waits up to :data:`CONNECT_WAIT_S` for one
and else exits 2 naming the endpoints, rather than count records sent to no one.

SIGINT (Ctrl-C), SIGTERM or the ``q`` key ends a replay between two records, like a service: the
summary (with the signal) is printed and the exit code is 0. It is how ``--loop`` is meant to end.
"""

from __future__ import annotations

import contextlib
import math
import sys
import threading
import time

from sdnloop.errors import InputError
from sdnloop.live.live_flag import add_live_argument, check_live_flags
from sdnloop.live.replay_control import CONTROL_QUEUE, ControlInbox, PendingCommand, apply_command
from sdnloop.log.contract import TOPIC_COMMAND, TOPIC_META, TOPIC_STATE, encode_envelope, flow_of_topic
from sdnloop.log.selection import LogTimebase, LogWindow, TimeValue, TopicFilter
from sdnloop.result import Result

#: The longest the replay sleeps before it looks at its commands (and redraws its progress line).
POLL_S = 0.05
#: How long a replay given ``--connect`` waits for a peer or router there before it gives up: a
#: peer session's open does not fail on an endpoint nothing listens on (it retries in the background).
CONNECT_WAIT_S = 5.0


def configure_replay(parser) -> None:
    from sdnloop.session import add_session_arguments

    parser.add_argument("log", metavar="LOG.mcap", help="the run log to replay")
    parser.add_argument("--rate", type=float, default=1.0, help="speed factor (2 = twice as fast; default 1)")
    parser.add_argument("--topics", nargs="+", default=None, metavar="TOPIC",
                        help="only these topics (shell patterns allowed, e.g. '/flow/*/shaped')")
    parser.add_argument("--exclude", nargs="+", default=None, metavar="TOPIC",
                        help="leave these topics out (shell patterns allowed)")
    parser.add_argument("--start-offset", default=None, metavar="T",
                        help="start at T: model seconds from the run's t0 (30 or 30s), a period index "
                             "(30k) or wall seconds from the log's first record (3w) (default: the log's "
                             "first record)")
    parser.add_argument("--duration", default=None, metavar="D",
                        help="play D from the start offset, in the same forms: model seconds (10 or 10s), "
                             "periods (10k) or wall seconds (1w) (default: to the end)")
    parser.add_argument("--start-paused", action="store_true",
                        help="start paused: nothing is sent until a resume (space, or the control query)")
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


def playlist(run, topics: TopicFilter):
    """``[(log_time_ns, topic, source, record, bytes)]`` in log-time order (meta first among equals)."""
    rows = []
    for name, tl in run.topics.items():
        if not topics.keeps(name):
            continue
        for rec, t_ns, source, data in zip(tl.records, tl.log_time_ns, tl.sources, tl.payloads, strict=True):
            rows.append((int(t_ns), name != TOPIC_META, name, source, rec, data))
    rows.sort(key=lambda r: (r[0], r[1]))
    return [(t, name, source, rec, data) for t, _, name, source, rec, data in rows]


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


def replay_window(timebase: LogTimebase, args) -> LogWindow:
    """The window ``--start-offset``/``--duration`` choose (no offset: the log's first record, any topic)."""
    return timebase.window(args.start_offset, duration=args.duration, start_flag="--start-offset",
                           end_flag="--duration")


def wait_for_peer(session, endpoints: list[str], stop, timeout_s: float) -> None:
    """Return once ``session`` holds a link to a peer or router; :class:`InputError` naming the
    endpoints if none comes within ``timeout_s`` (else every put would go nowhere and still count as
    sent). A stop request ends the wait quietly: the replay then sends nothing and reports so."""
    deadline = time.monotonic() + timeout_s
    while not (any(True for _ in session.info.peers_zid()) or any(True for _ in session.info.routers_zid())):
        if stop.is_set():
            return
        if time.monotonic() >= deadline:
            raise InputError(f"--connect: no peer or router reachable at {', '.join(endpoints)} within "
                             f"{timeout_s:g} s; expected the endpoint of a running Zenoh peer or router (a "
                             f"service's --listen, or sdnloop router --listen)")
        stop.wait(0.02)


def run_replay(args) -> Result:
    from sdnloop.service.stop import StopFlag

    # Its own handlers, not KeyboardInterrupt: they stop it between two puts, and also when started
    # in the background (which leaves SIGINT ignored) or told to stop by SIGTERM.
    stop = StopFlag()
    replay = PreparedReplay(args, stop)
    replay.play(terminal=True)
    stop.ignore_from_now_on()
    return replay.result()


class PreparedReplay:
    """A replay checked and ready (the log read, its window chosen, the live view up), then played:
    ``sdnloop replay`` plays it in its own thread, driven from the terminal; :func:`sdnloop.replay`
    in a thread of its own, driven by the handle's calls. Either way its commands go through
    :attr:`Player.commands`, as the control query's do. Bad input is an :class:`InputError`, raised
    here before anything is served or sent."""

    def __init__(self, args, stop) -> None:
        from sdnloop.log.reader import read_run

        if not (math.isfinite(args.rate) and args.rate > 0):
            raise InputError(f"--rate: expected a number > 0, got {args.rate}")
        if args.passes is not None and args.passes < 1:
            raise InputError(f"--passes: expected a whole number >= 1, got {args.passes}")
        if args.start_delay < 0:
            raise InputError(f"--start-delay: expected seconds >= 0, got {args.start_delay}")
        check_live_flags(args)
        run = read_run(args.log)
        if run.meta is None or run.start_ns is None or run.end_ns is None:  # read_run insists on a meta
            raise InputError(f"LOG: expected a run log with its /run/meta, got {args.log}")
        loop = run.meta.loop
        # the windows and the seeks are read in the run's model seconds and periods (from its meta)
        timebase = LogTimebase.of_log(run.meta, run.start_ns, run.end_ns)
        window = replay_window(timebase, args)
        rows = playlist(run, TopicFilter.of(args.topics, args.exclude))
        if not rows:
            flag = "--topics" if args.topics else "--exclude"
            raise InputError(f"{flag}: no record of {args.log} is left by --topics {args.topics} "
                             f"--exclude {args.exclude}")
        lo, hi = window.slice([r[0] for r in rows])
        if lo == hi:
            raise InputError(f"--start-offset/--duration: no record of {args.log} (of the topics chosen) "
                             f"lies in [{timebase.describe(window.start_ns)}, "
                             f"{'the end' if window.end_ns is None else timebase.describe(window.end_ns)})")
        self.live = None
        if args.foxglove is not None:
            from sdnloop.live.live_view import serve_live

            flows = run.meta.scenario.get("flows") if run.meta is not None else None
            self.live = serve_live(args.foxglove, "sdnloop replay",
                                   flows=len(flows) if isinstance(flows, list) else 0,
                                   origins=args.foxglove_origin or ())
        # the live series need the run's meta at every pass, even when --topics leaves it out
        meta_row = [] if run.meta is None or any(r[1] == TOPIC_META for r in rows[lo:hi]) else \
            [(rows[lo][0], TOPIC_META, run.meta)]
        passes = args.passes if args.passes is not None else (None if args.loop else 1)
        self.args, self.stop, self.window, self.timebase, self.records = args, stop, window, timebase, hi - lo
        self.player = Player(args, run, loop, rows, window, passes, stop, self.live, meta_row, timebase)
        self.live_report: dict | None = None
        self.seconds = 0.0

    @property
    def live_url(self) -> str | None:
        """Where the live view serves (``--foxglove``), else None."""
        return None if self.live is None else self.live.url

    def play(self, terminal: bool) -> None:
        """Play it to its end (or its stop) in this thread; ``terminal``: its keys and progress line."""
        t_begin = time.monotonic()
        try:
            self.player.play(terminal)
        finally:
            self.live_report = self.live.close() if self.live is not None else None
            self.seconds = time.monotonic() - t_begin

    def result(self) -> Result:
        """What the command prints once it has played."""
        args, player, stop, window, timebase = self.args, self.player, self.stop, self.window, self.timebase
        status = player.final_status
        payload = {"log": str(args.log), "records": self.records, "passes": status["passes_done"],
                   "rate": args.rate, "window_model_s": [status["start_s"], status["end_s"]],
                   "sent": status["sent"], "seconds": self.seconds,
                   "published": dict(sorted(player.published.items()))}
        live_report = self.live_report
        if live_report is not None:
            payload["live"] = live_report
        if stop.signal is not None:
            payload["signal"] = stop.signal
        if player.quit:
            payload["quit"] = True
        if player.commands.refused:  # control queries and keys a full queue turned away
            payload["control_refused"] = player.commands.refused
        ended = (f", stopped by signal {stop.signal}" if stop.signal is not None else
                 ", quit" if player.quit else "")
        head = (f"replayed {self.records} records x {status['passes_done']} pass(es) of {args.log} at rate "
                f"{args.rate:g} in {self.seconds:.2f} s ({status['sent']} sent){ended}")
        end = "the end" if window.end_ns is None else timebase.describe(window.end_ns, _unit(args.duration))
        start = timebase.describe(window.start_ns, _unit(args.start_offset))
        if args.start_offset is None:  # the start-up before t0 is played too: say why the time is negative
            start = f"the log's first record, {start}"
        lines = [head, f"  window: [{start}, {end})"]
        lines += [f"  {k}: {n}" for k, n in sorted(player.published.items())]
        if live_report is not None:
            lines.append(f"  live view {live_report['url']}: {live_report['records']} records, "
                         f"{live_report['derived']} derived, {live_report['dropped']} dropped")
        return Result(payload=payload, text="\n".join(lines))


def _unit(value: str | None) -> str:
    """The unit a time value was given in (model seconds when none was given), to echo it in."""
    return "s" if value is None else TimeValue.parse(value, "time").unit


class Player:
    """The replay's I/O around :class:`~sdnloop.live.playback.Playback`: the clock, the puts,
    the control query, the keys and the progress line. Commands come from other threads through a
    :class:`~sdnloop.live.replay_control.ControlInbox`; only :meth:`play`'s thread touches the
    playback and the publishers, and answers the queries."""

    def __init__(self, args, run, loop: str, rows, window: LogWindow, passes: int | None, stop, live,
                 meta_row, timebase: LogTimebase) -> None:
        self.args, self.run, self.loop, self.rows, self.timebase = args, run, loop, rows, timebase
        self.window, self.passes, self.stop, self.live, self.meta_row = window, passes, stop, live, meta_row
        self.published: dict[str, int] = {}
        self.quit = False
        self.final_status: dict = {}
        self.commands = ControlInbox()
        self._progress = False
        self.session_up = threading.Event()  # set once the session is open (and, with --connect, linked)
        self._first = window.slice([r[0] for r in rows])[0]

    def play(self, terminal: bool = True) -> None:
        """Play in this thread until the end, a stop or a quit; ``terminal``: read the keys of a
        terminal on stdin and draw the progress line on stderr, if they are terminals."""
        from sdnloop.live.playback import Playback
        from sdnloop.live.terminal_keys import key_presses
        from sdnloop.session import SessionOptions, open_session
        from sdnloop.wire import replay_control_key

        with open_session(SessionOptions.from_args(self.args)) as session:
            self._publishers: dict = {}
            if self.args.connect:
                wait_for_peer(session, self.args.connect, self.stop, CONNECT_WAIT_S)
            self.session_up.set()
            self.stop.wait(self.args.start_delay)
            clock = time.monotonic
            pb = Playback([r[0] for r in self.rows], self.window, rate=self.args.rate, passes=self.passes,
                          paused=self.args.start_paused, now=clock(), timebase=self.timebase)
            control = session.declare_queryable(replay_control_key(self.loop), self.commands.on_query)
            self._progress = terminal and sys.stderr.isatty()
            try:
                with key_presses(self.commands.on_keys) if terminal else contextlib.nullcontext():
                    self._run(session, pb, clock)
            finally:
                control.undeclare()
                self.final_status = pb.status(clock()).to_dict()
                if self._progress:
                    sys.stderr.write("\n")
                self._answer_rest(pb, clock())
            time.sleep(0.2)  # let the last puts leave before the session closes

    def _run(self, session, pb, clock) -> None:
        last_drawn = 0.0
        while not self.stop.is_set() and not pb.finished and not self.quit:
            now = clock()
            for _ in range(CONTROL_QUEUE):  # a queue's worth a turn: a flood does not stall the playback
                if (pending := self.commands.take()) is None:
                    break
                self._carry_out(session, pb, now, pending)
            for i in pb.due(now):
                self._send(session, i)
            if self._progress and now - last_drawn >= 0.1:
                self._draw(pb.status(now))
                last_drawn = now
            wake = pb.next_wake(now)
            timeout = POLL_S if wake is None else min(POLL_S, wake - clock())
            if timeout > 0:
                self.stop.wait(timeout)

    def _carry_out(self, session, pb, now: float, pending: PendingCommand) -> None:
        cmd = pending.command
        try:
            if cmd is not None and cmd.op == "quit":
                self.quit = True
            elif cmd is not None:
                for i in apply_command(pb, now, cmd):
                    self._send(session, i)
        except InputError as exc:
            pending.error = str(exc)
        finally:  # whatever happened, the query gets its answer
            self.commands.answer(pending, pb.status(now).to_dict())

    def _answer_rest(self, pb, now: float) -> None:
        # a query that came as the replay ended: tell it where the replay stopped
        while (pending := self.commands.take()) is not None:
            pending.error = pending.error or "the replay has ended"
            self.commands.answer(pending, pb.status(now).to_dict())

    def _send(self, session, i: int) -> None:
        from sdnloop.wire import log_key

        t_ns, name, source, rec, data = self.rows[i]
        if self.live is not None and i == self._first:  # a pass (or a seek back to the start) begins
            for t_meta, meta_name, meta in self.meta_row:
                self.live.offer(meta_name, meta, t_meta)
        self._put(session, log_key(self.loop, source or "replay"),
                  encode_envelope(name, rec, t_ns, time.time_ns()))
        if self.live is not None:
            self.live.offer(name, rec, t_ns, data)
        if self.args.wire:
            for key, payload in wire_packets(self.run, self.loop, name, rec):
                self._put(session, key, payload)

    def _put(self, session, key: str, payload: bytes) -> None:
        from sdnloop.session import control_publisher

        pub = self._publishers.get(key)
        if pub is None:
            pub = self._publishers[key] = control_publisher(session, key)
        pub.put(payload)
        self.published[key] = self.published.get(key, 0) + 1

    def _draw(self, status) -> None:
        state = status.state + (" (space: resume, s: step)" if status.state == "paused" else "")
        k = self.timebase.k_at(self.timebase.t0_ns + status.position_s * self.timebase.ns_per_model_s)
        sys.stderr.write(f"\r{status.position_s:9.2f} / {status.end_s:.2f} model s  "
                         f"k {'-' if k is None else k}  x{status.rate:g}  {status.sent} sent  {state}\x1b[K")
        sys.stderr.flush()
