"""One BLAS thread is the command line's choice, not a side effect of importing the library: a
program that imports sdnloop keeps its own environment; ``sdnloop ...`` and ``python -m sdnloop ...``
(and so every service, which is started as one) run one BLAS thread unless the user chose otherwise."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from helpers import ROOT

VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")

# the thread count of the OpenBLAS numpy loaded, read from the library itself (None if not found)
THREADS = """
import ctypes
def blas_threads():
    with open("/proc/self/maps") as fh:
        libs = sorted({line.split()[-1] for line in fh if "openblas" in line.lower() and "/" in line})
    for lib in libs:
        handle = ctypes.CDLL(lib)
        for name in ("scipy_openblas_get_num_threads64_", "openblas_get_num_threads64_",
                     "openblas_get_num_threads"):
            if hasattr(handle, name):
                return int(getattr(handle, name)())
    return None
"""

PMAX = ["pmax", "--A", "0.25", "--B", "1", "--h", "1", "--d", "2", "--json"]


def _child(code: str, **env: str) -> dict:
    """Run ``code`` in a fresh interpreter whose environment has none of the BLAS variables (but
    ``env``); its last stdout line is a JSON object."""
    clean = {k: v for k, v in os.environ.items() if k not in VARS} | {"PYTHONPATH": str(ROOT)} | env
    proc = subprocess.run([sys.executable, "-c", THREADS + code], capture_output=True, text=True, cwd=ROOT,
                          env=clean, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.splitlines()[-1])


def test_importing_sdnloop_leaves_the_environment_alone():
    out = _child(
        "import json, os\n"
        "import sdnloop, sdnloop.scenario, sdnloop.check, controller.design.loop_design\n"
        "import sdnloop.app.cli\n"
        f"print(json.dumps({{v: os.environ.get(v) for v in {VARS!r}}}))\n")
    assert out == dict.fromkeys(VARS)


@pytest.mark.parametrize("entry", ["console-script", "python-m"])
def test_the_command_line_runs_one_blas_thread(entry):
    """Both entry points set the variables before numpy is imported, so BLAS itself has one thread."""
    run = ("from sdnloop.app.cli import main\nrc = main(argv)\n" if entry == "console-script" else
           "import runpy\nsys.argv = ['sdnloop', *argv]\n"
           "try:\n    runpy.run_module('sdnloop', run_name='__main__', alter_sys=True)\n"
           "except SystemExit as exc:\n    rc = exc.code\n")
    out = _child(
        "import json, os, sys\n"
        f"argv = {PMAX!r}\n"
        "before = 'numpy' in sys.modules\n"
        + run +
        f"print(json.dumps({{'rc': rc, 'numpy_before': before, 'threads': blas_threads(),\n"
        f"                  'env': {{v: os.environ.get(v) for v in {VARS!r}}}}}))\n")
    assert out["rc"] == 0 and out["numpy_before"] is False
    assert out["env"] == dict.fromkeys(VARS, "1")
    assert out["threads"] in (1, None)  # None: a numpy without OpenBLAS (nothing to read)


def test_the_users_own_choice_is_kept():
    out = _child(
        "import json, os\nfrom sdnloop.app.cli import main\n"
        f"rc = main({PMAX!r})\n"
        "print(json.dumps({'rc': rc, 'threads': blas_threads(), 'v': os.environ['OPENBLAS_NUM_THREADS']}))\n",
        OPENBLAS_NUM_THREADS="2")
    assert out["rc"] == 0 and out["v"] == "2"
    if (os.cpu_count() or 1) >= 2 and out["threads"] is not None:
        assert out["threads"] == 2  # the probe reads the real count, so the test above means something
