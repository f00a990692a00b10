"""The demo's children: the five services as OS processes, each with its own Zenoh peer on loopback.

Each child is forked from one warm parent (:mod:`sdnloop.app.forkserver`) that imported the
services' modules once, so five services cost one import, not five (0.6-0.9 CPU-s each on 2 cores).

All five start at once, each listening on its own loopback port and connecting to the ones before
it in :data:`ORDER` and to the launcher's own session, which sees each child's ready token
(:mod:`sdnloop.service.ready`): the start is over once every child said it can take part. The
plant waits for the others' tokens too, then picks ``t0 = now + start delay`` and answers their
requests for it on the start key (:mod:`sdnloop.service.start`): the order in which the children
come up does not matter. Ctrl-C stops every child (the recorder last, so the log is finalised); a
child that dies is named.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import zenoh

from sdnloop.app.forkserver import ForkedProcess, ForkServer
from sdnloop.errors import SdnloopError
from sdnloop.service.ready import ready_names, wait_started
from sdnloop.session import SessionOptions, free_port, open_session
from sdnloop.wire import KEYS_ENV_VAR, new_keys

#: Start order: the recorder first, the plant last (it fixes t0 once the others are ready).
ORDER = ("record", "controller", "pathsim", "actuator", "plant")
#: Wall seconds the children may take to be ready (import, design, session) before the demo gives
#: up; the plant waits as long for the others.
READY_TIMEOUT_S = 60.0
#: What the children's warm parent imports: the services and the numerics they use.
SERVICE_PRELOAD = ("sdnloop.app.service_commands", "sdnloop.app.plant_service", "sdnloop.app.recorder",
                   "controller.service", "controller.design.loop_design", "actuator.service",
                   "pathsim.service", "scipy.linalg", "scipy.special")


class Launcher:
    """Start the five services of loop ``loop`` (``m`` flows) in :data:`ORDER`, each listening on a
    fresh loopback port, and wait until each is ready."""

    def __init__(self, common: list[str], extra: dict[str, list[str]], *, loop: str, m: int,
                 keys: Path | None = None, forks: ForkServer | None = None) -> None:
        self.common = common
        self.extra = extra
        self.loop = loop
        self.m = m
        self.ports: dict[str, int] = {}
        self.procs: dict[str, ForkedProcess] = {}
        self.errfiles: dict[str, Path] = {}
        self.summaries: dict[str, dict] = {}
        self._watch: zenoh.Session | None = None  # sees the children's ready tokens
        self._tmp = tempfile.TemporaryDirectory(prefix="sdnloop-demo-")
        self.env = dict(os.environ)
        if keys is None:  # a fresh key per role and run, never logged
            keys = Path(self._tmp.name) / "keys"
            new_keys(keys)
        self.env[KEYS_ENV_VAR] = str(keys)
        self.env.setdefault("RUST_LOG", "error")
        # several loops' launchers may share one warm parent (each child gets its launcher's env)
        self._own_forks = forks is None
        self._forks = ForkServer(SERVICE_PRELOAD, env=self.env) if forks is None else forks

    def start_all(self) -> None:
        watch_port = free_port()
        self._watch = open_session(SessionOptions(listen=[f"tcp/127.0.0.1:{watch_port}"]))
        for name in ORDER:
            port = free_port()
            cmd = [name, "--json", *self.common, *self.extra[name],
                   "--listen", f"tcp/127.0.0.1:{port}", "--connect", f"tcp/127.0.0.1:{watch_port}"]
            for earlier in self.ports.values():
                cmd += ["--connect", f"tcp/127.0.0.1:{earlier}"]
            if name == "plant":
                cmd += ["--wait-ready", repr(READY_TIMEOUT_S)]
            err = Path(self._tmp.name) / f"{name}.err"
            self.errfiles[name] = err
            with err.open("wb") as err_file:
                self.procs[name] = self._forks.spawn(cmd, stdout=subprocess.PIPE, stderr=err_file,
                                                     env=self.env, start_new_session=True)
            self.ports[name] = port
        end = time.monotonic() + READY_TIMEOUT_S
        for name in ORDER:
            self._wait_ready(name, max(0.0, end - time.monotonic()))

    def _wait_ready(self, name: str, timeout_s: float) -> None:
        """Wait for ``name``'s ready tokens; a child that exits first is named with its last words."""
        assert self._watch is not None  # opened by start_all
        proc = self.procs[name]
        missing = wait_started(self._watch, self.loop, proc, ready_names(name, self.m), timeout_s)
        if missing and proc.poll() is not None:
            raise SdnloopError(f"demo: {name} exited with {proc.returncode} while starting: "
                               f"{self.last_words(name)}")
        if missing:
            raise SdnloopError(f"demo: {name} was not ready within {timeout_s:g} s "
                               f"(no ready token {', '.join(missing)})")

    def wait_all(self, timeout_s: float, interrupted_by: Callable[[], bool] = lambda: False) -> bool:
        """Wait for every child to end by itself; True if Ctrl-C cut the run short: one that comes
        while it waits, or one the caller's own handler took before (``interrupted_by()``: the
        signal may come between the caller's last look and this handler)."""
        interrupted = False
        got_sigint = [False]

        def on_sigint(*_):
            got_sigint[0] = True

        previous = signal.signal(signal.SIGINT, on_sigint)
        try:
            end = time.monotonic() + timeout_s
            while time.monotonic() < end:
                if (got_sigint[0] or interrupted_by()) and not interrupted:
                    interrupted = True
                    self.stop_loop_services()
                    end = time.monotonic() + 15.0
                codes = {n: p.poll() for n, p in self.procs.items()}
                if any(c not in (None, 0) for c in codes.values()) and not interrupted:
                    return False  # a child died: shutdown() stops the rest
                if all(c is not None for c in codes.values()):
                    return interrupted
                time.sleep(0.05)
            return interrupted
        finally:
            signal.signal(signal.SIGINT, previous)

    def stop_loop_services(self) -> None:
        for name in ORDER[::-1]:
            if name != "record" and self.procs[name].poll() is None:
                self.procs[name].send_signal(signal.SIGINT)

    def shutdown(self) -> None:
        """Stop whatever still runs: the loop services, then the recorder (it finalises the log)."""
        self.stop_loop_services()
        for name in ORDER[::-1]:
            if name == "record":
                continue
            _wait(self.procs[name], 10.0)
        rec = self.procs.get("record")
        if rec is not None and rec.poll() is None:
            _wait(rec, 3.0)  # it stops by itself once every source said "stopped"
            if rec.poll() is None:
                rec.send_signal(signal.SIGTERM)  # it writes out its backlog, then finalises
                _wait(rec, 60.0)
        for name, proc in self.procs.items():
            self.summaries[name] = summary_of(proc)
        if self._watch is not None:
            self._watch.close()
            self._watch = None
        if self._own_forks:  # the children have ended: so does their parent (its CPU is the demo's)
            self._forks.close(wait_s=5.0)

    def failed(self) -> list[tuple[str, int]]:
        return [(n, p.returncode) for n, p in self.procs.items() if p.returncode not in (0, None)
                and p.returncode != -signal.SIGINT]

    def last_words(self, name: str) -> str:
        return last_line(self.errfiles[name])


def summary_of(proc: ForkedProcess | subprocess.Popen) -> dict:
    """A child's summary, the last line of its ``--json`` output (killed first if it still runs)."""
    if proc.poll() is None:
        proc.kill()
        proc.wait()
    out = proc.stdout.read() if proc.stdout else b""
    if proc.stdout:
        proc.stdout.close()
    try:
        return json.loads(out.decode().strip().splitlines()[-1])
    except (ValueError, IndexError):
        return {}


def last_line(path: Path) -> str:
    """The last line a child wrote to its error file (its one-line error, if it failed)."""
    try:
        lines = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return "(no output)"
    return lines[-1] if lines else "(no output)"


def _wait(proc: ForkedProcess, timeout_s: float) -> None:
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=timeout_s)


