"""A replay from Python: :func:`replay` plays a run log again as ``sdnloop replay`` does (every
record on the Zenoh key its service sent it on, spaced as logged, and served live to Foxglove with
``port=``), in a thread of this process, and returns a :class:`Replay` handle that drives it:
``play()``, ``pause()``, ``step()``, ``seek(t)``, ``speed = x``, ``status()``, ``wait()``, ``stop()``.

The handle's calls are the commands the terminal's keys and the control query
(``sdnloop/<loop>/replay/control``) give the command line's replay: each is carried out by the
replay's thread, and the call returns the status it answers with.
"""

from __future__ import annotations

import argparse
import json
import os
import threading
from collections.abc import Iterable
from types import TracebackType
from typing import Any

from sdnloop.api.live import foxglove_endpoint
from sdnloop.errors import InputError, SdnloopError
from sdnloop.live.replay import CONNECT_WAIT_S, PreparedReplay, configure_replay
from sdnloop.live.replay_control import parse_command
from sdnloop.log.reader import RunLog
from sdnloop.service.stop import StopFlag

__all__ = ["Replay", "replay"]


class Replay:
    """A replay playing in a thread of its own (:func:`replay`); a context manager that stops it.

    Every call that drives it returns its status as the control query answers it: ``state``
    (``playing``, ``paused``, ``finished``), ``position_s``, ``start_s``, ``end_s`` (model seconds of
    the run), ``rate``, ``sent``, ``passes_done``, ``passes``.
    """

    def __init__(self, prepared: PreparedReplay, stop: StopFlag) -> None:
        self._prepared, self._stop = prepared, stop
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._play, name="sdnloop-replay", daemon=True)
        self._thread.start()

    def wait_session(self, timeout: float) -> None:
        """Wait until its session is open (with ``connect``: holds a link to a peer or router); the
        replay's error if it failed first."""
        self._prepared.player.session_up.wait(timeout)
        if self._error is not None:
            self._thread.join(timeout)
            raise self._error

    def _play(self) -> None:
        try:
            self._prepared.play(terminal=False)
        except BaseException as exc:  # handed to the caller by wait() and stop()
            self._error = exc
        finally:
            self._prepared.player.session_up.set()  # a failure before the session opened ends that wait

    @property
    def url(self) -> str | None:
        """The live view's WebSocket address (``port=``), else None."""
        return self._prepared.live_url

    @property
    def running(self) -> bool:
        """Whether it still plays (or waits, paused)."""
        return self._thread.is_alive()

    def _command(self, command: dict[str, Any], timeout: float = 30.0) -> dict[str, Any]:
        cmd = parse_command(json.dumps(command).encode())  # a bad value: InputError naming the field
        if not self._thread.is_alive():
            raise SdnloopError("replay: it has ended; start another")
        pending = self._prepared.player.commands.submit(cmd)
        assert pending.done is not None
        if not pending.done.wait(timeout):
            raise SdnloopError(f"replay: no answer to {command['op']} within {timeout:g} s")
        reply = dict(pending.reply or {})
        error = reply.pop("error", None)
        if error is not None:
            ended_or_busy = "ended" in error or "busy" in error
            raise SdnloopError(f"replay: {error}") if ended_or_busy else InputError(error)
        return reply

    def play(self) -> dict[str, Any]:
        """Resume (or start, if it began paused)."""
        return self._command({"op": "resume"})

    def pause(self) -> dict[str, Any]:
        """Pause: nothing more is sent until :meth:`play` or :meth:`step`."""
        return self._command({"op": "pause"})

    def step(self) -> dict[str, Any]:
        """Send the next record and stay paused."""
        return self._command({"op": "step"})

    def seek(self, t: float | str | None = None, *, by: float | str | None = None) -> dict[str, Any]:
        """Go to model second ``t`` of the run (or ``"30k"``: period 30, ``"2.5w"``: wall seconds
        from the log's first record), or ``by`` model seconds on (negative: back).

        Parameters
        ----------
        t : float or str, optional
        by : float or str, optional
            One of the two.

        Returns
        -------
        dict
            The status after the seek.
        """
        if (t is None) == (by is None):
            raise InputError("seek: expected t (a model second, '30k', '2.5w') or by (model seconds on)")
        return self._command({"op": "seek", "t": t} if t is not None else {"op": "seek", "by": by})

    @property
    def speed(self) -> float:
        """The speed factor (2: twice as fast as logged); set it to change the pace while it plays."""
        return float(self.status()["rate"])

    @speed.setter
    def speed(self, rate: float) -> None:
        self._command({"op": "rate", "rate": rate})

    def status(self) -> dict[str, Any]:
        """Where it is, as the control query's ``{"op": "status"}`` answers."""
        return self._command({"op": "status"})

    def wait(self, timeout: float | None = None) -> dict[str, Any]:
        """Wait for it to end by itself (its window played ``passes`` times; never with ``loop``).

        Parameters
        ----------
        timeout : float, optional
            Wall seconds to wait at the most (default: until it ends).

        Returns
        -------
        dict
            Its summary, what ``sdnloop replay --json`` prints.

        Raises
        ------
        SdnloopError
            Still playing after ``timeout``, or it failed.
        """
        self._thread.join(timeout)
        if self._thread.is_alive():
            raise SdnloopError(f"replay: still playing after {timeout:g} s")
        return self.summary

    def stop(self, timeout: float = 30.0) -> dict[str, Any]:
        """Stop it between two records, as Ctrl-C stops the command, and return its summary.

        Parameters
        ----------
        timeout : float, default 30
            Wall seconds to wait for its thread.

        Returns
        -------
        dict
            Its summary, what ``sdnloop replay --json`` prints.
        """
        self._stop.set()
        return self.wait(timeout)

    @property
    def summary(self) -> dict[str, Any]:
        """Its summary once it has ended (what ``sdnloop replay --json`` prints)."""
        if self._thread.is_alive():
            raise SdnloopError("replay: still playing; wait() or stop() it first")
        if self._error is not None:
            raise self._error
        return self._prepared.result().payload

    def __enter__(self) -> Replay:
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self._stop.set()
        self._thread.join(30.0)

    def __repr__(self) -> str:
        return f"Replay({self._prepared.args.log!r}, {'playing' if self.running else 'ended'})"


