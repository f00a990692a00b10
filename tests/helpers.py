"""What the tests share: the repository's paths, the paper's example, free ports, waits on an event
(a service's ready token, a line on a pipe) and the one poll for a state that sends none, and the
CLI and the services run as processes.

Plain functions (imported as ``from helpers import ...``; ``tests/`` is on ``sys.path`` through
``tests/conftest.py``); the fixtures built on them live in ``tests/conftest.py``.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import select
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import nacl.signing
import pytest

from sdnloop.app.forkserver import ForkedProcess, ForkServer
from sdnloop.app.forkserver import run as forkserver_run
from sdnloop.session import free_port
from sdnloop.wire import Identity, Keyring, LinkMacs, RunKeys, Signer, run_context
from sdnloop.wire.run_keys import agree

ROOT = Path(__file__).resolve().parents[1]  # the repository's root, wherever a test file sits
EXAMPLES = ROOT / "examples"
#: The paper's worked example (Section IV): A = 0.25, B = 1, h = 1, d = 2, two exp(0.5) flows, x0 = 2.
PAPER_TOML = EXAMPLES / "paper-stable.toml"

#: The environment of a child that imports sdnloop from this checkout.
REPO_ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
#: The environment of a service process: Zenoh's own logging kept to errors.
SERVICE_ENV = {**os.environ, "RUST_LOG": "error"}

T = TypeVar("T")

#: The pytest-xdist group (``make test`` runs ``--dist loadgroup``) of the tests that must not run
#: beside each other: the real-time scheduling checks, the network namespaces, and what a test judges
#: against the host's timing (the documentation's blocks whose ``check`` may meet load). They take
#: one worker, in turn; the other workers go on with the rest.
ONE_AT_A_TIME = pytest.mark.xdist_group("one-at-a-time")


# -- the paper's example ---------------------------------------------------------------------------

def paper_scenario(**changes: Any) -> dict:
    """The paper's example as a fresh scenario dict (``examples/paper-stable.toml`` parsed), with
    the top-level entries in ``changes`` replaced (``flows=...``, ``run=...``)."""
    raw = tomllib.loads(PAPER_TOML.read_text(encoding="utf-8"))
    raw.update(changes)
    return raw


def paper_toml(**run: Any) -> str:
    """The text of ``examples/paper-stable.toml`` with the entries in ``run`` set in its ``[run]`` table."""
    text = PAPER_TOML.read_text(encoding="utf-8")
    head, sep, _ = text.partition("\n[run]\n")
    assert sep, f"{PAPER_TOML} has no [run] table"
    table = tomllib.loads(text).get("run", {}) | run
    return head + "\n[run]\n" + "".join(f"{key} = {json.dumps(value)}\n" for key, value in table.items())


def scalar_plant_toml(d: int) -> str:
    """The head of a scenario with the scalar plant ``x' = 0.25 x + u`` sampled at ``h = 1``, ``x0 = 2``
    and deadline ``d``: the flows and the ``[run]`` table follow."""
    return f"A = [[0.25]]\nB = [[1.0]]\nh = 1.0\nd = {d}\nx0 = [2.0]\n"


# -- waits -----------------------------------------------------------------------------------------


def wait_for(predicate: Callable[[], T], timeout: float = 10.0, interval: float = 0.05) -> T:
    """Call ``predicate`` until it returns a true value or ``timeout`` seconds have passed; return
    its last value (false on a timeout: the caller asserts what it needs).

    A poll: only for a state that sends no event to wait on (a file another process writes, a
    socket table in /proc, a count another program's API only reports when asked). Wait on the
    event where there is one: a ready token (:class:`Watch`), a line on a pipe (:func:`wait_line`),
    a process's exit, a ``threading.Event`` or a queue."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value or time.monotonic() >= deadline:
            return value
        time.sleep(interval)


def accepts(port: int, host: str = "127.0.0.1") -> bool:
    """Something accepts TCP connections on ``host:port``."""
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex((host, port)) == 0


def listening_sockets(pid: int) -> set[tuple[str, int]]:
    """The ``(address, port)`` of every TCP socket process ``pid`` listens on, from ``/proc`` (Linux):
    what the kernel really bound, e.g. ``("127.0.0.1", 7447)`` or ``("::", 7447)`` for every interface."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:  # closed since it was listed
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = set()
    for table, family in (("tcp", socket.AF_INET), ("tcp6", socket.AF_INET6)):
        with open(f"/proc/{pid}/net/{table}") as fh:
            for line in list(fh)[1:]:
                cols = line.split()
                if cols[3] == "0A" and cols[9] in inodes:  # state LISTEN, one of its sockets
                    addr, port = cols[1].split(":")
                    raw = bytes.fromhex(addr)  # 32-bit words in host (little-endian) order
                    if sys.byteorder == "little":
                        raw = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))
                    found.add((socket.inet_ntop(family, raw), int(port, 16)))
    return found


def own_netns_unavailable() -> str | None:
    """Why :func:`in_own_netns` cannot run a command here (needs Linux, root, unshare and ip), or None."""
    if not sys.platform.startswith("linux") or shutil.which("unshare") is None or shutil.which("ip") is None:
        return "needs Linux, unshare and ip"
    r = subprocess.run(["unshare", "--net", "ip", "link", "set", "lo", "up"], capture_output=True, text=True,
                       timeout=10)
    return None if r.returncode == 0 else f"unshare --net failed: {r.stderr.strip()}"


def in_own_netns(argv: list[str]) -> list[str]:
    """``argv`` run in a network namespace of its own with only loopback up: its well-known ports
    (7447, 8765) are free whatever else runs on this host, and it reaches nothing outside. The
    command keeps the process id of what is started (``exec``), so ``/proc`` reads it."""
    command = " ".join(shlex.quote(a) for a in argv)
    return ["unshare", "--net", "sh", "-c", f"ip link set lo up && exec {command}"]


def wait_line(proc: subprocess.Popen, needle: str, timeout_s: float = 60.0, name: str = "the process",
              stream: str = "stderr") -> str:
    """Read ``proc``'s ``stream`` pipe until a line containing ``needle`` has come (what a server
    prints once it is up, e.g. ``sdnloop router: listening on``); fail the test if ``proc`` exits or
    ``timeout_s`` passes first. Returns what was read. Reads the descriptor directly, in ``select``:
    no poll, and nothing is left in a Python buffer the caller would not see."""
    pipe = getattr(proc, stream)
    assert pipe is not None, f"{name}: {stream} is not a pipe"
    fd = pipe.fileno()
    seen = b""
    end = time.monotonic() + timeout_s
    while needle.encode() not in seen:
        left = end - time.monotonic()
        readable, _, _ = select.select([fd], [], [], max(0.0, left)) if left > 0 else ([], [], [])
        if not readable:
            proc.kill()
            pytest.fail(f"{name} did not print {needle!r} within {timeout_s} s: "
                        f"{seen.decode(errors='replace')[-2000:]}")
        chunk = os.read(fd, 65536)
        if not chunk:  # end of file: it exited
            proc.wait(timeout=10)
            pytest.fail(f"{name} exited with {proc.returncode} while starting: "
                        f"{seen.decode(errors='replace')[-2000:]}")
        seen += chunk
    return seen.decode(errors="replace")


def wait_matching(*publishers: Any, timeout_s: float = 30.0) -> bool:
    """Until every one of ``publishers`` (Zenoh publishers) has a matching subscriber, as its
    matching listener reports it; False if ``timeout_s`` passed first."""
    end = time.monotonic() + timeout_s
    for pub in publishers:
        matched = threading.Event()
        listener = pub.declare_matching_listener(
            lambda status, m=matched: m.set() if status.matching else None)
        try:
            if not (pub.matching_status.matching or matched.wait(max(0.0, end - time.monotonic()))):
                return False
        finally:
            listener.undeclare()
    return True


def wait_sample(session: Any, key: str, predicate: Callable[[bytes], bool] = lambda _payload: True,
                timeout_s: float = 30.0) -> bytes | None:
    """The payload of the first sample on ``key`` (from now on) for which ``predicate`` holds, as
    ``session``'s subscriber receives it; None if none came within ``timeout_s``."""
    got: list[bytes] = []
    came = threading.Event()

    def on_sample(sample: Any) -> None:
        payload = sample.payload.to_bytes()
        if not came.is_set() and predicate(payload):
            got.append(payload)
            came.set()

    sub = session.declare_subscriber(key, on_sample)
    try:
        return got[0] if came.wait(timeout_s) else None
    finally:
        sub.undeclare()


