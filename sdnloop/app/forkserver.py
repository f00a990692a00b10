"""Start ``sdnloop`` commands as processes forked from a warm parent, not from a fresh interpreter.

A fresh ``python -m sdnloop SERVICE`` spends most of a short run's CPU importing (numpy, scipy,
pydantic, Zenoh, the cores: 0.6-0.9 CPU-s on a 2-core VM), and a demo starts five of them at once.
Like ``multiprocessing``'s forkserver, :class:`ForkServer` starts one server process that imports
the modules once and never starts a thread or opens a session; each :meth:`ForkServer.spawn` asks
it to ``fork``, and the child runs ``sdnloop ARGS`` (:func:`sdnloop.app.cli.main`) with the
caller's standard streams, environment and working directory. Forking is safe because the server
is single-threaded: Zenoh's runtime, BLAS's threads and the services' own threads are created in the
child, after the fork, as in a fresh process. The child is an OS process of its own: its own pid,
session (``start_new_session``), signals, real-time scheduling, CPU account; it exits as
``python -m sdnloop`` would (``atexit``, non-daemon threads joined, the exit code of ``main``).

The server reaps its children and reports each exit status to the :class:`ForkedProcess` that
stands for it (a small ``subprocess.Popen``: ``pid``, ``poll``, ``wait``, ``communicate``,
``send_signal``, ``returncode``, with ``-N`` for a child killed by signal ``N``). Requests travel
on a Unix socket pair, the child's descriptors with them (``SCM_RIGHTS``); each child has a socket
of its own on which the server writes ``pid N`` and then ``exit CODE``.

What differs from a fresh interpreter: modules are imported once, in the server's environment (the
variables read at import, such as ``OPENBLAS_NUM_THREADS``, are the server's: one BLAS thread), and
``sys.path`` is the server's.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import gc
import io
import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO, Any

#: What the server imports before its first fork: every command's modules and the numerics they use.
PRELOAD = (
    "sdnloop.app.cli", "sdnloop.app.service_commands", "sdnloop.app.plant_service", "sdnloop.app.recorder",
    "controller.service", "actuator.service", "pathsim.service", "controller.design.loop_design",
    "sdnloop.app.demo", "sdnloop.app.design_command", "sdnloop.app.sampling_command",
    "sdnloop.app.paper_command", "sdnloop.check.command", "sdnloop.log.convert", "sdnloop.log.recover",
    "sdnloop.offline.info", "sdnloop.offline.resim", "sdnloop.offline.simulate", "sdnloop.offline.sweep",
    "sdnloop.live.replay", "scipy.linalg", "scipy.optimize", "scipy.special", "scipy.stats",
)
_PR_SET_NAME = 15  # <linux/prctl.h>
#: The most bytes of one request (its JSON: the arguments, the environment, the working directory).
_MAX_REQUEST = 1 << 20


# -- the server ------------------------------------------------------------------------------------

def serve(control: socket.socket, preload: Sequence[str]) -> None:
    """Import ``preload``, then fork a child for each request on ``control`` until it closes."""
    for name in preload:
        __import__(name)
    status: dict[int, socket.socket] = {}  # child pid -> the socket its exit status goes to
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGCHLD, lambda *_: None)  # a handler, so that the wakeup fd is written
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is for the children and the caller
    open_control = True
    while open_control or status:
        waits = [control.fileno(), wake_r] if open_control else [wake_r]
        readable, _, _ = select.select(waits, [], [], 1.0)
        if wake_r in readable:
            with contextlib.suppress(BlockingIOError):
                os.read(wake_r, 4096)
        _reap(status)
        if open_control and control.fileno() in readable:
            try:
                msg, fds, _flags, _addr = socket.recv_fds(control, _MAX_REQUEST, 5)
            except OSError:
                msg, fds = b"", []
            if not msg:
                open_control = False  # the caller is gone: go on reaping the children it started
                continue
            reply = socket.socket(fileno=fds[0])
            named_r, named_w = os.pipe()
            pid = os.fork()
            if pid == 0:
                os.close(named_r)
                _child(json.loads(msg), fds[1:], keep=reply.fileno(), named=named_w)
            os.close(named_w)
            os.read(named_r, 1)  # the caller gets the pid once the child bears its name (or has died)
            os.close(named_r)
            for fd in fds[1:]:
                os.close(fd)
            status[pid] = reply
            with contextlib.suppress(OSError):
                reply.sendall(f"pid {pid}\n".encode())


def _reap(status: dict[int, socket.socket]) -> None:
    while status:
        try:
            pid, wstatus = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return
        reply = status.pop(pid, None)
        if reply is not None:
            with contextlib.suppress(OSError):
                reply.sendall(f"exit {os.waitstatus_to_exitcode(wstatus)}\n".encode())
            reply.close()


def _child(request: dict, fds: list[int], keep: int, named: int) -> None:
    """In the forked child: become ``sdnloop ARGS`` with the given streams; never returns."""
    code = 1
    try:
        signal.set_wakeup_fd(-1)
        for sig in (signal.SIGCHLD, signal.SIGTERM):
            signal.signal(sig, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.default_int_handler)  # as a fresh interpreter has it
        os.close(keep)  # the server's end of this child's status socket
        if request["new_session"]:
            os.setsid()
        _name_process(request["args"][0] if request["args"] else "sdnloop")
        os.write(named, b"!")  # named and in its own session: the caller may look at it now
        os.close(named)
        for target, fd in enumerate(fds):
            if fd != target:
                os.dup2(fd, target)
                os.close(fd)
        os.closerange(3, _fd_limit())  # nothing of the server's: its request socket, the others' status
        _standard_streams()
        os.chdir(request["cwd"])
        os.environ.clear()
        os.environ.update(request["env"])
        if os.environ.get("PYTHONFAULTHANDLER"):  # what a fresh interpreter reads at its start
            import faulthandler

            faulthandler.enable()
        sys.argv = [str(Path(__file__).resolve().parents[1] / "__main__.py"), *request["args"]]
        from sdnloop.app.cli import main

        try:
            code = main(request["args"])
        except SystemExit as exc:
            code = _exit_code(exc.code)
        except BaseException:  # what a fresh interpreter prints before it exits with 1
            traceback.print_exc()
            code = 1
        threading._shutdown()  # type: ignore[attr-defined]  # as at interpreter exit: join the threads
        atexit._run_exitfuncs()
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
    finally:
        os._exit(code)


def _name_process(name: str) -> None:
    """Give the child the command's name (``plant``, ``actuator``...) in ``ps`` and ``top``, and as
    ``/proc/PID/comm``: its command line is the server's. Linux only (``prctl(PR_SET_NAME)``); the
    threads it starts afterwards inherit the name, as a fresh process's inherit ``python``."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_NAME, ctypes.c_char_p(name.encode()[:15]), 0, 0, 0)
    except (OSError, AttributeError):
        pass