def replay(log: str | os.PathLike[str] | RunLog, *, port: int | str | None = None, speed: float = 1.0,
           loop: bool = False, passes: int | None = None, paused: bool = False,
           start_offset: float | str | None = None, duration: float | str | None = None,
           topics: Iterable[str] | None = None, exclude: Iterable[str] | None = None, wire: bool = False,
           start_delay: float = 0.5, connect: str | Iterable[str] = (),
           listen: str | Iterable[str] = ()) -> Replay:
    """Play a run log again, in a thread, and return the handle that drives it (``sdnloop replay``).

    Parameters
    ----------
    log : path or RunLog
        The run log (a read one: its file).
    port : int or str, optional
        Serve every record, as it goes out, to Foxglove over its WebSocket protocol (``--foxglove``):
        a port on loopback, or ``"HOST:PORT"``; the ``live`` extra. :attr:`Replay.url` says where.
    speed : float, default 1
        The speed factor (``--rate``).
    loop : bool, default False
        Start again at the end, until :meth:`Replay.stop` (``--loop``).
    passes : int, optional
        Play the window this many times (default 1; with ``loop``, forever).
    paused : bool, default False
        Start paused: nothing is sent until :meth:`Replay.play` or :meth:`Replay.step`.
    start_offset, duration : float or str, optional
        The window ``[start_offset, start_offset + duration)``: model seconds of the run from its
        ``t0`` (``30``), periods (``"30k"``) or wall seconds from the first record (``"3w"``).
    topics, exclude : iterable of str, optional
        Only these topics, or all but these (shell patterns, ``"/flow/*"``).
    wire : bool, default False
        Also send the samples and delivered copies as wire packets.
    start_delay : float, default 0.5
        Wall seconds to let subscribers connect before the first record.
    connect, listen : str or iterable of str
        Zenoh endpoints of its session (``--connect``, ``--listen``); with ``connect``, a replay
        that finds no peer or router there within 5 s sends nothing.

    Returns
    -------
    Replay
        Playing (or paused).

    Raises
    ------
    InputError
        A bad value (naming it), a window with no record, or ``connect`` reaching no one.
    LogError
        The log cannot be read.
    """
    parser = argparse.ArgumentParser(prog="replay")
    configure_replay(parser)
    path = log.path if isinstance(log, RunLog) else os.fspath(log)
    args = parser.parse_args(["--", path])  # the command's defaults, then the values given here
    if isinstance(speed, bool) or not isinstance(speed, int | float):
        raise InputError(f"speed: expected a number > 0, got {speed!r}")
    args.rate, args.loop, args.passes, args.start_paused = float(speed), loop, passes, paused
    args.start_offset = None if start_offset is None else str(start_offset)
    args.duration = None if duration is None else str(duration)
    args.topics = None if topics is None else list(topics)
    args.exclude = None if exclude is None else list(exclude)
    args.wire, args.start_delay = wire, start_delay
    args.connect = [connect] if isinstance(connect, str) else list(connect)
    args.listen = [listen] if isinstance(listen, str) else list(listen)
    args.foxglove = None if port is None else foxglove_endpoint(port)
    stop = StopFlag(install=False)
    handle = Replay(PreparedReplay(args, stop), stop)
    handle.wait_session(CONNECT_WAIT_S + 30.0)  # with connect, no peer there is this call's error
    return handle