class Watch:
    """A Zenoh session of the test's own that the services it starts connect to (:attr:`args`): it
    sees their ready tokens and waits for them as ``sdnloop demo``'s launcher does
    (:func:`sdnloop.service.ready.wait_started`)."""

    def __init__(self) -> None:
        from sdnloop.session import SessionOptions, open_session

        self.port = free_port()
        self.session = open_session(SessionOptions(listen=[f"tcp/127.0.0.1:{self.port}"]))

    @property
    def args(self) -> list[str]:
        """The flags that connect a service to this session."""
        return ["--connect", f"tcp/127.0.0.1:{self.port}"]

    def wait(self, proc: subprocess.Popen, loop: str, service: str, *, flows: list[int] | None = None,
             m: int = 2, timeout_s: float = 60.0, name: str | None = None,
             stderr: Callable[[], str] | None = None) -> None:
        """Wait until ``proc``, running ``service`` of ``loop`` (a shaper: of ``flows``, default all
        ``m``), is ready; fail the test, with its last words (``stderr()``, or its stderr pipe), if it
        exits first or is not ready within ``timeout_s``."""
        from sdnloop.service.ready import ready_names, wait_started

        name = name or service
        missing = wait_started(self.session, loop, proc, ready_names(service, m, flows), timeout_s)
        if not missing:
            return
        if proc.poll() is not None:
            words = stderr() if stderr is not None else _stderr_of(proc)
            pytest.fail(f"{name} exited with {proc.returncode} while starting: {words[-2000:]}")
        proc.kill()
        pytest.fail(f"{name} was not ready within {timeout_s} s (no ready token {', '.join(missing)})")

    def close(self) -> None:
        self.session.close()


