"""Where a log begins or ends inside its run, and the decisions it can judge whole.

A log that ends before its run did (cut, or a killed recorder's, recovered) has streams without
their ``stopped`` event (:func:`streams_without_stop`); its :class:`Cut` ends at ``end_t``, the
earliest of their last records' model times, and the rules judge the decisions ``k <= k_last`` only,
``(k_last + d + 1) h <= end_t`` (the deadline a period before the cut, no copy of ``k`` still in its
shaper). A log whose recorder joined the run in progress judges the ``k`` with ``kh`` no earlier
than the first record of every stream (:func:`since_every_stream_began`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from sdnloop.check.view import LogView
from sdnloop.log.contract import TOPIC_EVENT, topic_role

JOINED = "the recorder joined the run in progress"


def begins_mid_run(options: dict[str, Any]) -> str | None:
    """Why a log begins with its run in progress, or None: its recorder joined (``options.join``),
    or ``sdnloop convert`` cut it at a start (``options.window.start_ns``)."""
    if options.get("join"):
        return JOINED
    window = options.get("window")
    if isinstance(window, dict) and window.get("start_ns") is not None:
        return "the log is a window of the run, cut after its start"
    return None


def cut_before_end(options: dict[str, Any]) -> bool:
    """Whether ``sdnloop convert`` cut the log before its run's end (``options.window.end_ns``)."""
    window = options.get("window")
    return isinstance(window, dict) and window.get("end_ns") is not None


@dataclass
class Cut:
    """Where a live run's log ends before its run did (a killed recorder's file, recovered; a file
    cut with ``head -c``, recovered): the streams that reach the log's end without the ``stopped``
    event that closes each. ``last``: each such source's last record (``topic, k, seq, log_time_ns``
    and its model time ``t``); ``end_t``: the earliest of their model times, before which every
    stream is whole; ``k_last``: the last ``k`` whose decision the log holds everything for; past it
    the rules cannot judge, since what belongs to a later decision may lie past the cut."""

    end_ns: int
    end_t: float
    k_last: int
    last: dict[str, dict[str, Any]]
    h: float

    @property
    def k_end(self) -> int:
        """The period the cut falls in."""
        return math.floor(self.end_t / self.h + 1e-9)

    def describe(self) -> str:
        ends = ", ".join(f"{s} after {r['topic']} k={r['k']} seq={r['seq']} (t = {r['t']:.6g})"
                         for s, r in self.last.items())
        return (f"the log ends before its run did, at t = {self.end_t:.6g} (k = {self.k_end}): "
                f"{len(self.last)} stream(s) end without their stopped record: {ends}; "
                f"the rules judge k <= {self.k_last} only")

    def note(self) -> str:
        return (f" [judged up to k = {self.k_last}: the log is cut at t = {self.end_t:.6g}, what came "
                "after is not in it (see completeness)]")

    def as_dict(self) -> dict[str, Any]:
        return {"t": self.end_t, "k": self.k_end, "k_last": self.k_last, "streams": self.last}


def _row_field(row, name: str):
    return row.get(name) if isinstance(row, dict) else getattr(row, name, None)


def streams_without_stop(run) -> dict[str, dict[str, Any]]:
    """Every source that logs events (a live service: a simulated log has none) and has no
    ``stopped`` event, with its last record: ``{topic, k, seq, log_time_ns}``."""
    events = run.topic(TOPIC_EVENT)
    stopped = {s for e, s in zip(events.records, events.sources, strict=True) if e.kind == "stopped"}
    open_ = set(events.sources) - stopped
    last: dict[str, dict[str, Any]] = {}
    for topic, tl in run.topics.items():
        if not open_ or not len(tl) or topic_role(topic) == "recorder":  # the services' own records
            continue
        sources = np.asarray(tl.sources)
        for s in open_:
            idx = np.nonzero(sources == s)[0]
            if idx.size and (s not in last or int(tl.log_time_ns[idx[-1]]) > last[s]["log_time_ns"]):
                row = tl.rows[int(idx[-1])]  # sorted by log time: the stream's newest
                last[s] = {"topic": topic, "k": _row_field(row, "k"), "seq": _row_field(row, "seq"),
                           "log_time_ns": int(tl.log_time_ns[idx[-1]])}
    return last