def _exit_code(code: object) -> int:
    """``sys.exit(code)``'s exit status (a message goes to stderr, as the interpreter does)."""
    if code is None:
        return 0
    if isinstance(code, int):
        return code & 0xFF
    print(code, file=sys.stderr)
    return 1


def _fd_limit() -> int:
    try:
        return min(os.sysconf("SC_OPEN_MAX"), 1 << 16)
    except (ValueError, OSError):
        return 4096


def _standard_streams() -> None:
    """New ``sys.stdin/stdout/stderr`` on descriptors 0-2, buffered as a fresh interpreter's are."""
    def text(fd: int, mode: str, line: bool) -> io.TextIOWrapper:
        raw = io.FileIO(fd, mode, closefd=False)
        buffered = io.BufferedReader(raw) if mode == "r" else io.BufferedWriter(raw)
        return io.TextIOWrapper(buffered, encoding=encoding, errors="backslashreplace" if fd == 2 else None,
                                line_buffering=line, write_through=fd == 2)

    encoding = getattr(sys.__stdout__, "encoding", None) or "utf-8"

    sys.stdin = text(0, "r", False)
    sys.stdout = text(1, "w", os.isatty(1))
    sys.stderr = text(2, "w", True)


def _server_main() -> None:
    control = socket.socket(fileno=int(sys.argv[1]))
    serve(control, sys.argv[2:])


# -- the caller ------------------------------------------------------------------------------------

_Stream = int | IO[Any] | None