def _stderr_of(proc: subprocess.Popen) -> str:
    if proc.stderr is None or proc.poll() is None:
        return ""
    err = proc.stderr.read()
    return err.decode(errors="replace") if isinstance(err, bytes) else err


# -- processes -------------------------------------------------------------------------------------

@functools.cache
def _fork_server() -> ForkServer:
    """This test process's warm parent of the ``sdnloop`` processes it starts (one per pytest-xdist
    worker): each is forked from it rather than importing numpy, scipy and Zenoh afresh, 0.6-0.9
    CPU-s a process on 2 cores (:mod:`sdnloop.app.forkserver`); the documentation's blocks fork
    theirs from it too, through the ``sdnloop`` of ``tests/forkshim.py``. The tests of a fresh
    interpreter's start-up, and the blocks that name the entry point, still run a fresh one."""
    return ForkServer(env={**os.environ, "PYTHONPATH": str(ROOT)})


def spawn(*args: str, **popen: Any) -> ForkedProcess:
    """``sdnloop ARGS`` as a process (forked from :func:`_fork_server`), with ``subprocess.Popen``'s
    stream, ``env`` and ``cwd`` arguments; it is used as a ``Popen`` is."""
    return _fork_server().spawn(args, **popen)


def run_sdnloop(*args: str, **run: Any) -> subprocess.CompletedProcess:
    """``subprocess.run`` of ``sdnloop ARGS`` (:func:`spawn`), with its arguments."""
    return forkserver_run(_fork_server(), args, **run)


def sdnloop(*args: str, timeout: float = 180, **kwargs: Any) -> subprocess.CompletedProcess:
    """``sdnloop ARGS`` as a child process (:func:`spawn`), its output captured as text."""
    return forkserver_run(_fork_server(), args, capture_output=True, text=True, timeout=timeout, **kwargs)


