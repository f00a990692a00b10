"""Trace-driven flows: copy ``k`` of a flow takes the delay the trace holds for ``k``.

    d_k = trace[k mod n]          (looped, the default)
    d_k = trace[k] if k < n, else lost      (trace_loop = false)

A trace is a recorded sequence of one flow's delays (model seconds; ``inf``: lost): a CSV file
(one row per copy: the delay or ``lost``, optionally a ``k`` column before it), or the
``/flow/<i>/shaped`` records of an earlier run's MCAP log (docs/log-format.md; a duplicate's record
is not the copy's own delay and is skipped). Nothing is random: a trace flow replays exactly what
was recorded, in the same order, in the live shaper and in ``simulate``.

Its law for the design is the trace's own empirical fraction, ``F(t) = #{k : d_k <= t} / n``
(:class:`TraceLaw`), so ``p`` is the empirical dropout rate of the trace; the dependence across
``k`` is the trace's own (its empirical autocorrelation, :func:`sdnloop.impairments.dependence_time`).
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from sdnloop.cdr import layout_of
from sdnloop.distributions import Empirical
from sdnloop.errors import InputError

#: How a CSV row says its copy was lost.
LOST_WORDS = frozenset({"lost", "inf", ""})


@dataclass(frozen=True, kw_only=True)
class TraceLaw(Empirical):
    """The empirical law of a trace: ``G`` the step ECDF of its delivered delays, ``loss`` the
    fraction lost, so ``F(t) = (1 - loss) G(t)`` is the fraction of copies delivered by ``t``
    (:class:`sdnloop.distributions.Empirical` of the delivered delays, under its own kind)."""

    kind: ClassVar[str] = "trace"

    def _density(self, t):
        return None  # a step ECDF: no density; check tests its support


@dataclass(frozen=True)
class DelayTrace:
    """One flow's recorded delays by ``k`` (``inf``: lost), ``source`` the file it came from."""

    delays: np.ndarray
    source: str
    loop: bool = True

    def __post_init__(self) -> None:
        if self.delays.size == 0:
            raise InputError(f"trace {self.source!r}: no copies in it")

    def __len__(self) -> int:
        return int(self.delays.size)

    def at(self, k: int) -> float:
        """``d_k`` (see the module's docstring)."""
        n = self.delays.size
        if self.loop:
            return float(self.delays[k % n])
        return float(self.delays[k]) if k < n else math.inf

    def replay(self, steps: int) -> np.ndarray:
        """``d_0 .. d_{steps-1}``."""
        n = self.delays.size
        if self.loop:
            return self.delays[np.arange(steps) % n]
        out = np.full(steps, np.inf)
        out[:min(n, steps)] = self.delays[:steps]
        return out

    @property
    def law(self) -> TraceLaw:
        delivered = np.sort(self.delays[np.isfinite(self.delays)])
        lost = 1.0 - delivered.size / self.delays.size
        if lost >= 1.0:
            raise InputError(f"trace {self.source!r}: every copy in it is lost")
        return TraceLaw(file=self.source, samples=delivered, loss=lost)


def load_trace(path: str | Path, flow: int | None = None, loop: bool = True,
               where: str = "trace") -> DelayTrace:
    """A CSV trace, or flow ``flow``'s delays from an MCAP run log (``.mcap``); one line on a bad one."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{where}: no such file {str(p)!r}; expected a CSV of delays or a run log (.mcap)")
    if p.suffix.lower() == ".mcap":
        if flow is None:
            raise InputError(f"{where}: a run log holds every flow; say which with trace_flow = I")
        by_k = _mcap_delays(p, flow, where)
    else:
        if flow is not None:
            raise InputError(f"{where}: trace_flow applies to a run log (.mcap), not to {p.name!r}")
        by_k = _csv_delays(p, where)
    n = max(by_k) + 1
    delays = np.full(n, np.inf)  # a k the trace does not hold was not delivered
    for k, d in by_k.items():
        delays[k] = d
    return DelayTrace(delays, str(p), loop)


def _csv_delays(p: Path, where: str) -> dict[int, float]:
    """Rows ``DELAY`` or ``K,DELAY`` (``lost`` for a lost copy), an optional header naming them."""
    try:
        rows = [r for r in csv.reader(p.read_text(encoding="utf-8").splitlines())
                if r and not r[0].lstrip().startswith("#")]
    except UnicodeDecodeError:
        raise InputError(f"{where}: {p.name!r} is not UTF-8 text") from None
    if rows and rows[0] and _is_header(rows[0]):
        header = [c.strip().lower() for c in rows.pop(0)]
        if "delay" not in header:
            raise InputError(f"{where}: {p.name!r}: the header has no 'delay' column (expected delay[,k])")
        i_delay, i_k = header.index("delay"), header.index("k") if "k" in header else None
    else:
        width = len(rows[0]) if rows else 1
        i_delay, i_k = (1, 0) if width >= 2 else (0, None)
    out: dict[int, float] = {}
    for line, row in enumerate(rows, start=1):
        try:
            text = row[i_delay].strip().lower()
            k = len(out) if i_k is None else int(row[i_k])
        except (IndexError, ValueError):
            raise InputError(f"{where}: {p.name!r} row {line}: expected DELAY or K,DELAY (K an integer), "
                             f"got {','.join(row)[:40]!r}") from None
        delay = math.inf if text in LOST_WORDS else _delay_number(text, f"{where}: {p.name!r} row {line}")
        if k < 0 or k in out:
            raise InputError(f"{where}: {p.name!r} row {line}: k={k} is negative or given twice")
        out[k] = delay
    if not out:
        raise InputError(f"{where}: {p.name!r} holds no delays")
    return out


def _is_header(row: list[str]) -> bool:
    first = row[0].strip().lower()
    if first in LOST_WORDS:
        return False
    try:
        float(first)
    except ValueError:
        return True
    return False


def _delay_number(text: str, where: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value >= 0):
        raise InputError(f"{where}: expected a delay in seconds >= 0 or 'lost', got {text[:40]!r}")
    return value


def _record(schema, encoding: str, data: bytes) -> dict:
    """A log record as a dict: CDR by the ros2msg layout its schema holds (NaN: null), or JSON."""
    if encoding != "cdr":
        return json.loads(data)
    if schema is None or schema.encoding != "ros2msg":
        raise ValueError("a CDR record without its ros2msg schema")
    rec = layout_of(schema.data.decode("utf-8")).decode(data)
    return {n: None if isinstance(v, float) and math.isnan(v) else v for n, v in rec.items()}


def _mcap_delays(p: Path, flow: int, where: str) -> dict[int, float]:
    """Flow ``flow``'s copies in a run log: the ``delay`` of each ``/flow/<flow>/shaped`` record."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    topic = f"/flow/{flow}/shaped"  # sdnloop.log.contract.flow_topic, a layer above this one
    out: dict[int, float] = {}
    try:
        with p.open("rb") as f:
            for schema, channel, message in make_reader(f).iter_messages(topics=[topic]):
                rec = _record(schema, channel.message_encoding, message.data)
                if rec.get("duplicate"):
                    continue
                d = rec.get("delay")
                out.setdefault(int(rec["k"]), math.inf if d is None else float(d))
    except (McapError, ValueError, KeyError, TypeError, OSError) as exc:  # CdrError is a ValueError
        raise InputError(f"{where}: {p.name!r} is not a readable run log ({str(exc)[:80]})") from None
    if not out:
        raise InputError(f"{where}: {p.name!r} has no {topic} records (trace_flow = {flow})")
    return out
