"""What a test does with a child process that does not exit in time: make it say where it is.

The child must run with ``PYTHONFAULTHANDLER=1`` (:data:`FAULTHANDLER_ENV`); SIGABRT then prints every
thread's Python stack to its stderr before it dies, and the failure message carries that.
"""

from __future__ import annotations

import os
import signal
import subprocess

import pytest

FAULTHANDLER_ENV = {**os.environ, "PYTHONFAULTHANDLER": "1"}


def communicate_or_dump(proc: subprocess.Popen, timeout_s: float, what: str):
    """``proc.communicate(timeout=timeout_s)``; past the timeout, fail with the child's stacks."""
    try:
        return proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGABRT)
        _, err = proc.communicate(timeout=10)
        err = err.decode(errors="replace") if isinstance(err, bytes) else err or ""
        pytest.fail(f"{what} did not exit within {timeout_s:g} s; its threads then:\n{err[-4000:]}")
