"""Python's cyclic garbage collector paused for a block (:func:`collector_paused`), for the work of a
short command that makes many objects and frees none of them until it ends."""

from __future__ import annotations

import gc
from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def collector_paused() -> Iterator[None]:
    """The cyclic collector paused for the block, then as it was. Loading a command's modules, or
    reading and judging a log, builds some hundred thousand objects that all live on: the collector,
    started every few hundred new containers, would walk them again and again and find nothing to
    free (a fifth of ``check``'s time on 100k records). Reference counting frees everything else."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()
