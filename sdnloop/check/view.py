"""The run's records arranged for the checks (:class:`LogView`): per key, the first record of each
topic as the reader's validated dict; any further record of the same key is a duplicate, named for
completeness. Each rule reads this view, never the log, so a rule can be tried on a handful of
hand-made records.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any

from sdnloop.check.verdict import named
from sdnloop.log.contract import TOPIC_APPLY, TOPIC_ARRIVAL, TOPIC_COMMAND, TOPIC_EVENT, TOPIC_STATE


@dataclass
class LogView:
    """The run's records arranged for the checks (first record per key; duplicates counted)."""

    states: dict[int, Any]
    commands: dict[int, Any]
    shaped: dict[int, dict[int, Any]]  # flow -> k -> record
    arrivals: dict[int, list[Any]]  # k -> arrival records (first per flow), by t_arrive
    applies: dict[int, Any]
    duplicates: list[dict[str, Any]]
    events: list[Any]
    # flow -> k -> the duplicate's record, for a duplicating flow (the shaper marks it duplicate)
    second_copies: dict[int, dict[int, Any]] = field(default_factory=dict)
    # the stream each event came in (its MCAP channel's source), parallel to events: who said it
    event_sources: list[str] = field(default_factory=list)


def _first_by_k(topic: str, records: list[dict[str, Any]], dup: list) -> dict[int, dict[str, Any]]:
    out: dict[int, dict[str, Any]] = {}
    for r in records:
        k = r["k"]
        if k in out:
            dup.append(named(topic, r, f"a second record for k={k}"))
        else:
            out[k] = r
    return out


def _rows(tl) -> list[dict[str, Any]]:
    """A topic's records as the reader's validated dicts (no model is built: the checks read columns)."""
    if tl.rows and not isinstance(tl.rows[0], dict):
        return [r.model_dump() for r in tl.rows]
    return tl.rows


def arrange(run) -> LogView:
    """The run's records by key, as validated dicts (first record per key; duplicates named)."""
    dup: list[dict[str, Any]] = []
    states = _first_by_k(TOPIC_STATE, _rows(run.topic(TOPIC_STATE)), dup)
    commands = _first_by_k(TOPIC_COMMAND, _rows(run.topic(TOPIC_COMMAND)), dup)
    shaped, second = {}, {}
    for flow, tl in run.flows().items():
        rows = _rows(tl)
        shaped[flow] = _first_by_k(tl.topic, [r for r in rows if not r.get("duplicate")], dup)
        copies = [r for r in rows if r.get("duplicate")]
        if copies:
            second[flow] = _first_by_k(tl.topic, copies, dup)
    applies = _first_by_k(TOPIC_APPLY, _rows(run.topic(TOPIC_APPLY)), dup)
    arrivals: dict[int, list[dict[str, Any]]] = defaultdict(list)
    seen: set[tuple[int, int]] = set()
    for r in _rows(run.topic(TOPIC_ARRIVAL)):
        key = (r["k"], r["flow"])
        if key in seen:
            dup.append(named(TOPIC_ARRIVAL, r, f"a second arrival of (k={key[0]}, flow={key[1]})"))
            continue
        seen.add(key)
        arrivals[key[0]].append(r)
    for lst in arrivals.values():
        lst.sort(key=lambda r: (r["t_arrive"], r["flow"]))
    events = run.topic(TOPIC_EVENT)
    return LogView(states, commands, shaped, dict(arrivals), applies, dup, events.records, second,
                   list(events.sources))


def first_missing_k(keys, upto: int, limit: int, first: int = 0) -> list[int]:
    """The first ``limit`` integers in ``[first, upto)`` absent from ``keys`` (a forged k of 10^15 is
    cheap)."""
    out: list[int] = []
    expect = first
    for k in sorted(k for k in keys if first <= k < upto):
        if k > expect:
            out.extend(range(expect, min(k, expect + limit - len(out))))
            if len(out) >= limit:
                return out
        expect = k + 1
    out.extend(range(expect, min(upto, expect + limit - len(out))))
    return out