class ForkServer:
    """A warm server process that forks ``sdnloop`` commands (see the module's docstring).

    Started on first use; :meth:`close` (or the caller's exit) ends it, and the children it started
    run on to their own end, as children of a ``subprocess.Popen`` caller would.
    """

    def __init__(self, preload: Sequence[str] = PRELOAD, env: Mapping[str, str] | None = None, *,
                 here: bool = False) -> None:
        """``here``: fork the server from this process at once, once it has imported ``preload``,
        rather than start a fresh interpreter that imports them again (a demo spares 0.8 CPU-s so,
        more when it is itself a warm parent's child); only while this process runs one thread,
        else (and by default) the fresh interpreter, on first use. The children inherit this
        process as it is: make the server before any object whose finalizer must not run in them
        at their exit (a ``TemporaryDirectory``'s would remove the caller's folder)."""
        self._preload = tuple(preload)
        self._env = dict(os.environ if env is None else env)
        self._lock = threading.Lock()
        self._control: socket.socket | None = None
        self._server: subprocess.Popen | None = None  # reaped by subprocess once it has ended
        self._forked: int | None = None  # a server forked from here: its pid, reaped by close()
        if here and threading.active_count() == 1:
            self._fork_here()

    def _fork_here(self) -> None:
        for name in self._preload:
            __import__(name)
        mine, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        pid = os.fork()
        if pid == 0:  # the server: as a fresh one would be, in its own session, stdin closed
            code = 1
            try:
                mine.close()
                os.setsid()
                gc.enable()  # as in a fresh interpreter, whatever this process had paused
                for sig in (signal.SIGTERM, signal.SIGHUP):
                    signal.signal(sig, signal.SIG_DFL)
                null = os.open(os.devnull, os.O_RDONLY)
                os.dup2(null, 0)
                os.close(null)
                os.closerange(3, theirs.fileno())  # nothing of this process's but the streams
                os.closerange(theirs.fileno() + 1, _fd_limit())
                serve(theirs, ())
                code = 0
            finally:
                os._exit(code)
        theirs.close()
        self._control, self._forked = mine, pid
        atexit.register(self.close)

    def _started(self) -> socket.socket:
        if self._control is None:
            mine, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            env = {**self._env, "OPENBLAS_NUM_THREADS": self._env.get("OPENBLAS_NUM_THREADS", "1")}
            self._server = subprocess.Popen(
                [sys.executable, "-c", "from sdnloop.app.forkserver import _server_main; _server_main()",
                 str(theirs.fileno()), *self._preload],
                pass_fds=[theirs.fileno()], env=env, stdin=subprocess.DEVNULL, start_new_session=True)
            theirs.close()
            self._control = mine
            atexit.register(self.close)
        return self._control

    def spawn(self, args: Sequence[str], *, stdin: _Stream = None, stdout: _Stream = None,
              stderr: _Stream = None, env: Mapping[str, str] | None = None,
              cwd: str | os.PathLike | None = None, start_new_session: bool = False,
              text: bool = False) -> ForkedProcess:
        """``sdnloop ARGS`` as a forked child; the streams as ``subprocess.Popen`` takes them
        (``None``: this process's own, ``subprocess.PIPE``, ``subprocess.DEVNULL``, a file or a
        descriptor; ``stderr=subprocess.STDOUT`` too)."""
        ours: dict[str, int] = {}
        theirs: list[int] = []
        for i, (name, spec) in enumerate((("stdin", stdin), ("stdout", stdout), ("stderr", stderr))):
            if spec is None:
                theirs.append(os.dup(i))
            elif spec == subprocess.PIPE:
                r, w = os.pipe()
                ours[name], child = (w, r) if i == 0 else (r, w)
                theirs.append(child)
            elif spec == subprocess.DEVNULL:
                theirs.append(os.open(os.devnull, os.O_RDONLY if i == 0 else os.O_WRONLY))
            elif spec == subprocess.STDOUT and i == 2:
                theirs.append(os.dup(theirs[1]))
            else:
                theirs.append(os.dup(spec if isinstance(spec, int) else spec.fileno()))
        mine, reply = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        request = {"args": list(args), "env": dict(os.environ if env is None else env),
                   "cwd": str(cwd if cwd is not None else os.getcwd()), "new_session": start_new_session}
        try:
            with self._lock:
                socket.send_fds(self._started(), [json.dumps(request).encode()], [reply.fileno(), *theirs])
        finally:
            reply.close()
            for fd in theirs:  # the child's copies: the server holds its own now
                os.close(fd)
        return ForkedProcess(list(args), mine, ours, text)

    def close(self, wait_s: float = 0.0) -> None:
        """Start no more children: the server ends once the last child it started has ended (its
        children run on, as a ``Popen`` caller's do). ``wait_s``: wait that long for the server to
        end, so that its CPU and its children's count in this process's ``RUSAGE_CHILDREN``."""
        with self._lock:
            if self._control is not None:
                self._control.close()
                self._control = None
            if self._server is not None and wait_s > 0:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    self._server.wait(timeout=wait_s)
            if self._forked is not None:
                end = time.monotonic() + wait_s
                while True:
                    try:
                        pid, _ = os.waitpid(self._forked, os.WNOHANG)
                    except ChildProcessError:
                        pid = self._forked
                    if pid or time.monotonic() >= end:
                        break
                    time.sleep(0.01)
                if pid:
                    self._forked = None


