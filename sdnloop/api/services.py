"""The services by hand from Python: :func:`start_service` starts one of ``sdnloop plant``,
``controller``, ``pathsim``, ``actuator``, ``record``, ``router`` (or ``links``) as the command line
starts it by hand, one terminal each, and returns a :class:`Service` handle.

Each service is a process of its own, whoever starts it: the call starts the command as a child of
this interpreter. The handle waits for it to be able to take part as the demo's launcher waits:
the service also connects to a Zenoh session of the handle's, on loopback, and the handle waits for
its ready tokens (:func:`sdnloop.service.ready.wait_started`: event driven, cut short if the
service exits first); a router, which declares none, is ready once it says it listens. A notebook
can so start a run's services one by one, in any order, as the README's recipe does, and read the
recorder's log once it has ended.
"""

from __future__ import annotations

import collections
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
from collections.abc import Iterable
from pathlib import Path
from types import TracebackType
from typing import Any

from sdnloop.api.live import command_error
from sdnloop.api.loop import Loop
from sdnloop.errors import InputError, SdnloopError
from sdnloop.scenario import Scenario, load_scenario, scenario_toml
from sdnloop.service.ready import ready_names, wait_started
from sdnloop.session import SessionOptions, free_port, open_session

__all__ = ["SERVICES", "Service", "start_service"]

#: The services :func:`start_service` starts: the loop's five, the shared links, and a router.
SERVICES = ("record", "controller", "pathsim", "actuator", "plant", "links", "router")


def _flag(name: str, value: Any) -> list[str]:
    """A keyword argument as its command's flag: ``wait_ready=30`` is ``--wait-ready 30``, ``True``
    a bare flag, ``False`` or None none, a list or tuple the flag once per item."""
    flag = "--" + name.replace("_", "-")
    if value is None or value is False:
        return []
    if value is True:
        return [flag]
    if isinstance(value, list | tuple):
        return [part for item in value for part in (flag, str(item))]
    return [flag, repr(value) if isinstance(value, float) else str(value)]


