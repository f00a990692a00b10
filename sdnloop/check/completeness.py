"""Completeness: no record missing. No gap in any stream's sequence numbers, no ``k`` missing from the
states, commands, applies or any flow's shaping records, no duplicate, a finished file. A log that
ends before its run did fails here first, naming where (:class:`~sdnloop.check.cut.Cut`).
"""

from __future__ import annotations

from typing import Any

from sdnloop.check.cut import Cut
from sdnloop.check.verdict import Check, show_record
from sdnloop.check.view import LogView, first_missing_k


def check_completeness(run, v: LogView, mid_run: str | None = None, cut_end: bool = False,
                       cut: Cut | None = None) -> Check:
    """No record missing: no gap in any stream's sequence numbers, no ``k`` missing. ``mid_run``: why
    the log begins with the run in progress (:func:`~sdnloop.check.cut.begins_mid_run`), so each
    stream counts from its first record.
    ``cut_end``: the log is a window cut before the run's end, where a shaper still held copies;
    it writes a copy's record when the copy leaves, so only the copies that reached the actuator
    in the window must have theirs (the sequence numbers show that no earlier record is missing).
    ``cut``: the log ends before its run did (:func:`~sdnloop.check.cut.find_cut`), which fails this
    check first, with where; ``v`` is then the part before the cut
    (:func:`~sdnloop.check.cut.until_the_cut`), judged as usual."""
    problems: list[str] = [cut.describe()] if cut is not None else []
    named: list[dict[str, Any]] = [
        {"topic": r["topic"], "k": r["k"], "seq": r["seq"],
         "why": f"the last record of {s}: its stream ends here without its stopped record"}
        for s, r in cut.last.items()] if cut is not None else []
    joined = mid_run is not None
    gaps = run.seq_gaps(from_first=joined)
    for key, g in gaps.items():
        if g["missing"] or g["duplicates"]:
            problems.append(f"{key}: {g['missing']} missing seq (first {g['first_missing'][:5]}), "
                            f"{g['duplicates']} duplicated")
    if not run.complete:
        problems.append("the file is unfinished (no footer): recovered from a killed writer")

    def missing_k(keys, upto: int) -> list[int]:  # the first 6 only, without a set of range(upto)
        first = min(keys, default=0) if joined else 0
        return first_missing_k(keys, upto, 6, first)

    n_states = max(v.states) + 1 if v.states else 0
    for what, keys, upto in (("/plant/state", v.states, n_states), ("/controller/command", v.commands,
                             max(v.commands) + 1 if v.commands else 0),
                             ("/actuator/apply", v.applies, max(v.applies) + 1 if v.applies else 0)):
        miss = missing_k(keys, upto)
        if miss:
            problems.append(f"{what}: k missing {miss[:5]}{'...' if len(miss) > 5 else ''}")
    for flow, recs in v.shaped.items():
        if cut_end:
            arrived = {k for k, arrs in v.arrivals.items() if any(a["flow"] == flow for a in arrs)}
            miss = sorted(k for k in arrived if k not in recs)[:6]
        else:  # a cut log: up to its last whole decision (the copies after it may be in flight)
            upto = max(v.commands) + 1 if v.commands else 0
            miss = missing_k(recs, upto if cut is None else min(upto, cut.k_last + 1))
        if miss:
            problems.append(f"/flow/{flow}/shaped: k missing {miss[:5]}")
    if v.duplicates:
        problems.append(f"{len(v.duplicates)} duplicate records, first {show_record(v.duplicates[0])}")
    ok = not problems
    total = sum(g["records"] for g in gaps.values())
    detail = (f"{total} records from {len(gaps)} sources, no sequence gaps" if ok else "; ".join(problems))
    if joined:
        detail += f" ({mid_run}: each stream counted from its first record)"
    if cut_end:
        detail += " (the log is a window cut before the run's end: of the last copies, only those that " \
                  "reached the actuator in it must have their shaping record)"
    extra: dict[str, Any] = {"sources": gaps}
    if cut is not None:
        extra["cut"] = cut.as_dict()
    return Check("completeness", ok, detail, named + list(v.duplicates), extra)