class ForkedProcess:
    """A child of a :class:`ForkServer`, used as a ``subprocess.Popen`` is."""

    def __init__(self, args: list[str], status: socket.socket, pipes: dict[str, int], text: bool) -> None:
        self.args = args
        self.returncode: int | None = None
        self._status = status
        self._buf = b""
        mode = {"stdin": "w", "stdout": "r", "stderr": "r"}
        self.stdin: IO[Any] | None = None
        self.stdout: IO[Any] | None = None
        self.stderr: IO[Any] | None = None
        for name, fd in pipes.items():
            setattr(self, name, open(fd, mode[name] + ("" if text else "b")))  # noqa: SIM115
        self._text = text
        self._readers: dict[str, threading.Thread] = {}
        self._read: dict[str, list[Any]] = {}
        line = self._line(None)
        assert line is not None and line.startswith("pid "), line  # the server's first word on a child
        self.pid = int(line.removeprefix("pid "))
        try:  # readable once the child has ended, before the server has told us how
            self._pidfd: int | None = os.pidfd_open(self.pid)
        except ProcessLookupError:  # ended and reaped already: its status is on the way
            self._pidfd = None

    def _line(self, timeout: float | None) -> str | None:
        """The next line from the server; None if none came within ``timeout``."""
        end = None if timeout is None else time.monotonic() + timeout
        while b"\n" not in self._buf:
            left = None if end is None else max(0.0, end - time.monotonic())
            readable, _, _ = select.select([self._status], [], [], left)
            if not readable:
                return None
            chunk = self._status.recv(4096)
            if not chunk:
                raise ChildProcessError(f"lost the fork server while sdnloop {' '.join(self.args)} ran")
            self._buf += chunk
        line, _, self._buf = self._buf.partition(b"\n")
        return line.decode()

    def poll(self) -> int | None:
        """The exit code if the child has ended, else None (as ``Popen.poll``: a child that has
        ended has an exit code, even before the server has reaped it)."""
        ended = self._pidfd is None or bool(select.select([self._pidfd], [], [], 0)[0])
        try:
            return self.wait(None if ended else 0.0)
        except subprocess.TimeoutExpired:
            return None

    def wait(self, timeout: float | None = None) -> int:
        """The exit code, once the child ended; ``subprocess.TimeoutExpired`` after ``timeout``."""
        if self.returncode is None:
            line = self._line(timeout)
            if line is None:
                raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
            self.returncode = int(line.removeprefix("exit "))
            self._status.close()
            if self._pidfd is not None:
                os.close(self._pidfd)
                self._pidfd = None
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, sig)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)

    def communicate(self, input: bytes | str | None = None, timeout: float | None = None) -> tuple[Any, Any]:
        """Send ``input``, read the output pipes to their end and wait for the exit, as Popen does."""
        if self.stdin is not None and "stdin" not in self._readers:
            self._readers["stdin"] = threading.Thread(target=self._feed, args=(input,), daemon=True)
            self._readers["stdin"].start()
        for name in ("stdout", "stderr"):
            pipe = getattr(self, name)
            if pipe is not None and name not in self._readers:
                self._read[name] = []
                self._readers[name] = threading.Thread(target=self._drain, args=(pipe, self._read[name]),
                                                       daemon=True)
                self._readers[name].start()
        end = None if timeout is None else time.monotonic() + timeout
        for thread in self._readers.values():
            thread.join(None if end is None else max(0.0, end - time.monotonic()))
            if thread.is_alive():
                raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
        self.wait(None if end is None else max(0.0, end - time.monotonic()))
        out = [self._joined(name) for name in ("stdout", "stderr")]
        return out[0], out[1]

    def _joined(self, name: str) -> Any:
        if name not in self._read:
            return None
        parts: list[Any] = self._read[name]
        return "".join(parts) if self._text else b"".join(parts)

    def _feed(self, data: bytes | str | None) -> None:
        assert self.stdin is not None
        with contextlib.suppress(BrokenPipeError, OSError):
            if data:
                self.stdin.write(data)
            self.stdin.close()

    @staticmethod
    def _drain(pipe: IO[Any], into: list) -> None:
        with contextlib.suppress(OSError, ValueError):
            for chunk in iter(lambda: pipe.read(65536), pipe.read(0)):
                into.append(chunk)
            pipe.close()


def run(server: ForkServer, args: Sequence[str], *, input: bytes | str | None = None,
        capture_output: bool = False, timeout: float | None = None, text: bool = False,
        check: bool = False, **kwargs: Any) -> subprocess.CompletedProcess:
    """``subprocess.run`` of ``sdnloop ARGS`` through ``server``."""
    if capture_output:
        kwargs.setdefault("stdout", subprocess.PIPE)
        kwargs.setdefault("stderr", subprocess.PIPE)
    if input is not None:
        kwargs.setdefault("stdin", subprocess.PIPE)
    proc = server.spawn(args, text=text, **kwargs)
    try:
        out, err = proc.communicate(input, timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        raise
    completed = subprocess.CompletedProcess(args, proc.wait(), out, err)
    if check:
        completed.check_returncode()
    return completed
