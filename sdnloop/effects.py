"""The effects every role's sans-IO core shares (each core adds its own): a refused or faulty event.

A core counts what it refuses in its own ``counts``; its driver records each :class:`Fault` as an
event of ``kind`` at ``t`` (``sdnloop.service.log_stream``), so that every role writes it alike.
"""

from __future__ import annotations

from typing import NamedTuple


class Fault(NamedTuple):  # a named tuple: the shaper makes one per refused copy, on its hot path
    """Record a ``kind`` event (a refused or faulty message, or a missed input) at model time ``t``."""

    kind: str
    detail: str | dict
    t: float