def find_cut(run, h: float, d: int, v: LogView | None = None) -> Cut | None:
    """The :class:`Cut` of a log whose file ends before its run did, or None. A stream without its
    ``stopped`` counts as cut when it lasts to within a second plus two log batches of the log's
    end (each service sends a batch every ``run.log_batch``, so at a cut every running stream
    ends about then); one that ends well before, while the others go on, is a service that died.

    ``k_last``: the decision of ``k`` is whole once its deadline ``(k + d) h`` is a period before
    ``end_t`` (a record is logged a moment after its event). With ``v`` it is also before the
    first copy still in its shaper at the cut: a shaping record is written when its copy leaves,
    which for a long delay is after ``end_t``."""
    meta = run.meta
    if meta is None or cut_before_end(meta.options) or run.end_ns is None:
        return None  # a convert window: its stopped events lie past its end by design
    margin_ns = int((1.0 + 2 * run.scenario().run.log_batch) * 1e9)
    last = {s: r for s, r in streams_without_stop(run).items() if r["log_time_ns"] >= run.end_ns - margin_ns}
    if not last:
        return None
    for r in last.values():
        r["t"] = (r["log_time_ns"] / 1e9 - meta.t0) / meta.time_scale
    end_t = min(r["t"] for r in last.values())
    k_last = math.floor(end_t / h + 1e-9) - d - 1
    if v is not None:
        k_last = min(k_last, _first_in_flight(v, k_last, end_t - h) - 1)
    return Cut(run.end_ns, end_t, k_last, dict(sorted(last.items())), h)


def _first_in_flight(v: LogView, upto: int, settled_t: float) -> int:
    """The first ``k <= upto`` with a command whose shaping record is missing on a flow while its
    copy had not arrived by ``settled_t``: it may have been in its shaper at the cut. A record
    missing although its copy arrived is a hole of its own, for completeness to name."""
    first = min(v.applies, default=0)  # a joined log judges from its first decision on
    arrived = {(r["k"], r["flow"]) for lst in v.arrivals.values() for r in lst if r["t_arrive"] <= settled_t}
    for k in sorted(k for k in v.commands if first <= k <= upto):
        if any(k not in recs and (k, flow) not in arrived for flow, recs in v.shaped.items()):
            return k
    return upto + 1


def until_the_cut(v: LogView, cut: Cut) -> LogView:
    """The decisions a cut log can judge: those of ``k <= cut.k_last``. A later decision's
    command, copies or arrivals may be past the cut of their stream: missing from the log, not from
    the run, so judging them would blame the loop for the cut."""
    keep = cut.k_last
    return replace(v, applies={k: a for k, a in v.applies.items() if k <= keep},
                   arrivals={k: a for k, a in v.arrivals.items() if k <= keep},
                   shaped={f: {k: r for k, r in recs.items() if k <= keep} for f, recs in v.shaped.items()},
                   second_copies={f: {k: r for k, r in recs.items() if k <= keep}
                                  for f, recs in v.second_copies.items()})


def since_every_stream_began(v: LogView, h: float) -> LogView:
    """The decisions a log whose recorder joined the run in progress can judge: those of every
    ``k`` whose sending instant ``kh`` is no earlier than the first record of every stream (each
    service's stream resumes at its own instant). Everything about such a ``k`` happened after
    the recorder heard from everyone; an earlier ``k``'s copies may have arrived unheard."""
    firsts = [min(r["t"] for r in v.states.values()) if v.states else None,
              min(r["t_send"] for r in v.commands.values()) if v.commands else None,
              min((r["t_arrive"] for rs in v.arrivals.values() for r in rs), default=None),
              min((r["t_applied"] for r in v.applies.values()), default=None),
              # a shaped record is written when its copy leaves (or is lost on arrival), not at kh
              *(min((r["t_release"] if r.get("t_release") is not None else r["t_recv"]
                     for r in recs.values() if (r.get("t_release") if r.get("t_release") is not None
                                                else r.get("t_recv")) is not None), default=None)
                for recs in v.shaped.values())]
    begun = max((t for t in firsts if t is not None), default=0.0)
    k0 = math.ceil(begun / h - 1e-9)
    return replace(v, applies={k: a for k, a in v.applies.items() if k >= k0},
                   arrivals={k: a for k, a in v.arrivals.items() if k >= k0},
                   shaped={f: {k: r for k, r in recs.items() if k >= k0} for f, recs in v.shaped.items()},
                   second_copies={f: {k: r for k, r in recs.items() if k >= k0}
                                  for f, recs in v.second_copies.items()})
