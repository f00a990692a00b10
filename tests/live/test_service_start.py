"""A service that refuses to start says why in one line: its log thread never outlives its session.

The controller below starts after its run's ``t0`` with no flow to send on, so it records a
``not_connected`` event for the recorder and is then refused; before the fix, that event was still
being put when the session closed, and the process printed a ``session closed`` traceback.
"""

from __future__ import annotations

import signal
import subprocess
import time

from helpers import PAPER_TOML, ROOT, SERVICE_ENV, free_port, run_sdnloop, spawn


def test_a_controller_refused_after_t0_prints_one_line_and_no_traceback(tmp_path, watch):
    port = free_port()
    common = ["--scenario", str(PAPER_TOML), "--no-auth"]
    rec = spawn("record", *common, *watch.args, "--listen", f"tcp/127.0.0.1:{port}",
                "--out", str(tmp_path / "r.mcap"),
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=SERVICE_ENV, cwd=ROOT)
    try:
        watch.wait(rec, "loop1", "record", name="the recorder")
        for _ in range(2):  # the race was lost about every time; twice makes a pass mean something
            t0 = time.time() - 0.5  # passed already: the controller comes up after it, however fast
            ctl = run_sdnloop("controller", *common, "--connect", f"tcp/127.0.0.1:{port}", "--t0", repr(t0),
                              capture_output=True, text=True, env=SERVICE_ENV, cwd=ROOT, timeout=120)
            assert ctl.returncode == 1, ctl.stderr
            lines = ctl.stderr.strip().splitlines()
            assert len(lines) == 1 and "start the services before t0" in lines[0], ctl.stderr
    finally:
        rec.send_signal(signal.SIGINT)
        rec.communicate(timeout=60)
