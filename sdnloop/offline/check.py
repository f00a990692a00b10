"""``sdnloop check LOG``: prove from a run log alone that the loop kept the paper's rules.

The rules are those of Section III-A (the event-driven strategy eta, Fig. 2) and model eq. (3):

- deadline rule: command ``u_k`` is applied at ``kh + dh`` from the FIRST copy that arrived by then,
  else a dropout (zero input); so no applied copy arrived late, every ``k`` with an on-time copy was
  applied, the applied copy is the earliest on-time one and carries ``u_k``, and a dropout happens
  exactly when no copy was on time;
- model: ``x_{k+1} = A_h x_k + B_h v_k`` with ``v_k`` the input applied at ``kh`` (eq. (3));
- delays: copy delays on flow ``i`` follow ``F_i`` (Section II), tested per flow by Kolmogorov-Smirnov
  on the delivered copies and a binomial test on the lost ones;
- dropout: the rate is ``p = prod_i (1 - F_i(dh))`` (proof of Theorem 1), tested with a Clopper-Pearson
  interval on the dropouts the emulated network made (no copy due by its drawn delay, counted from
  ``kh``); the dropouts software made (a copy was due, none arrived in time) are counted apart, and
  every copy late through software is named with the hop that made it late (:class:`Attribution`);
- stability: Lemma 2 / Theorem 1's verdict ``p < p_max`` against the observed trend of ``|x_k|^2``;
- timing and completeness: how precisely the deadlines were kept, and no record missing. A live
  log that ends before its run did (cut, or a killed recorder's, recovered: streams without their
  ``stopped`` event) fails completeness first, naming where it ends; the other rules then judge
  only the decisions it holds whole (:class:`Cut`).

The scenario comes from ``/run/meta``. Every failing check names the offending records as
``topic k=.. seq=..``. The statistical checks use fixed levels (stated in their details) so that a
correct loop passes with probability >= 99.9 % per check.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from scipy import special, stats

from sdnloop.errors import LogError
from sdnloop.impairments import MIN_TRACE_FOR_DEPENDENCE, dependence_time
from sdnloop.log.contract import (
    TOPIC_APPLY,
    TOPIC_ARRIVAL,
    TOPIC_COMMAND,
    TOPIC_EVENT,
    TOPIC_STATE,
    event_detail,
)
from sdnloop.result import Result, jsonable

ALPHA = 1e-3  # level of every statistical check (per check; split over flows by Bonferroni)
MAX_NAMED = 20  # offending records listed per check
MIN_TREND_STATES = 30  # fewer states than this: the stability trend is "inconclusive"
TREND_POINTS = 500  # states used by the trend estimate (evenly spaced) on long runs


@dataclass
class Check:
    name: str
    ok: bool
    detail: str
    records: list[dict[str, Any]] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        out = {"name": self.name, "ok": bool(self.ok), "detail": self.detail, **self.extra}
        if self.records:
            out["records"] = self.records[:MAX_NAMED]
            out["offending"] = len(self.records)
        return out


def _name(topic: str, rec, why: str) -> dict[str, Any]:
    if isinstance(rec, dict):
        return {"topic": topic, "k": rec.get("k"), "seq": rec["seq"], "why": why}
    return {"topic": topic, "k": getattr(rec, "k", None), "seq": rec.seq, "why": why}


def _fmt_record(r: dict[str, Any]) -> str:
    return f"{r['topic']} k={r['k']} seq={r['seq']}: {r['why']}"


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
        if not open_ or not len(tl):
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


def _first_by_k(topic: str, records: list[dict[str, Any]], dup: list) -> dict[int, dict[str, Any]]:
    out: dict[int, dict[str, Any]] = {}
    for r in records:
        k = r["k"]
        if k in out:
            dup.append(_name(topic, r, f"a second record for k={k}"))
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
            dup.append(_name(TOPIC_ARRIVAL, r, f"a second arrival of (k={key[0]}, flow={key[1]})"))
            continue
        seen.add(key)
        arrivals[key[0]].append(r)
    for lst in arrivals.values():
        lst.sort(key=lambda r: (r["t_arrive"], r["flow"]))
    return LogView(states, commands, shaped, dict(arrivals), applies, dup, run.records(TOPIC_EVENT), second)


def missing_applies(v: LogView) -> dict[int, Any]:
    """Commands whose application reached the plant too late: it held zero input instead."""
    out = {}
    for e in v.events:
        if e.kind == "apply_missing":
            k = event_detail(e)[1].get("k")
            if isinstance(k, int):
                out[k] = e
    return out


# --------------------------------------------------------------------------- the checks


def _same_vector(a, b, tol: float = 1e-12) -> bool:
    """Equal up to rounding (the copy carries the command's u through JSON, which is exact)."""
    return len(a) == len(b) and all(abs(x - y) <= tol * (1.0 + abs(y)) for x, y in zip(a, b, strict=True))


def _rows_equal(a: list, b: list) -> np.ndarray:
    """Row by row, :func:`_same_vector` of ``a[i]`` and ``b[i]``: as arrays when every vector has
    one length, one pair at a time otherwise (a forged record may carry any length)."""
    x: np.ndarray | None
    y: np.ndarray | None
    try:
        x, y = np.array(a, dtype=float), np.array(b, dtype=float)
    except (ValueError, TypeError):
        x = y = None
    if x is not None and y is not None and x.ndim == 2 and x.shape == y.shape:
        return np.all(np.abs(x - y) <= 1e-12 * (1.0 + np.abs(y)), axis=1)
    return np.array([_same_vector(u, w) for u, w in zip(a, b, strict=True)], dtype=bool)


def check_deadline_rule(v: LogView, d: int, h: float, q: int, safe_input) -> Check:
    """The deadline rule (Section II): the actuator applies at ``(k+d)h`` the first copy of ``u_k``
    that arrived by then, else zero (or the configured safe input).

    Each clause is evaluated once over the columns of the log; a record is explained only when a
    clause fails for it. ``tol`` absorbs the rounding of ``(k+d)h``.
    """
    tol = 1e-9 * max(1.0, h)
    bad: list[dict[str, Any]] = []
    # -- arrivals: the on_time flag is "arrived by (k+d)h"
    arrivals = [r for lst in v.arrivals.values() for r in lst]
    a_deadline = np.array([(r["k"] + d) * h for r in arrivals], dtype=float)
    a_t = np.array([r["t_arrive"] for r in arrivals], dtype=float)
    a_flag = np.array([r["on_time"] for r in arrivals], dtype=bool)
    for i in np.nonzero(a_flag != (a_t <= a_deadline + tol))[0]:
        r = arrivals[i]
        bad.append(_name(TOPIC_ARRIVAL, r, f"on_time={r['on_time']} but t_arrive={r['t_arrive']:.9g} "
                                           f"and the deadline is {a_deadline[i]:.9g}"))
    # -- decisions, in k order: per decision its earliest on-time arrival and its own flow's copy
    applies = sorted(v.applies.items())
    recs = [a for _, a in applies]
    row_of = {k: i for i, (k, _) in enumerate(applies)}
    deadline = np.array([(k + d) * h for k, _ in applies], dtype=float)
    earliest = np.full(len(recs), np.inf)
    mine = np.full(len(recs), np.nan)
    for r, t in zip(arrivals, a_t, strict=True):
        row = row_of.get(r["k"])
        if row is None:
            continue
        if t <= deadline[row] + tol and t < earliest[row]:
            earliest[row] = t
        if r["flow"] == recs[row]["flow"] and np.isnan(mine[row]):
            mine[row] = t
    applied = np.array([a["applied"] for a in recs], dtype=bool)
    wrong_deadline = np.abs(np.array([a["t_deadline"] for a in recs], dtype=float) - deadline) > tol
    cmds = [v.commands.get(k) for k, _ in applies]
    unsent = np.array([c is None for c in cmds], dtype=bool)
    u = [a["u"] for a in recs]
    sent_u = [c["u"] if c is not None else own for c, own in zip(cmds, u, strict=True)]
    wrong_u = ~unsent & ~_rows_equal(u, sent_u)
    never_arrived = applied & np.isnan(mine)
    after_deadline = applied & ~never_arrived & (mine > deadline + tol)
    not_first = applied & ~never_arrived & ~after_deadline & (mine > earliest + tol)
    expired = np.array([a["t_applied"] for a in recs], dtype=float) > deadline + h + tol
    dropped_on_time = ~applied & np.isfinite(earliest) & ~expired
    allowed = _rows_equal(u, [[0.0] * q] * len(u))
    if safe_input is not None:
        allowed |= _rows_equal(u, [list(safe_input)] * len(u))
    wrong_dropout_u = ~applied & ~allowed
    failing = (wrong_deadline | never_arrived | after_deadline | not_first | (applied & (unsent | wrong_u))
               | dropped_on_time | wrong_dropout_u)
    for i in np.nonzero(failing)[0]:
        (k, a), dl = applies[i], deadline[i]
        first = min((r for r in v.arrivals.get(k, []) if r["t_arrive"] <= dl + tol),
                    key=lambda r: (r["t_arrive"], r["flow"]), default=None)
        if wrong_deadline[i]:
            bad.append(_name(TOPIC_APPLY, a, f"t_deadline={a['t_deadline']:.9g}, expected (k+d)h = {dl:.9g}"))
        if never_arrived[i]:
            bad.append(_name(TOPIC_APPLY, a, f"applied a copy from flow {a['flow']} that never arrived"))
        elif after_deadline[i]:
            bad.append(_name(TOPIC_APPLY, a, f"applied the copy from flow {a['flow']} that arrived at "
                                             f"{mine[i]:.9g}, after its deadline {dl:.9g}"))
        elif not_first[i] and first is not None:
            bad.append(_name(TOPIC_APPLY, a, f"applied flow {a['flow']} (t={mine[i]:.9g}), but flow "
                                             f"{first['flow']} arrived first (t={first['t_arrive']:.9g})"))
        if applied[i] and unsent[i]:
            bad.append(_name(TOPIC_APPLY, a, "applied a command that was never sent"))
        elif applied[i] and wrong_u[i]:
            cmd = cmds[i]
            assert cmd is not None  # wrong_u holds only for a command that was sent
            bad.append(_name(TOPIC_APPLY, a, f"applied u={a['u']}, but the command of k={k} is "
                                             f"u={cmd['u']}"))
        if dropped_on_time[i] and first is not None:
            bad.append(_name(TOPIC_APPLY, a, f"dropout, but flow {first['flow']} arrived on time "
                                             f"(t={first['t_arrive']:.9g} <= {dl:.9g})"))
        if wrong_dropout_u[i]:
            bad.append(_name(TOPIC_APPLY, a, f"dropout applied u={a['u']}, expected zeros"))
    n = len(v.applies)
    dropouts = int((~applied).sum())
    if bad:
        detail = f"{len(bad)} violation(s); first: {_fmt_record(bad[0])}"
    else:
        detail = (f"{n} decisions ({n - dropouts} applied, {dropouts} dropouts): every applied copy was the "
                  "first on-time arrival and carried its u_k; every dropout had no on-time copy or was "
                  "decided after the plant's next sample")
    return Check("deadline_rule", not bad, detail, bad)


def applied_inputs(v: LogView, d: int, q: int) -> dict[int, np.ndarray]:
    """Input held over [kh, (k+1)h): the decision of command k - d (zero before the first).

    A live plant that got the decision too late (an ``apply_missing`` event) held zero instead;
    the timing check reports that, the model check uses what the plant actually integrated.
    """
    late = missing_applies(v)
    out = {}
    for k in v.states:
        a = v.applies.get(k - d)
        if k < d or a is None or (k - d) in late:
            out[k] = np.zeros(q)
        else:
            out[k] = np.asarray(a["u"], dtype=float)
    return out


def check_model(v: LogView, A_h, B_h, d: int, h: float, noise_std: float) -> Check:
    n_states = len(v.states)
    q = B_h.shape[1]
    zeros = [0.0] * q
    held = applied_inputs(v, d, q)
    # steps whose decision record exists (a missing one is for completeness to report)
    pairs = [k for k in sorted(v.states) if k + 1 in v.states and (k < d or (k - d) in v.applies)]
    # Noise-free: the record's JSON floats are exact, so only rounding remains. With noise
    # w_k ~ N(0, s^2 I): |w| per component stays below z s for all components at family level ALPHA.
    z = stats.norm.isf(ALPHA / (2 * max(1, len(pairs) * A_h.shape[0]))) if noise_std > 0 else 0.0
    bad: list[dict[str, Any]] = []
    worst = 0.0
    if pairs:
        ks = np.array(pairs)
        X = np.array([v.states[k]['x'] for k in pairs], dtype=float)
        X1 = np.array([v.states[k + 1]['x'] for k in pairs], dtype=float)
        V = np.array([held[k] for k in pairs], dtype=float)
        V_prev = np.array([held[k - 1] if k - 1 in v.states else zeros for k in pairs], dtype=float)
        pred = X @ A_h.T + V @ B_h.T
        # rounding in A_h x + B_h v is relative to the size of its terms
        scale = (np.abs(X) @ np.abs(A_h).T + np.abs(V) @ np.abs(B_h).T).max(axis=1) + 1e-300
        # an input switched delta after kh (a plant integrating the switch time) moves x_{k+1} by at
        # most ||e^{A h}|| ||B_h / h|| delta ||v_k - v_{k-1}||: allow for it when the log shows a delta
        delta = np.array([max(0.0, v.applies[k - d]['t_applied'] - v.applies[k - d]['t_deadline'])
                          if k >= d else 0.0 for k in pairs])
        gain = np.linalg.norm(A_h, 2) * np.linalg.norm(B_h, 2) / h
        switch = 1.5 * gain * delta * np.linalg.norm(V - V_prev, axis=1)
        tol = 1e-9 * scale + z * noise_std + switch
        err = np.abs(X1 - pred).max(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(tol > 0, err / tol, np.inf)
        worst = float(np.nanmax(ratio)) if ratio.size else 0.0
        for idx in np.nonzero(err > tol)[0]:
            k = int(ks[idx])
            bad.append(_name(TOPIC_STATE, v.states[k + 1],
                             f"x_{k + 1}={v.states[k + 1]['x']} but A_h x_{k} + B_h v_{k} = "
                             f"{pred[idx].tolist()} "
                             f"(error {err[idx]:.3g} > tolerance {tol[idx]:.3g}; "
                             f"v_{k} from /actuator/apply k={k - d})"))
    how = (f"noise std {noise_std:g}: tolerance {z:.2f} sigma per component (family level {ALPHA:g})"
           if noise_std > 0 else "no process noise: tolerance 1e-9 relative to |A_h||x_k| + |B_h||v_k|")
    if bad:
        detail = (f"{len(bad)} of {len(pairs)} steps break x_(k+1) = A_h x_k + B_h v_k; "
                  f"first: {_fmt_record(bad[0])}")
    else:
        detail = f"{len(pairs)} of {max(n_states - 1, 0)} steps obey x_(k+1) = A_h x_k + B_h v_k ({how})"
    return Check("model_consistency", not bad, detail, bad, {"worst_error_over_tolerance": worst})


def check_delays(v: LogView, dists, alpha: float = ALPHA, processes: list | None = None,
                 cut: bool = False) -> Check:
    """Each flow's recorded delays against its law G_i (Kolmogorov-Smirnov) and its losses against
    its loss rate (binomial). For a correlated or bursty flow the tests use every ``lag``-th copy
    only (:meth:`sdnloop.impairments.FlowProcess.lag`), so that the copies they see are as good as
    independent, as both tests assume. ``cut``: the log is cut (:class:`Cut`), so a flow without
    copies before the cut is inconclusive, not a failure."""
    m = len(dists)
    level = alpha / max(1, 2 * m)  # KS and loss test per flow, Bonferroni
    parts, bad, per_flow = [], [], []
    ok = True
    for i, dist in enumerate(dists, start=1):
        all_recs = list(v.shaped.get(i, {}).values())
        process = processes[i - 1] if processes is not None else None
        lag = process.lag() if process is not None and hasattr(process, "lag") else 1
        dist = getattr(process, "copy_law", dist)  # a copy's own law (the link's time in), not the flow's
        recs = [r for r in all_recs if r["k"] % lag == 0]
        delivered = np.array([r['delay'] for r in recs if r['delay'] is not None], dtype=float)
        lost = sum(1 for r in recs if r['delay'] is None)
        info: dict[str, Any] = {"flow": i, "spec": dist.spec, "copies": len(recs), "lost": lost}
        if lag > 1:
            info["every_nth_copy"] = lag
        for r in all_recs:
            delay, t_out = r["delay"], r["t_out"]
            if delay is not None and t_out is not None and abs(r["t_in"] + delay - t_out) > 1e-9 * (
                    1 + abs(t_out)):
                bad.append(_name(f"/flow/{i}/shaped", r, f"t_out={r['t_out']} != t_in + delay"))
        if len(recs) == 0:
            info["verdict"] = "no copies before the cut: inconclusive" if cut else "no copies recorded"
            ok &= cut
            per_flow.append(info)
            parts.append(f"flow {i}: no copies" + (" before the cut" if cut else ""))
            continue
        trace = getattr(process, "trace", None)
        if trace is not None:  # nothing is drawn: each copy must carry the trace's entry for its k
            wrong = [r for r in all_recs
                     if (math.inf if r["delay"] is None else r["delay"]) != trace.at(r["k"])]
            bad += [_name(f"/flow/{i}/shaped", r, f"delay {r['delay']} != the trace's {trace.at(r['k'])}")
                    for r in wrong[:5]]
            info.update(test="replay of the trace", mismatches=len(wrong), ok=not wrong)
            parts.append(f"flow {i} (trace of {len(trace)}): {len(all_recs)} copies, "
                         f"{len(wrong)} off the trace")
            ok &= not wrong
            per_flow.append(info)
            continue
        # lost copies: binomial test against the configured loss probability
        p_loss = stats.binomtest(lost, len(recs), dist.loss).pvalue if len(recs) else 1.0
        info["loss_pvalue"] = p_loss
        flow_ok = p_loss >= level
        if delivered.size >= 5:
            if dist.pdf(np.array([dist.mean()])) is None or dist.spec.startswith(("const:", "empirical:")):
                # an atom or a step ECDF: KS does not apply; check the support instead
                support_ok = bool(np.all(dist.delivered_cdf(delivered) > 0))
                info["test"] = "support (distribution with atoms)"
                flow_ok &= support_ok
                info["ks_pvalue"] = None
            else:
                ks = stats.kstest(delivered, lambda t, dist=dist: dist.delivered_cdf(t))
                info["test"] = "kolmogorov-smirnov"
                info["ks_statistic"], info["ks_pvalue"] = float(ks.statistic), float(ks.pvalue)
                flow_ok &= ks.pvalue >= level
            ks_p = info.get("ks_pvalue")
            ks_txt = "n/a" if ks_p is None else f"{ks_p:.3g}"
            thinned = f" (every {lag}th copy: the flow is correlated)" if lag > 1 else ""
            parts.append(f"flow {i} ({dist.spec}): {delivered.size} delays{thinned}, KS p={ks_txt}, "
                         f"{lost} lost (loss test p={p_loss:.3g})")
        else:
            info["test"] = "too few delivered copies (< 5): inconclusive"
            parts.append(f"flow {i}: {delivered.size} delays, inconclusive")
        info["ok"] = bool(flow_ok)
        ok &= flow_ok
        per_flow.append(info)
    ok &= not bad
    detail = "; ".join(parts) + f" (each test at level {level:.2g}: {alpha:g} split over 2 tests x {m} flows)"
    return Check("delays", bool(ok), detail, bad, {"flows": per_flow})


def clopper_pearson(k: float, n: float, confidence: float) -> tuple[float, float]:
    """The exact binomial interval of ``k`` successes in ``n`` trials (real ``k``, ``n`` allowed: an
    effective count, see :func:`dropout_interval`).

    Its ends are Beta quantiles; ``special.betaincinv`` is the function ``stats.beta.ppf`` computes
    them with (the same numbers), without the distribution's argument handling around it: about 5 us
    instead of 0.5 ms, which the live view, computing one per decision, needs.
    """
    a = 1.0 - confidence
    lo = 0.0 if k <= 0 else float(special.betaincinv(k, n - k + 1, a / 2))
    hi = 1.0 if k >= n else float(special.betaincinv(k + 1, n - k, 1 - a / 2))
    return lo, hi


#: Fewest effective decisions (n / tau) for a dropout-rate verdict on correlated flows.
MIN_EFFECTIVE_DECISIONS = 30


def dropout_interval(k: int, n: int, confidence: float,
                     tau: float = 1.0) -> tuple[float, float, str] | None:
    """An interval for the dropout rate from ``k`` dropouts in ``n`` decisions, and its method.

    i.i.d. flows (``tau = 1``, the paper's model): Clopper-Pearson. Correlated or bursty flows make
    the decisions dependent: the variance of the rate is ``tau`` times the Bernoulli one (``tau`` the
    dropout indicator's integrated autocorrelation time, from the flows' own model:
    :func:`sdnloop.impairments.dependence_time`), so the interval is Clopper-Pearson on the
    effective counts ``k / tau`` of ``n / tau``; None (no verdict) when ``n / tau`` is below
    :data:`MIN_EFFECTIVE_DECISIONS`. A Bernoulli interval on such data would be too narrow.
    """
    if tau <= 1.0:
        lo, hi = clopper_pearson(k, n, confidence)
        return lo, hi, "clopper-pearson"
    if n / tau < MIN_EFFECTIVE_DECISIONS:
        return None
    lo, hi = clopper_pearson(k / tau, n / tau, confidence)
    return lo, hi, f"clopper-pearson on effective counts (tau = {tau:.3g} from the flows' model)"


@dataclass
class Attribution:
    """Every copy and every decision split into what the emulated network did and what software did.

    A copy's delay ``d_k^i`` is drawn by its shaper and counted from the sending instant ``kh``; by
    its draw it is due by the deadline ``(k + d) h`` exactly when ``d_k^i <= dh`` (Section III-A).
    Then:

    - a copy due by its draw that did not arrive by the deadline is **late through software**,
      whatever the cause; ``stage`` names the hop that crossed the deadline (``controller``: sent
      after it; ``to_shaper``: reached the shaper after it; ``shaper``: released after it or never;
      ``to_actuator``: released in time, arrived after it or not at all);
    - a decision with no copy due by its draw is a **network dropout**: an event of probability
      ``p = prod_i (1 - F_i(dh))`` whatever software does, so the dropout rate is judged on these;
    - a dropout with a copy due by its draw is a **software dropout**;
    - a copy not due by its draw that arrived by the deadline anyway is **early through software**
      (its shaper released it ``run.hop_allowance`` ahead and the hop was faster than that), and a
      network dropout that was applied all the same is a **software save**;
    - a decision missing a flow's shaping record (and no known copy due) is **unattributed**.

    So the dropouts observed are ``network - saves + software`` dropouts (unattributed apart).
    """

    due: int = 0  # copies due by their draw (decided k only)
    software_late: list[dict[str, Any]] = field(default_factory=list)
    stages: dict[str, int] = field(default_factory=dict)
    network_dropouts: int = 0
    software_dropouts: list[int] = field(default_factory=list)
    unattributed: int = 0
    decisions: int = 0
    dropouts: int = 0
    software_early: int = 0
    software_saves: list[int] = field(default_factory=list)

    @property
    def attributed_decisions(self) -> int:
        return self.decisions - self.unattributed


def attribute(v: LogView, d: int, h: float, m: int) -> Attribution:
    """Split the run's copies and decisions as :class:`Attribution` says (one pass over the log)."""
    tol = 1e-9 * max(1.0, h)
    budget = d * h + tol
    out = Attribution()
    arrived = {(r['k'], r['flow']): r for lst in v.arrivals.values() for r in lst}
    for k, a in v.applies.items():
        out.decisions += 1
        out.dropouts += not a['applied']
        deadline = (k + d) * h
        any_due, known = False, 0
        for flow in range(1, m + 1):
            s = _first_due(v.shaped.get(flow, {}).get(k), v.second_copies.get(flow, {}).get(k))
            if s is None:
                continue
            known += 1
            r = arrived.get((k, flow))
            if s['delay'] is None or s['delay'] > budget:
                out.software_early += r is not None and r['t_arrive'] <= deadline + tol
                continue
            any_due = True
            out.due += 1
            if r is not None and r['t_arrive'] <= deadline + tol:
                continue
            stage = _late_stage(v.commands.get(k), s, deadline + tol)
            out.stages[stage] = out.stages.get(stage, 0) + 1
            where = "never arrived" if r is None else f"arrived at {r['t_arrive']:.9g}"
            out.software_late.append(_name(TOPIC_ARRIVAL if r is not None else f"/flow/{flow}/shaped",
                                           r if r is not None else s,
                                           f"due by its draw ({s['delay']:.6g} <= dh = {d * h:g}) but "
                                           f"{where}, after the deadline {deadline:.9g} ({stage})"))
        if any_due:
            if not a['applied']:
                out.software_dropouts.append(k)
        elif known < m:
            out.unattributed += 1
        else:
            out.network_dropouts += 1
            if a['applied']:
                out.software_saves.append(k)
    return out


def _first_due(copy, second):
    """Of copy ``k``'s record and its duplicate's (if any), the one with the shorter delivered delay:
    the copy that, by its draw, reaches the actuator first."""
    if second is None or second.get("delay") is None:
        return copy
    if copy is None or copy.get("delay") is None or second["delay"] < copy["delay"]:
        return second
    return copy


def _late_stage(cmd, s, deadline: float) -> str:
    """The first hop of a copy that is past ``deadline`` (see :class:`Attribution`)."""
    if cmd is not None and cmd['t_send'] > deadline:
        return "controller"
    t_recv, t_release = s.get('t_recv'), s.get('t_release')
    if t_recv is None:  # a log from before the shaper recorded its own times
        return "shaper_or_transport"
    if t_recv > deadline:
        return "to_shaper"
    if t_release is None or t_release > deadline:
        return "shaper"
    return "to_actuator"


def check_dropout(att: Attribution, p: float, confidence: float = 1 - ALPHA, tau: float = 1.0) -> Check:
    """The dropout rate of the emulated network against ``p``; software's own dropouts apart.
    ``tau`` > 1: the flows are correlated or bursty (:func:`dropout_interval`)."""
    n, k = att.attributed_decisions, att.network_dropouts
    extra = {"decisions": att.decisions, "dropouts": att.dropouts, "network_dropouts": k,
             "dropouts_late_through_software": len(att.software_dropouts),
             "network_dropouts_applied_through_software": len(att.software_saves),
             "unattributed_decisions": att.unattributed, "p": p, "dependence_time": tau}
    if n == 0:
        return Check("dropout_rate", True, "no attributable decisions recorded: inconclusive",
                     extra={**extra, "rate": None, "ci": None, "method": None})
    interval = dropout_interval(k, n, confidence, tau)
    if interval is None:
        why = (f"a trace flow is shorter than {MIN_TRACE_FOR_DEPENDENCE} copies, too short for its own "
               "dependence to be known" if math.isinf(tau) else
               f"the flows are bursty (tau = {tau:.3g}) and {n} decisions are only {n / tau:.1f} "
               f"independent ones (at least {MIN_EFFECTIVE_DECISIONS} needed)")
        return Check("dropout_rate", True,
                     f"{k} network dropouts in {n} decisions = {k / n:.4f}, theory p = {p:.4f}: cannot "
                     f"judge, {why}",
                     extra={**extra, "rate": k / n, "ci": None,
                            "method": "none: too few effective decisions"})
    lo, hi, method = interval
    ok = lo <= p <= hi
    detail = (f"{att.dropouts} dropouts in {att.decisions} decisions: {k} by the network (no copy due by "
              f"its draw) = {k / n:.4f} of {n}; theory p = prod(1 - F_i(dh)) = {p:.4f} "
              f"{'inside' if ok else 'OUTSIDE'} the {confidence:.1%} {method} interval "
              f"[{lo:.4f}, {hi:.4f}]")
    if att.software_dropouts:
        detail += (f"; {len(att.software_dropouts)} by software (a copy was due by its draw, none arrived "
                   f"in time; first k={att.software_dropouts[0]})")
    if att.software_saves:
        detail += (f"; {len(att.software_saves)} applied though no copy was due by its draw (a copy "
                   f"arrived early through software; first k={att.software_saves[0]})")
    if att.unattributed:
        detail += f"; {att.unattributed} decisions unattributed (a flow's shaping record is missing)"
    return Check("dropout_rate", ok, detail,
                 extra={**extra, "rate": k / n, "observed_rate": att.dropouts / att.decisions,
                        "ci": [lo, hi], "method": method})


def check_timing(v: LogView, att: Attribution, d: int, h: float, time_scale: float,
                 max_software_late: float, hop_allowance_s: float = 0.0) -> Check:
    lead = hop_allowance_s / time_scale  # model seconds the shaper released each copy early
    errs = np.array([a['t_applied'] - a['t_deadline'] for a in v.applies.values()], dtype=float)
    bad: list[dict[str, Any]] = []
    for a in v.applies.values():
        if a['t_applied'] < a['t_deadline'] - 1e-9 * max(1.0, h):
            bad.append(_name(TOPIC_APPLY, a,
                             f"applied at {a['t_applied']:.9g}, before its deadline {a['t_deadline']:.9g}"))
        elif a['t_applied'] - a['t_deadline'] > 0.5 * h:
            late = a['t_applied'] - a['t_deadline']
            bad.append(_name(TOPIC_APPLY, a, f"applied {late * time_scale:.3g} s wall ({late:.3g} model s) "
                                             "after its deadline (more than half a period)"))
    for k, e in sorted(missing_applies(v).items()):
        bad.append({"topic": TOPIC_EVENT, "k": k, "seq": e.seq,
                    "why": f"the decision of k={k} reached the plant after the next sample: it held zero"})
    late_sw = att.software_late
    frac = len(late_sw) / att.due if att.due else 0.0
    stats_ = {}
    wall_us = np.abs(errs) * time_scale * 1e6
    if errs.size:
        stats_ = {"apply_error_wall_us_median": float(np.median(wall_us)),
                  "apply_error_wall_us_p99": float(np.percentile(wall_us, 99)),
                  "apply_error_wall_us_max": float(wall_us.max())}
    # software before the network: the command leaves t_send - kh after the sample it answers
    lag = np.array([c['t_send'] - k * h for k, c in v.commands.items()], dtype=float)
    if lag.size:
        lag_us = lag * time_scale * 1e6
        stats_.update(send_lag_wall_us_median=float(np.median(lag_us)),
                      send_lag_wall_us_p99=float(np.percentile(lag_us, 99)),
                      send_lag_wall_us_max=float(lag_us.max()))
    # the shaper's own error: its release against its schedule (t_out less the hop allowance, or the
    # copy's arrival if that came later)
    rel = np.array([r['t_release'] - max(r['t_out'] - lead, r['t_recv']) for recs in v.shaped.values()
                    for r in recs.values() if r.get('t_release') is not None and r.get('t_recv') is not None],
                   dtype=float)
    if rel.size:
        rel_us = np.abs(rel) * time_scale * 1e6
        stats_.update(release_error_wall_us_median=float(np.median(rel_us)),
                      release_error_wall_us_p99=float(np.percentile(rel_us, 99)))
    ok = not bad and frac <= max_software_late
    med, p99 = stats_.get("apply_error_wall_us_median", 0.0), stats_.get("apply_error_wall_us_p99", 0.0)
    stages = ", ".join(f"{n} {s}" for s, n in sorted(att.stages.items(), key=lambda kv: -kv[1]))
    detail = (f"apply-time error |t_applied - t_deadline| median {med:.1f} us, "
              f"p99 {p99:.1f} us wall; {len(late_sw)} of {att.due} copies due by their draw "
              f"arrived late through software ({frac:.2%}, limit {max_software_late:.2%})"
              + (f" [{stages}]" if stages else "")
              + (f"; commands left {stats_['send_lag_wall_us_median']:.0f} us (median), "
                 f"{stats_['send_lag_wall_us_max']:.0f} us (max) wall after their sample"
                 if "send_lag_wall_us_max" in stats_ else ""))
    return Check("timing", ok, detail, bad + (late_sw if frac > max_software_late else []),
                 {**stats_, "software_late": len(late_sw), "software_late_fraction": frac,
                  "due_by_draw": att.due, "software_late_by_stage": dict(att.stages),
                  "software_early": att.software_early})


def stability_trend(sq: np.ndarray) -> dict[str, Any]:
    """Theil-Sen slope of log |x_k|^2 against k with its 99 % interval (robust to outliers)."""
    k = np.arange(sq.size, dtype=float)
    finite = np.isfinite(sq) & (sq > 0)
    if finite.sum() < MIN_TREND_STATES:
        return {"verdict": "inconclusive", "why": f"only {int(finite.sum())} usable states "
                f"(< {MIN_TREND_STATES})"}
    y, kk = np.log(sq[finite]), k[finite]
    if y.size > TREND_POINTS:  # Theil-Sen is O(n^2) in pairs: an even subsample keeps the trend
        pick = np.linspace(0, y.size - 1, TREND_POINTS).round().astype(int)
        y, kk = y[pick], kk[pick]
    slope, _, lo, hi = stats.theilslopes(y, kk, alpha=0.99)
    verdict = "decaying" if hi < 0 else "growing" if lo > 0 else "inconclusive"
    return {"verdict": verdict, "slope_per_step": float(slope), "slope_ci": [float(lo), float(hi)],
            "growth_factor_per_step": float(math.exp(slope))}


#: What the theory's verdict means when the dropouts are not i.i.d.
NOT_IID_NOTE = ("the flows are correlated, bursty or replayed from a trace: p is the marginal dropout "
                "rate, while p_max, the mean-square radius and the exact cost J assume i.i.d. dropouts "
                "(Theorem 1), so they do not decide stability or cost here")


def check_stability(v: LogView, p: float, p_max: float, radius: float | None, iid: bool = True) -> Check:
    ks = sorted(v.states)
    xs = np.array([v.states[k]['x'] for k in ks], dtype=float).reshape(len(ks), -1 if ks else 1)
    sq = np.einsum("ij,ij->i", xs, xs)  # (no states: a log cut before the first, say nothing)
    trend = stability_trend(sq)
    theory = "stabilizable" if p < p_max else "not stabilizable"
    ok = True
    verdict = trend["verdict"]
    note = ""
    if not iid:
        note = NOT_IID_NOTE
    elif radius is not None and radius < 1 and verdict == "growing":
        ok = False
        note = "the loop is mean-square stable with the logged gain, yet |x_k|^2 grows"
    elif radius is not None and radius >= 1 and verdict == "decaying":
        note = ("one sample path may decay although E|x_k|^2 diverges (mean-square instability does not "
                "force every path to grow)")
    elif verdict == "inconclusive":
        note = trend.get("why", "no clear trend either way")
    gain_txt = "" if radius is None else f", logged gain's loop radius {radius:.4f}"
    detail = (f"theory: p = {p:.4f} vs p_max = {p_max:.4f} -> {theory}{gain_txt}; observed |x_k|^2 over "
              f"{sq.size} states: {verdict}"
              + (f" (x{trend['growth_factor_per_step']:.3f} per step)"
                 if "growth_factor_per_step" in trend else "")
              + (f"; {note}" if note else ""))
    return Check("stability", ok, detail, extra={"theory": theory, "observed": verdict, "trend": trend,
                                                 "loop_radius": radius, "iid_dropouts": iid})


def _first_missing_k(keys, upto: int, limit: int, first: int = 0) -> list[int]:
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


def check_completeness(run, v: LogView, mid_run: str | None = None, cut_end: bool = False,
                       cut: Cut | None = None) -> Check:
    """No record missing: no gap in any stream's sequence numbers, no ``k`` missing. ``mid_run``: why
    the log begins with the run in progress (:func:`begins_mid_run`), so each stream counts from its
    first record.
    ``cut_end``: the log is a window cut before the run's end, where a shaper still held copies;
    it writes a copy's record when the copy leaves, so only the copies that reached the actuator
    in the window must have theirs (the sequence numbers show that no earlier record is missing).
    ``cut``: the log ends before its run did (:func:`find_cut`), which fails this check first, with
    where; ``v`` is then the part before the cut (:func:`until_the_cut`), judged as usual."""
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
        return _first_missing_k(keys, upto, 6, first)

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
        problems.append(f"{len(v.duplicates)} duplicate records, first {_fmt_record(v.duplicates[0])}")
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


# --------------------------------------------------------------------------- the cost (information)


def realised_cost(v: LogView, setup, d: int, q: int, mid_run: str | None = None) -> dict[str, Any]:
    """The quadratic cost this run incurred, ``J_N = sum_{k<N} x_k'Q x_k + v_k'R v_k`` from
    ``/plant/state`` and the inputs the plant held (``/actuator/apply``, as :func:`applied_inputs`),
    set beside the exact expectation ``E J_N`` of the loop the log names
    (:meth:`controller.design.loop_design.LoopDesign.cost`). ``N`` is the last state's ``k`` (or the
    first missing one). Information only: one run's ``J`` is one draw of a heavy-tailed quantity, so
    the only bound stated is Markov's, ``P(J_N >= j) <= E J_N / j`` (``J >= 0``), which holds for any
    distribution. ``mid_run``: why the log begins with the run in progress (no cost then)."""
    from controller.design.cost import path_cost

    out: dict[str, Any] = {"name": "cost", "information": True, "horizon": None, "J": None,
                           "J_per_step": None, "J_exact": None, "J_exact_per_step": None,
                           "loop_radius": None, "markov_bound": None, "note": ""}
    if mid_run is not None:
        out["note"] = f"{mid_run}: the states from k = 0 are not in the log"
        return out
    if 0 not in v.states:
        out["note"] = "no state x_0 in the log"
        return out
    last = max(v.states)
    gap = _first_missing_k(v.states, last + 1, 1)
    horizon = gap[0] if gap else last
    if horizon < 1:
        out["note"] = "fewer than two states: no period to weigh"
        return out
    held = applied_inputs(v, d, q)
    ks = range(horizon)
    xs = np.array([v.states[k]["x"] for k in ks], dtype=float)
    vs = np.array([held[k] for k in ks], dtype=float)
    J = path_cost(xs, vs, setup.Q, setup.R)
    notes = []
    if gap:
        notes.append(f"state k={gap[0]} is missing: the cost runs over k < {horizon}")
    unknown = [k for k in ks if k >= d and (k - d) not in v.applies]
    if unknown:
        notes.append(f"{len(unknown)} period(s) without their apply record (first k={unknown[0]}): "
                     "counted as zero input")
    out.update(horizon=horizon, J=J, J_per_step=J / horizon)
    if setup.K is None:
        notes.append("no gain: no exact expectation")
    else:
        try:
            exact = setup.cost(horizon)
        except (ValueError, TypeError) as exc:
            notes.append(f"no exact expectation ({exc})")
        else:
            out.update(J_exact=exact.total, J_exact_per_step=exact.per_step, loop_radius=exact.loop_radius)
            if math.isfinite(exact.total) and J > 0:
                out["markov_bound"] = min(1.0, exact.total / J)
    out["note"] = "; ".join(notes)
    return out


def cost_line(c: dict[str, Any]) -> str:
    """The text report's line for :func:`realised_cost`."""
    if c["J"] is None:
        return f"cost (information, not a check): not computed: {c['note']}"
    n = c["horizon"]
    line = (f"cost (information, not a check): this run's J_{n} = {c['J']:.6g} "
            f"({c['J_per_step']:.6g} per step)")
    if c["J_exact"] is not None:
        line += f"; exact E J_{n} = {c['J_exact']:.6g} ({c['J_exact_per_step']:.6g} per step)"
    if c["markov_bound"] is not None and c["markov_bound"] < 1:
        line += f"; P(J_{n} >= this run's) <= {c['markov_bound']:.3g} (Markov)"
    return line + (f" [{c['note']}]" if c["note"] else "")


# --------------------------------------------------------------------------- driver


def check_run(run, max_software_late: float = 0.02) -> list[Check]:
    """Every check on a read :class:`sdnloop.log.RunLog`."""
    return judge_run(run, max_software_late)[0]


def judge_run(run, max_software_late: float = 0.02) -> tuple[list[Check], dict[str, Any]]:
    """Every check on a read :class:`sdnloop.log.RunLog`, and the run's cost (:func:`realised_cost`)."""
    from controller.design.loop_design import design_of_run

    scenario = run.scenario()
    setup = design_of_run(run)  # the gain the run used, as its log names it
    opts = run.meta.options if run.meta is not None else {}
    safe_input = opts.get("safe_input")
    hop_allowance = 0.0
    for e in run.records(TOPIC_EVENT):  # live services announce their settings when they start
        source, data = event_detail(e)
        if safe_input is None and e.kind == "started" and source == "actuator":
            safe_input = data.get("safe_input")
        if e.kind == "started" and source.startswith("pathsim"):  # logs before it was recorded: none
            hop_allowance = float(data.get("hop_allowance_s", 0.0))
    try:
        radius = setup.loop_radius() if setup.K is not None else None
    except (ValueError, TypeError):
        radius = None
    why = begins_mid_run(opts)
    v = arrange(run)
    if why is not None:
        v = since_every_stream_began(v, setup.h)
    cut = find_cut(run, setup.h, setup.d, v)
    cost_view = v
    if cut is not None:  # the rules judge what the log holds whole; the cut itself is completeness's
        v = until_the_cut(v, cut)
        # the cost over the periods whose input is known: x_k for k <= k_last + d + 1
        cost_view = replace(v, states={k: x for k, x in v.states.items() if k <= cut.k_last + setup.d + 1})
    att = attribute(v, setup.d, setup.h, scenario.m)
    time_scale = run.meta.time_scale if run.meta is not None else 1.0
    cost = realised_cost(cost_view, setup, setup.d, scenario.q, mid_run=why)
    if cut is not None:
        cost["note"] = "; ".join(filter(None, [cost["note"], f"the log is cut at t = {cut.end_t:.6g}"]))
    if safe_input is not None and any(x != 0 for x in safe_input):
        cost["note"] = "; ".join(filter(None, [cost["note"], "the watchdog's safe input is not zero: the "
                                               "exact expectation assumes zero input on a dropout"]))
    rules = [
        check_deadline_rule(v, setup.d, setup.h, scenario.q, safe_input),
        check_model(v, setup.A_h, setup.B_h, setup.d, setup.h, setup.noise_std),
        check_delays(v, setup.dists, processes=setup.processes, cut=cut is not None),
        check_dropout(att, setup.p, tau=dependence_time(setup.processes, setup.d * setup.h)),
        check_timing(v, att, setup.d, setup.h, time_scale, max_software_late, hop_allowance),
        check_stability(v, setup.p, setup.p_max, radius,
                        iid=all(getattr(pr, "iid", True) for pr in setup.processes)),
    ]
    completeness = check_completeness(run, v, mid_run=why, cut_end=cut_before_end(opts), cut=cut)
    if cut is None:
        return [*rules, completeness], cost
    for c in rules:  # each says how far it judged
        c.detail += cut.note()
    return [completeness, *rules], cost  # the cut is what is wrong with this log: it comes first


def configure_check(parser) -> None:
    parser.add_argument("log", metavar="LOG.mcap", help="a run log")
    parser.add_argument("--max-software-late", type=float, default=0.02, metavar="FRACTION",
                        help="largest tolerated fraction of on-time copies made late by software (0.02)")
    parser.add_argument("--recovered", action="store_true",
                        help="accept a log whose writer was killed (read its completed chunks)")


def run_check(args) -> Result:
    from sdnloop.log.reader import read_run

    if not 0 <= args.max_software_late <= 1:
        raise LogError(f"--max-software-late: expected a fraction in [0, 1], got {args.max_software_late}")
    run = read_run(args.log, allow_incomplete=args.recovered)
    checks, cost = judge_run(run, args.max_software_late)
    ok = all(c.ok for c in checks)
    payload = {"ok": ok, "log": str(args.log), "checks": [c.as_dict() for c in checks], "cost": cost}
    return Result(payload=jsonable(payload), text=table(checks, ok) + "\n" + cost_line(cost),
                  code=0 if ok else 1)


def table(checks: list[Check], ok: bool) -> str:
    width = max(len(c.name) for c in checks)
    lines = [f"{'check':<{width}}  result  detail", f"{'-' * width}  ------  {'-' * 60}"]
    for c in checks:
        lines.append(f"{c.name:<{width}}  {'pass' if c.ok else 'FAIL':<6}  {c.detail}")
        if not c.ok:
            for r in c.records[:5]:
                lines.append(f"{'':<{width}}          - {_fmt_record(r)}")
    lines.append("")
    lines.append("all checks pass" if ok else f"{sum(not c.ok for c in checks)} check(s) FAILED")
    return "\n".join(lines)
