"""Single key presses from the terminal on stdin, while a command runs (``sdnloop replay``'s keys).

The terminal is put in cbreak mode (each key is readable at once, not echoed; Ctrl-C still sends
SIGINT) and put back as it was on exit, whatever happens. Only when stdin is a terminal and the
process is not in the background (a background process touching the terminal's modes would be
stopped by SIGTTOU); otherwise nothing is read.
"""

from __future__ import annotations

import contextlib
import os
import select
import sys
import threading
from collections.abc import Callable, Iterator

POLL_S = 0.1


def _foreground_tty(fd: int) -> bool:
    if not os.isatty(fd):
        return False
    try:
        return os.tcgetpgrp(fd) == os.getpgrp()
    except OSError:  # a terminal that is not our controlling one: no job control to mind
        return True


@contextlib.contextmanager
def key_presses(on_keys: Callable[[bytes], None]) -> Iterator[bool]:
    """Call ``on_keys(bytes)`` from a reader thread for each burst of keys; yields whether it reads."""
    try:
        fd = sys.stdin.fileno()
    except (AttributeError, OSError, ValueError):  # no stdin, or a replaced one
        yield False
        return
    if not _foreground_tty(fd):
        yield False
        return
    import termios
    import tty

    saved = termios.tcgetattr(fd)
    done = threading.Event()

    def read() -> None:
        while not done.is_set():
            ready, _, _ = select.select([fd], [], [], POLL_S)
            if not ready:
                continue
            try:
                data = os.read(fd, 64)
            except OSError:
                return
            if not data:  # the terminal went away
                return
            on_keys(data)

    tty.setcbreak(fd, termios.TCSANOW)
    thread = threading.Thread(target=read, name="terminal keys", daemon=True)
    thread.start()
    try:
        yield True
    finally:
        done.set()
        thread.join(2 * POLL_S + 1.0)
        with contextlib.suppress(termios.error):
            termios.tcsetattr(fd, termios.TCSADRAIN, saved)
