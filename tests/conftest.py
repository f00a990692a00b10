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

import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
from helpers import PAPER_TOML, LiveLoop, Watch, demo  # noqa: E402

LIVE = Path(__file__).resolve().parent / "live"


@pytest.hookimpl(tryfirst=True)  # before -m selects on the markers
def pytest_collection_modifyitems(items):
    for item in items:
        if LIVE in Path(item.path).resolve().parents:
            item.add_marker(pytest.mark.slow)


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


@pytest.fixture(scope="session")
def demo_log(tmp_path_factory):
    """One ``sdnloop demo`` of the paper's example (400 steps, 10 ms per period, seed 7):
    ``(log path, the demo's JSON summary, wall seconds it took)``."""
    out = tmp_path_factory.mktemp("demo") / "run.mcap"
    t = time.monotonic()
    r = demo("--scenario", str(PAPER_TOML), "--steps", "400", "--time-scale", "0.01", "--seed", "7",
             "--out", str(out))
    assert r.returncode == 0, r.stderr.decode()
    summary = json.loads(r.stdout)
    return out, summary, time.monotonic() - t
