"""Steering a running ``sdnloop replay``: the commands, from JSON (a Zenoh query) or a key press.

A query on ``sdnloop/<loop>/replay/control`` carries one JSON object::

    {"op": "pause"} | {"op": "resume"} | {"op": "toggle"} | {"op": "step"} | {"op": "status"}
    {"op": "seek", "t": S}      the playhead to model second S of the run (k = 0 at 0)
    {"op": "seek", "by": S}     the playhead S model seconds on (negative: back)
    {"op": "rate", "rate": R}   R log seconds per wall second (1: as logged), R > 0

``t`` and ``by`` also take a string in the forms of ``--start-offset`` (``"30"``, ``"30k"``: period
30, ``"2.5w"``: wall seconds; :class:`sdnloop.log.selection.TimeValue`), and get the playback status
back (:class:`sdnloop.live.playback.PlaybackStatus` as JSON, positions in model seconds, plus
``"error"`` when the command was refused). In a terminal the keys are: space pause/resume, ``s``
step, right arrow or ``+`` seek 5 model seconds on, left arrow or ``-`` 5 back, ``q`` quit.

Commands reach the replay's thread through a :class:`ControlInbox`. A query's callback runs on a
Zenoh thread, which must not wait (it also carries the session's other traffic): it only puts the
command in a bounded queue, without waiting, and the replay's thread answers the query once it has
carried the command out. When :data:`CONTROL_QUEUE` commands are already waiting, a new one is
refused at once, counted: a query gets ``{"error": ...}`` (no status: only the replay's thread reads
the playback), a key press is dropped.
"""

from __future__ import annotations

import json
import math
import queue
import threading
from dataclasses import dataclass
from typing import Any

from sdnloop.errors import InputError
from sdnloop.live.playback import Playback
from sdnloop.log.selection import TimeValue

#: Model seconds one arrow key (or ``+``/``-``) moves the playhead.
SEEK_STEP_S = 5.0
#: Commands waiting for the replay's thread beyond which a new one is refused.
CONTROL_QUEUE = 64
#: The largest query payload read as a command (a command is a few dozen bytes).
MAX_PAYLOAD = 4096
OPS = ("pause", "resume", "toggle", "step", "seek", "rate", "status", "quit")


@dataclass(frozen=True)
class ControlCommand:
    """One command: ``op`` (one of :data:`OPS`); ``t`` for an absolute seek, ``by`` for a relative
    one, ``rate`` for a rate change."""

    op: str
    t: TimeValue | None = None
    by: TimeValue | None = None
    rate: float | None = None