class Service:
    """One service started by :func:`start_service`: a process, its readiness and its summary.

    A context manager: leaving the block stops the service (:meth:`stop`) if it still runs.

    Attributes
    ----------
    name : str
        The command (``plant``, ``record``, ...).
    argv : list of str
        The command line it runs.
    loop : str or None
        The loop whose ready tokens it declares (``links`` for the links; None: a router).
    """

    def __init__(self, name: str, argv: list[str], loop: str | None, ready: list[str], work: Path) -> None:
        self.name, self.argv, self.loop = name, argv, loop
        self._ready = ready
        self._work = work
        self._summary: dict[str, Any] | None = None
        self._stderr: collections.deque[str] = collections.deque(maxlen=200)
        self._listening = threading.Event()
        watch_port = free_port()
        # the handle's own session, which the service connects to: it sees the service's ready tokens
        self._watch = open_session(SessionOptions(listen=[f"tcp/127.0.0.1:{watch_port}"])) if ready else None
        connect = ["--connect", f"tcp/127.0.0.1:{watch_port}"] if ready else []
        env = dict(os.environ)
        env.setdefault("RUST_LOG", "error")
        self._proc = subprocess.Popen([sys.executable, "-m", "sdnloop", name, "--json", *argv, *connect],
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
                                      start_new_session=True)
        self._reader = threading.Thread(target=self._read_stderr, name=f"sdnloop-{name}-stderr", daemon=True)
        self._reader.start()

    def _read_stderr(self) -> None:
        assert self._proc.stderr is not None
        for raw in self._proc.stderr:
            line = raw.decode(errors="replace").rstrip("\n")
            self._stderr.append(line)
            if ": listening on " in line:
                self._listening.set()
        self._listening.set()  # it ended: nothing more to wait for

    @property
    def pid(self) -> int:
        """The service's process id."""
        return self._proc.pid

    @property
    def returncode(self) -> int | None:
        """Its exit code once it has ended (0: a clean stop, 2: bad input), else None."""
        return self._proc.poll()

    @property
    def stderr(self) -> list[str]:
        """The last lines it wrote to stderr (its progress lines, its one-line error)."""
        return list(self._stderr)

    @property
    def summary(self) -> dict[str, Any] | None:
        """What it printed as ``--json`` when it ended (its counts; the recorder's ``out``), else None."""
        if self._summary is None and self._proc.poll() is not None and self._proc.stdout is not None:
            lines = self._proc.stdout.read().decode(errors="replace").strip().splitlines()
            self._proc.stdout.close()
            try:
                self._summary = json.loads(lines[-1]) if lines else {}
            except ValueError:
                self._summary = {}
        return self._summary

    def _failure(self) -> SdnloopError:
        self._reader.join(5.0)  # its last words, once the pipe has closed
        return command_error("\n".join(self._stderr), self._proc.returncode or 1, f"{self.name}")

    def wait_ready(self, timeout: float = 60.0) -> Service:
        """Wait until the service can take part: its ready tokens are up (a router: it listens).

        Parameters
        ----------
        timeout : float, default 60
            Wall seconds to wait at the most.

        Returns
        -------
        Service
            This handle, ready.

        Raises
        ------
        InputError
            It exited with its one line of bad input (exit 2).
        SdnloopError
            It exited otherwise first, or was not ready in ``timeout`` (it still runs then).
        """
        if self._watch is None:
            self._listening.wait(timeout)
            missing = [] if self._proc.poll() is None and self._listening.is_set() else [self.name]
        else:
            assert self.loop is not None
            missing = wait_started(self._watch, self.loop, self._proc, self._ready, timeout)
        if missing and self._proc.poll() is not None:
            raise self._failure()
        if missing:
            raise SdnloopError(f"{self.name}: not ready within {timeout:g} s (no ready token "
                               f"{', '.join(missing)})")
        return self

    def wait(self, timeout: float | None = None) -> int:
        """Wait for the service to end by itself (a loop service after its steps; the recorder once
        every service it records has stopped).

        Parameters
        ----------
        timeout : float, optional
            Wall seconds to wait at the most (default: as long as it runs).

        Returns
        -------
        int
            Its exit code.

        Raises
        ------
        InputError
            It exited with its one line of bad input (exit 2).
        SdnloopError
            It failed, or still runs after ``timeout``.
        """
        try:
            code = self._proc.wait(timeout)
        except subprocess.TimeoutExpired:
            raise SdnloopError(f"{self.name}: still running after {timeout:g} s") from None
        self._close()
        if code not in (0, -signal.SIGINT, 130):
            raise self._failure()
        return code

    def stop(self, timeout: float = 30.0) -> int:
        """Stop the service as Ctrl-C does (SIGINT: its summary printed, its log records complete);
        killed if it has not ended after ``timeout`` wall seconds.

        Parameters
        ----------
        timeout : float, default 30

        Returns
        -------
        int
            Its exit code.
        """
        if self._proc.poll() is None:
            self._proc.send_signal(signal.SIGINT)
            try:
                self._proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        self._close()
        return self._proc.returncode

    def _close(self) -> None:
        if self._watch is not None:
            self._watch.close()
            self._watch = None
        shutil.rmtree(self._work, ignore_errors=True)  # the scenario it was given, read at its start

    def __enter__(self) -> Service:
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    def __repr__(self) -> str:
        state = "running" if self.returncode is None else f"exit {self.returncode}"
        return f"Service({self.name!r}, pid={self.pid}, {state})"


def _scenario_of(scenario: Loop | Scenario | str | os.PathLike[str], work: Path) -> tuple[Path, Scenario]:
    if isinstance(scenario, Loop):
        scenario = scenario.scenario
    if isinstance(scenario, Scenario):
        path = work / "scenario.toml"
        path.write_text(scenario_toml(scenario), encoding="utf-8")
        return path, scenario
    path = Path(scenario).resolve()
    return path, load_scenario(path)


