"""Shared test set-up: one BLAS thread before numpy is imported (what the command line does,
:func:`sdnloop.app.cli.one_blas_thread`; importing sdnloop sets nothing); the layers'
markers; the fixtures of a running loop and of a demo's log.

``tests/unit/`` holds the pure cores and the offline maths; ``tests/live/`` the runs over real Zenoh
sessions and processes, each marked ``slow`` here (``make test-fast`` leaves them out, ``-m slow``
runs them alone). The plain helpers are in ``tests/helpers.py``.
"""

import os

# the tests import the library, which leaves the environment alone: set it here, as the CLI does
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import contextlib  # noqa: E402
import fcntl  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import pytest  # noqa: E402
from helpers import PAPER_TOML, LiveLoop, Watch, demo, shared_keys  # noqa: E402

LIVE = Path(__file__).resolve().parent / "live"


#: The files whose tests run longest: first in the run, so that no worker starts one near its end.
LONGEST_FIRST = ("test_docs.py", "test_dask.py", "test_faults.py")


@pytest.hookimpl(tryfirst=True)  # before -m selects on the markers
def pytest_collection_modifyitems(items):
    for item in items:
        if LIVE in Path(item.path).resolve().parents:
            item.add_marker(pytest.mark.slow)
    # the tests that run alone (see machine_share) last, one after another once the rest is done,
    # so that the others make way for them once, not once each; stable, so each file stays together
    items.sort(key=lambda item: (item.get_closest_marker("alone") is not None,
                                 Path(item.path).name not in LONGEST_FIRST))


def pytest_sessionfinish(session, exitstatus):
    """The key folder of :func:`helpers.shared_keys` goes with the process that made it."""
    if shared_keys.cache_info().currsize:
        shutil.rmtree(shared_keys(), ignore_errors=True)


def _run_folder(tmp_path_factory) -> Path | None:
    """The folder every pytest-xdist worker of this run shares (above each one's own), or None
    without xdist."""
    return tmp_path_factory.getbasetemp().parent if os.environ.get("PYTEST_XDIST_WORKER") else None


@contextlib.contextmanager
def machine_share(tmp_path_factory, alone: bool):
    """Hold a share of the machine among the run's pytest-xdist workers: ``alone`` waits until no
    other test runs and keeps the others out until it ends; any other test runs beside the rest.
    A reader-writer lock on two files (flock): a test that wants to be alone takes the turnstile
    and keeps it until it holds the lock itself, so tests that come after it wait behind it."""
    shared = _run_folder(tmp_path_factory)
    if shared is None:
        yield
        return
    with open(shared / "turnstile.lock", "w") as turnstile, open(shared / "machine.lock", "w") as machine:
        fcntl.flock(turnstile, fcntl.LOCK_EX)
        fcntl.flock(machine, fcntl.LOCK_EX if alone else fcntl.LOCK_SH)
        fcntl.flock(turnstile, fcntl.LOCK_UN)
        try:
            yield
        finally:
            fcntl.flock(machine, fcntl.LOCK_UN)


@pytest.fixture(autouse=True)
def _share_of_the_machine(request, tmp_path_factory):
    """A test marked ``alone`` runs with the machine to itself; see :func:`machine_share`."""
    with machine_share(tmp_path_factory, request.node.get_closest_marker("alone") is not None):
        yield


@pytest.fixture
def live(tmp_path, request):
    """Make :class:`helpers.LiveLoop` runs (``live(steps=..., ...)``), each with a loop id of its own
    named after the test; every process still running is killed at the end."""
    loops: list[LiveLoop] = []

    def make(**kw) -> LiveLoop:
        name = request.node.name.split("[")[0].removeprefix("test_")[:40].replace("_", "-")
        loop = LiveLoop(tmp_path, f"{name}-{len(loops)}", **kw)
        loops.append(loop)
        return loop

    yield make
    for loop in loops:
        loop.close()


@pytest.fixture
def watch():
    """A :class:`helpers.Watch`: the test's own session, which the services it starts connect to
    (``*watch.args``), to wait for their ready tokens (``watch.wait(proc, loop, service)``)."""
    w = Watch()
    yield w
    w.close()


def once_per_session(tmp_path_factory, name: str, make: Callable[[Path], Any]) -> Any:
    """``make(folder)``, a JSON value, computed once for the whole test session: under pytest-xdist by
    the first worker that asks (the others wait for it on a lock, then read what it wrote), so a
    fixture that runs a loop to read its log runs it once, not once per worker."""
    shared = _run_folder(tmp_path_factory)
    if shared is None:  # one process: the session is this process
        return make(tmp_path_factory.mktemp(name))
    done = shared / f"{name}.json"
    with open(shared / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not done.exists():
            folder = shared / name
            folder.mkdir(exist_ok=True)  # (a worker before this one may have failed in it)
            done.write_text(json.dumps(make(folder)))
    return json.loads(done.read_text())


@pytest.fixture(scope="session")
def demo_log(tmp_path_factory):
    """One ``sdnloop demo`` of the paper's example (400 steps, 10 ms per period, seed 7):
    ``(log path, the demo's JSON summary, wall seconds it took)``, run once per test session, alone
    (several tests judge its timing, and resim reproduces it)."""
    def make(folder: Path) -> list:
        out = folder / "run.mcap"
        with machine_share(tmp_path_factory, alone=True):
            t = time.monotonic()
            r = demo("--scenario", str(PAPER_TOML), "--steps", "400", "--time-scale", "0.01", "--seed", "7",
                     "--out", str(out))
            elapsed = time.monotonic() - t
        assert r.returncode == 0, r.stderr.decode()
        return [str(out), json.loads(r.stdout), elapsed]

    out, summary, elapsed = once_per_session(tmp_path_factory, "demo", make)
    return Path(out), summary, elapsed