def parse_command(payload: bytes) -> ControlCommand:
    """The command a query's JSON payload asks for; :class:`InputError` naming the field if bad."""
    try:
        obj = json.loads(payload.decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        raise InputError('command: expected a JSON object such as {"op": "pause"}') from None
    if not isinstance(obj, dict) or obj.get("op") not in OPS or obj["op"] == "quit":
        raise InputError(f"op: expected one of {', '.join(o for o in OPS if o != 'quit')}, got "
                         f"{obj.get('op') if isinstance(obj, dict) else obj!r}")
    op = obj["op"]
    times = {name: None if obj.get(name) is None else TimeValue.parse(_number_or_text(obj[name]), name)
             for name in ("t", "by")}
    rate = obj.get("rate")
    if rate is not None:
        x = _number_or_text(rate)
        if not (isinstance(x, float) and math.isfinite(x)):
            raise InputError(f"rate: expected a number, got {str(rate)[:40]}")
        rate = x
    if op == "seek" and (times["t"] is None) == (times["by"] is None):
        raise InputError('seek: expected "t" (model second to go to, or "30k", "2.5w") or "by" (model '
                         'seconds on)')
    if op == "rate" and rate is None:
        raise InputError('rate: expected "rate": a number > 0')
    return ControlCommand(op, t=times["t"], by=times["by"], rate=rate)


def _number_or_text(v: object) -> str | float:
    """A JSON number as a float (one too large for a float: NaN, refused), a string as itself."""
    if isinstance(v, str):
        return v
    try:  # a JSON integer too large for a float is not a number here either
        return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else repr(v)
    except OverflowError:
        return math.nan


#: Key presses (bytes from a terminal in cbreak mode) and the command each means.
KEYS: dict[bytes, ControlCommand] = {
    b" ": ControlCommand("toggle"),
    b"s": ControlCommand("step"),
    b"q": ControlCommand("quit"),
    b"+": ControlCommand("seek", by=TimeValue(SEEK_STEP_S)),
    b"=": ControlCommand("seek", by=TimeValue(SEEK_STEP_S)),
    b"\x1b[C": ControlCommand("seek", by=TimeValue(SEEK_STEP_S)),  # right arrow
    b"-": ControlCommand("seek", by=TimeValue(-SEEK_STEP_S)),
    b"\x1b[D": ControlCommand("seek", by=TimeValue(-SEEK_STEP_S)),  # left arrow
}


def commands_of_keys(data: bytes) -> list[ControlCommand]:
    """The commands in a burst of key bytes (other keys and escape sequences are skipped)."""
    out: list[ControlCommand] = []
    i = 0
    while i < len(data):
        for key in (data[i:i + 3], data[i:i + 1]):
            if key in KEYS:
                out.append(KEYS[key])
                i += len(key)
                break
        else:
            i += 3 if data[i:i + 2] == b"\x1b[" else 1  # an unknown arrow or function key
    return out


def apply_command(playback: Playback, now: float, cmd: ControlCommand) -> list[int]:
    """Do ``cmd`` to ``playback`` at clock ``now``; the records it makes due (a step's one)."""
    if cmd.op == "pause":
        playback.pause(now)
    elif cmd.op == "resume":
        playback.resume(now)
    elif cmd.op == "toggle":
        playback.toggle(now)
    elif cmd.op == "step":
        return playback.step(now)
    elif cmd.op == "seek":
        tb = playback.timebase
        if cmd.t is not None:
            playback.seek(now, tb.model_s(tb.position_ns(cmd.t, "t")))
        elif cmd.by is not None:
            playback.seek_by(now, tb.length_ns(cmd.by, "by") / tb.ns_per_model_s)
    elif cmd.op == "rate":
        playback.set_rate(now, cmd.rate if cmd.rate is not None else 0.0)
    return []


@dataclass
class PendingCommand:
    """A command from a control query, a key or a call, waiting for the replay's thread; ``query``
    is the Zenoh query to answer (None for a key or a call); a call waits on ``done`` for ``reply``."""

    command: ControlCommand | None
    error: str | None = None
    query: Any = None
    done: threading.Event | None = None
    reply: dict | None = None


class ControlInbox:
    """Commands from other threads (Zenoh's for a query, the terminal's for a key) to the replay's.

    :meth:`on_query` and :meth:`on_keys` never wait; :meth:`take` and :meth:`answer` are the
    replay's thread's. ``refused`` counts what a full queue turned away.
    """

    def __init__(self, size: int = CONTROL_QUEUE) -> None:
        self._queue: queue.Queue[PendingCommand] = queue.Queue(maxsize=size)
        self._lock = threading.Lock()  # held for an increment only
        self.refused = 0

    def on_query(self, query: Any) -> None:
        """A control query (on a Zenoh thread): queued to be answered later, or refused at once."""
        payload = query.payload.to_bytes() if query.payload is not None else b'{"op": "status"}'
        if len(payload) > MAX_PAYLOAD:
            pending = PendingCommand(None, error=f"command: expected a JSON object of at most {MAX_PAYLOAD} "
                                                 f"bytes, got {len(payload)}", query=query)
        else:
            try:
                pending = PendingCommand(parse_command(payload), query=query)
            except InputError as exc:
                pending = PendingCommand(None, error=str(exc), query=query)
        if not self._offer(pending):
            pending.error = (f"the replay is busy: {self._queue.maxsize} commands are waiting; this one was "
                             "refused, send it again")
            self.answer(pending, {})

    def on_keys(self, data: bytes) -> None:
        """Key presses (on the terminal's thread); a key that finds the queue full is dropped."""
        for cmd in commands_of_keys(data):
            self._offer(PendingCommand(cmd))

    def submit(self, command: ControlCommand) -> PendingCommand:
        """A command from a call (any thread): queued, its ``done`` set once the replay has carried
        it out (``reply``: the status, ``"error"`` if refused); refused at once if the queue is full."""
        pending = PendingCommand(command, done=threading.Event())
        if not self._offer(pending):
            pending.error = (f"the replay is busy: {self._queue.maxsize} commands are waiting; this one was "
                             "refused, send it again")
            self.answer(pending, {})
        return pending

    def _offer(self, pending: PendingCommand) -> bool:
        try:
            self._queue.put_nowait(pending)
            return True
        except queue.Full:
            with self._lock:
                self.refused += 1
            return False

    def take(self) -> PendingCommand | None:
        """The next waiting command, or None."""
        try:
            return self._queue.get_nowait()
        except queue.Empty:
            return None

    @staticmethod
    def answer(pending: PendingCommand, status: dict) -> None:
        """Reply to ``pending``'s query or call (if it came from one) with ``status`` and its error,
        if any."""
        reply = dict(status)
        if pending.error is not None:
            reply["error"] = pending.error
        if pending.done is not None:
            pending.reply = reply
            pending.done.set()
            return
        if pending.query is None:
            return
        try:
            pending.query.reply(pending.query.key_expr, json.dumps(reply).encode())
            pending.query.drop()  # the querier learns there is no more to come
        except Exception:  # a querier that gave up, a session closing: the replay goes on
            pass