def start_service(name: str, scenario: Loop | str | os.PathLike[str] | None = None, *,
                  connect: str | Iterable[str] = (), listen: str | Iterable[str] = (),
                  steps: int | None = None, keys: str | os.PathLike[str] | None = None,
                  **flags: Any) -> Service:
    """Start one service as ``sdnloop NAME --scenario FILE ...`` does, a process of its own.

    Parameters
    ----------
    name : str
        ``record``, ``controller``, ``pathsim``, ``actuator``, ``plant`` (the loop's services),
        ``links`` (the links of a shared scenario) or ``router``.
    scenario : Loop or path, optional
        The loop (or its scenario file), the same for every service of a run; not for a router.
    connect, listen : str or iterable of str
        Zenoh endpoints, ``"tcp/127.0.0.1:7501"`` (``--connect``, ``--listen``).
    steps : int, optional
        Control periods to run (default the scenario's ``run.steps``).
    keys : path, optional
        The key directory the service signs with (``--keys``; default ``$SDNLOOP_KEYS`` or the
        scenario's ``[security] keys``); ``no_auth=True`` runs without.
    **flags
        Any other flag of the command, its name with ``_`` for ``-``: ``wait_ready=30``,
        ``out="run.mcap"``, ``watchdog=10``, ``t0=...``, ``join=True``, ``loop="loop2"``,
        ``flows=[1, 3]`` (a shaper of some flows only: it is ready once those are).

    Returns
    -------
    Service
        Running; :meth:`Service.wait_ready` waits until it can take part.

    Raises
    ------
    InputError
        Not a service, no scenario for a loop service (or one for a router), or a bad scenario.
        What the command itself refuses comes from :meth:`Service.wait_ready` or
        :meth:`Service.wait` (it exits 2 with one line).
    """
    if name not in SERVICES:
        raise InputError(f"name: expected one of {', '.join(SERVICES)}, got {name!r}")
    work = Path(tempfile.mkdtemp(prefix=f"sdnloop-{name}-"))
    try:
        argv, loop, ready = _command(name, scenario, work, connect, listen, steps, keys, flags)
    except BaseException:  # refused: nothing runs, so nothing keeps the folder
        shutil.rmtree(work, ignore_errors=True)
        raise
    return Service(name, argv, loop, ready, work)


def _command(name: str, scenario: Loop | str | os.PathLike[str] | None, work: Path,
             connect: str | Iterable[str], listen: str | Iterable[str], steps: int | None,
             keys: str | os.PathLike[str] | None, flags: dict[str, Any]
             ) -> tuple[list[str], str | None, list[str]]:
    """The service's command line, the loop whose ready tokens it declares, and their names."""
    argv: list[str] = []
    loop: str | None = None
    ready: list[str] = []
    if name == "router":
        if scenario is not None:
            raise InputError("scenario: a router takes none (it carries any loop's keys)")
    elif scenario is None:
        raise InputError(f"scenario: expected the loop (a Loop or a scenario file) for {name}")
    elif name == "links":
        if isinstance(scenario, Loop):
            raise InputError("scenario: the links take a shared scenario file ([[links]], [[loops]])")
        argv += ["--scenario", str(Path(scenario).resolve())]
        loop, ready = "links", ["links"]  # its ready token, as the shared demo waits for it
    else:
        path, sc = _scenario_of(scenario, work)
        argv += ["--scenario", str(path)]
        loop = str(flags.get("loop") or sc.run.loop)
        flows = flags.get("flows")
        if isinstance(flows, list | tuple):  # the command's form: 1,3
            flows = flags["flows"] = ",".join(str(f) for f in flows)
        try:
            served = [int(f) for f in str(flows).split(",")] if flows else None
        except ValueError:
            raise InputError(f"flows: expected flow numbers like [1, 3] or '1,3', got {flows!r}") from None
        ready = ready_names(name, sc.m, served)
    for endpoint in [connect] if isinstance(connect, str) else connect:
        argv += ["--connect", endpoint]
    for endpoint in [listen] if isinstance(listen, str) else listen:
        argv += ["--listen", endpoint]
    argv += _flag("steps", steps) + _flag("keys", keys)
    for flag, value in flags.items():
        argv += _flag(flag, value)
    return argv, loop, ready