def demo(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    """``sdnloop demo --json ARGS`` from the repository's root, its output captured as bytes."""
    return forkserver_run(_fork_server(), ("demo", "--json", *args), capture_output=True, cwd=ROOT,
                          env=SERVICE_ENV, timeout=timeout)


@functools.cache
def shared_keys() -> Path:
    """A key directory (``sdnloop keys new``) with one key per role, for the tests of this process only."""
    from sdnloop.wire import new_keys

    keys = Path(tempfile.mkdtemp(prefix="sdnloop-test-keys-"))
    new_keys(keys)  # removed by tests/conftest.py at the session's end (a pytest-xdist worker runs no atexit)
    return keys


# -- signing without key files ---------------------------------------------------------------------

# one fixed key per signing role, key ids 1..3, and the keyring that knows them: for the cores' tests
ROLE_KEYS = {role: nacl.signing.SigningKey(bytes([i]) * 32)
             for i, role in enumerate(("actuator", "controller", "plant", "pathsim"), 1)}
ROLE_RING = Keyring({i: (role, key.verify_key) for i, (role, key) in enumerate(ROLE_KEYS.items(), 1)})


def role_signer(role: str, loop: str, *, t0: float = 0.0, key_of: str | None = None,
                key_id: int | None = None) -> Signer:
    """A signer claiming ``role`` for the run of ``loop`` at ``t0``: with ``key_of``'s key (default:
    the role's own) and ``key_id`` (default: that key's id in :data:`ROLE_RING`)."""
    owner = key_of or role
    kid = key_id if key_id is not None else list(ROLE_KEYS).index(owner) + 1
    return Identity(role, kid, ROLE_KEYS[owner]).signer(run_context(loop, t0))


def agreed_run(loop: str, m: int, *, t0: float = 0.0) -> dict[str, RunKeys]:
    """The key agreement of one run, carried out in memory between a plant, a controller, one
    pathsim process shaping all ``m`` flows and an actuator (identities :data:`ROLE_KEYS`): each
    process's :class:`RunKeys` took every other's announcement, the plant's first."""
    names = {"plant": ["plant"], "controller": ["controller"],
             "pathsim": [f"pathsim-{i}" for i in range(1, m + 1)], "actuator": ["actuator"]}
    runs = {role: RunKeys(loop, t0, ns, m, Identity(role, list(ROLE_KEYS).index(role) + 1, ROLE_KEYS[role]),
                          ROLE_RING) for role, ns in names.items()}
    agree(runs.values())
    for run in runs.values():
        assert run.missing() == [], run.names
    return runs


class PlayedRoles:
    """The test playing some of a run's processes in the key agreement over Zenoh: one
    :class:`RunKeys` and key exchange per role in ``names`` (role -> its names, e.g. ``{"plant":
    ["plant"], "pathsim": ["pathsim-1"]}``), with the identities of ``keydir``. A played plant draws
    the run id; the others take it from the plant's announcement, played or real."""

    def __init__(self, session: Any, loop: str, t0: float, m: int, keydir: Path,
                 names: dict[str, list[str]]) -> None:
        from sdnloop.service.key_exchange import KeyExchange
        from sdnloop.service.stop import StopFlag
        from sdnloop.wire import load_keys

        self._never = StopFlag(install=False)
        held = {role: load_keys(keydir, role) for role in names}
        self.keys = {role: RunKeys(loop, t0, ns, m, held[role].identity, held[role].keyring)
                     for role, ns in names.items()}
        # the plant first: the others' announcements repeat its run id
        order = sorted(self.keys, key=lambda role: role != "plant")
        self.exchanges = [KeyExchange(session, self.keys[role]) for role in order]

    def macs(self, role: str) -> LinkMacs:
        return self.keys[role].macs

    def wait_links(self, links: dict[str, list[str]], timeout_s: float = 30.0) -> None:
        """Wait (asking again) until each role has a key for each of its ``links``."""
        end = time.monotonic() + timeout_s
        while True:
            missing = {role: [lk for lk in lks if lk not in self.keys[role].macs.keys]
                       for role, lks in links.items()}
            if not any(missing.values()):
                return
            assert time.monotonic() < end, f"link keys missing after {timeout_s:g} s: {missing}"
            for ex in self.exchanges:
                ex.wait(0.2, self._never)

    def close(self) -> None:
        for ex in self.exchanges:
            ex.close()


def agreed_macs(loop: str, m: int, *, t0: float = 0.0) -> dict[str, LinkMacs]:
    """Each role's link tags after :func:`agreed_run`."""
    return {role: run.macs for role, run in agreed_run(loop, m, t0=t0).items()}


# -- a log as its messages, to tamper with ---------------------------------------------------------

@dataclasses.dataclass
class LogMessage:
    """One MCAP message of a run log: its channel's topic and source, its log time, its sequence."""

    topic: str
    source: str
    log_time: int
    sequence: int
    data: bytes


def log_messages(path: Path) -> list[LogMessage]:
    """Every message of the run log at ``path``, in MCAP sequence order."""
    from sdnloop.log.scan import scan_file

    scan = scan_file(str(path), strict=True)
    out = [LogMessage(scan.channels[cid].topic, scan.channels[cid].metadata["source"], t, seq, data)
           for cid, m in scan.messages.items()
           for t, seq, data in zip(m.log_time, m.sequence, m.data, strict=True)]
    return sorted(out, key=lambda m: m.sequence)


def rewrite_log(path: Path, msgs: list[LogMessage], contract: str | None = None, *,
                json_records: bool = False) -> Path:
    """A real MCAP file (``tampered.mcap`` beside ``path``) of ``msgs``, laid out as the recorder's
    writer does (one channel per topic and source, of ``contract``), as anyone who can write the
    file could. ``json_records``: every channel JSON with its JSON schema, as in a log of
    ``sdnloop-log/2`` (the messages' bytes must be JSON then)."""
    from mcap.writer import Writer

    from sdnloop.log.contract import (
        CONTRACT_VERSION,
        MESSAGE_ENCODING,
        SCHEMA_ENCODING,
        model_for_topic,
        schema_bytes,
        schema_name,
    )
    from sdnloop.log.records_cdr import message_encoding_of, schema_of
    from sdnloop.log.writer import LIBRARY

    out = path.with_name("tampered.mcap")
    with open(out, "wb") as fh:
        w = Writer(fh, enable_data_crcs=True)
        w.start(profile="", library=LIBRARY)
        schemas: dict[str, int] = {}
        channels: dict[tuple[str, str], int] = {}
        for m in msgs:
            if (m.topic, m.source) not in channels:
                model = model_for_topic(m.topic)
                assert model is not None
                if model.__name__ not in schemas:
                    schema = (schema_name(model), SCHEMA_ENCODING, schema_bytes(model)) if json_records \
                        else schema_of(model)
                    schemas[model.__name__] = w.register_schema(*schema)
                metadata = {"source": m.source, "contract": contract or CONTRACT_VERSION}
                encoding = MESSAGE_ENCODING if json_records else message_encoding_of(model)
                channels[(m.topic, m.source)] = w.register_channel(m.topic, encoding,
                                                                   schemas[model.__name__], metadata)
            w.add_message(channels[(m.topic, m.source)], m.log_time, m.data, m.log_time, sequence=m.sequence)
        w.finish()
    return out


# -- a running loop --------------------------------------------------------------------------------

class LiveLoop:
    """The five services of one run as processes: started together, each killable and restartable.

    Each listens on its own port and connects to every service started before it (a full mesh on
    loopback, as ``sdnloop demo`` does) and to the test's :class:`Watch`, which waits for its ready
    token; the plant fixes ``t0`` once the others are ready, and they ask it. The scenario is the
    paper's example with a loop id of its own; the keys are :func:`shared_keys`.
    """

    TIME_SCALE = 0.01  # 10 ms of wall time per model second (h = 1)

    def __init__(self, tmp: Path, loop: str, *, steps: int, seed: int = 1, start_delay: float = 1.0,
                 flush_interval: float = 1.0, extra: dict[str, list[str]] | None = None) -> None:
        self.tmp = tmp
        self.loop = loop
        self.steps = steps
        self.scenario = tmp / f"{loop}.toml"
        self.scenario.write_text(paper_toml(steps=steps, time_scale=self.TIME_SCALE, seed=seed, loop=loop,
                                            start_delay=start_delay))
        self.out = tmp / f"{loop}.mcap"
        self.extra = extra or {}
        self.flush_interval = flush_interval
        self.procs: dict[str, subprocess.Popen] = {}
        self.ports: dict[str, int] = {}
        self.services: dict[str, tuple[str, list[int] | None]] = {}  # name -> (service, its flows)
        self.keys = shared_keys()
        self.env = {**SERVICE_ENV, "SDNLOOP_KEYS": str(self.keys)}
        self.watch = Watch()
        self.t0: float | None = None

    # -- processes ------------------------------------------------------------------------------
    def start(self, name: str, service: str | None = None, *args: str, wait: bool = True) -> None:
        """Start ``service`` (default: ``name``) as ``name``; ``wait``: until it is ready."""
        service = service or name
        port = free_port()
        cmd = [service, "--json", "--scenario", str(self.scenario),
               *self.extra.get(name, []), *args, "--listen", f"tcp/127.0.0.1:{port}", *self.watch.args]
        if service == "record":
            cmd += ["--flush-interval", repr(self.flush_interval)]
            if "--out" not in args:
                cmd += ["--out", str(self.out)]
        if service == "plant":
            cmd += ["--wait-ready", "60"]  # the others may start at once and take a while on a busy host
        for other, p in self.ports.items():
            if self.procs[other].poll() is None:
                cmd += ["--connect", f"tcp/127.0.0.1:{p}"]
        err = (self.tmp / f"{self.loop}-{name}.err").open("wb")
        self.procs[name] = spawn(*cmd, stdout=subprocess.PIPE, stderr=err, env=self.env, cwd=ROOT)
        self.ports[name] = port
        flows = [int(f) for f in args[args.index("--flows") + 1].split(",")] if "--flows" in args else None
        self.services[name] = (service, flows)
        if wait:
            self.wait_ready(name)

    def wait_ready(self, name: str, timeout_s: float = 60.0) -> None:
        """Until ``name`` says it can take part (its ready token); fail the test if it dies first."""
        service, flows = self.services[name]
        self.watch.wait(self.procs[name], self.loop, service, flows=flows, timeout_s=timeout_s, name=name,
                        stderr=lambda: self.stderr(name))

    def start_all(self, names=("record", "controller", "pathsim", "actuator", "plant")) -> None:
        """Start ``names`` at once, wait until each is ready, and learn ``t0`` from the plant."""
        for name in names:
            self.start(name, *self._sources(name), wait=False)
        for name in names:
            self.wait_ready(name)
        self.t0 = self._fetch_t0()

    def _sources(self, name: str) -> list[str]:
        return [name] if name != "record" else ["record", "--sources", "plant,actuator"]

    def _fetch_t0(self) -> float:
        """Learn t0 as a service does (:mod:`sdnloop.service.start`): from the plant's key
        announcement, signed by the plant's identity, taken by a listening side of the agreement."""
        from sdnloop.errors import InputError
        from sdnloop.service.key_exchange import KeyExchange
        from sdnloop.service.start import t0_from_plant
        from sdnloop.service.stop import StopFlag
        from sdnloop.wire import load_keys

        ring = load_keys(self.keys, None).keyring
        listener = KeyExchange(self.watch.session, RunKeys(self.loop, None, [], 2, None, ring))
        try:
            return t0_from_plant(listener, StopFlag(install=False), timeout_s=20)
        except InputError as exc:
            pytest.fail(f"the plant did not make t0 known: {exc}")
        finally:
            listener.close()

    def session(self):
        """A raw Zenoh session of the test, connected to every running service."""
        from sdnloop.session import SessionOptions, open_session

        eps = [f"tcp/127.0.0.1:{p}" for n, p in self.ports.items() if self.procs[n].poll() is None]
        return open_session(SessionOptions(connect=eps))

    def model_now(self) -> float:
        assert self.t0 is not None
        return (time.time() - self.t0) / self.TIME_SCALE

    def sleep_until_model(self, t: float) -> None:
        """Sleep until model time ``t`` of the run (a point in the run, not a state to wait for)."""
        assert self.t0 is not None
        time.sleep(max(0.0, self.t0 + t * self.TIME_SCALE - time.time()))

    def kill(self, name: str, sig: int = signal.SIGKILL) -> int:
        """Send ``sig``; return the wall time (ns) it was sent."""
        t = time.time_ns()
        self.procs[name].send_signal(sig)
        if sig == signal.SIGKILL:
            self.procs[name].wait(timeout=10)
        return t

    def finish(self, name: str, timeout_s: float) -> tuple[int, dict]:
        proc = self.procs[name]
        try:
            out, _ = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGUSR1)  # the service prints its threads' stacks to stderr
            # its stderr is a file, which sends no event: a poll, on the way to a failure only
            wait_for(lambda: "most recent call first" in self.stderr(name, 6000), timeout=2.0)
            proc.kill()
            out, _ = proc.communicate()
            pytest.fail(f"{name} did not exit within {timeout_s} s: {self.stderr(name, 6000)}")
        lines = out.decode().strip().splitlines()
        try:
            summary = json.loads(lines[-1]) if lines else {}
        except ValueError:
            summary = {}
        return proc.returncode, summary

    def run_wall_s(self) -> float:
        return (self.steps + 4) * self.TIME_SCALE

    def finish_all(self, names=("plant", "actuator", "pathsim", "controller", "record")) -> dict[str, dict]:
        out = {}
        for name in names:
            if name in self.procs:
                code, summary = self.finish(name, timeout_s=min(self.run_wall_s(), 60.0) + 30)
                assert code == 0, f"{name} exited {code}: {self.stderr(name)}"
                out[name] = summary
        return out

    def stderr(self, name: str, tail: int = 800) -> str:
        try:
            return (self.tmp / f"{self.loop}-{name}.err").read_text(errors="replace")[-tail:]
        except OSError:
            return ""

    def close(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
        self.watch.close()
