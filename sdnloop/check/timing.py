"""Timing: how precisely the deadlines were kept. Every decision is applied within half a period of
its deadline, never before it, ``0 <= t_applied - t_deadline <= h / 2``; none reaches the plant after
its next sample (an ``apply_missing`` event); and at most ``max_software_late`` of the copies due by
their draw arrive late through software (:class:`~sdnloop.check.attribution.Attribution`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sdnloop.check.attribution import Attribution
from sdnloop.check.deadline_rule import missing_applies
from sdnloop.check.verdict import Check, named
from sdnloop.check.view import LogView
from sdnloop.log.contract import TOPIC_APPLY, TOPIC_EVENT


def check_timing(v: LogView, att: Attribution, d: int, h: float, time_scale: float,
                 max_software_late: float, hop_allowance_s: float = 0.0) -> Check:
    lead = hop_allowance_s / time_scale  # model seconds the shaper released each copy early
    errs = np.array([a['t_applied'] - a['t_deadline'] for a in v.applies.values()], dtype=float)
    bad: list[dict[str, Any]] = []
    for a in v.applies.values():
        if a['t_applied'] < a['t_deadline'] - 1e-9 * max(1.0, h):
            bad.append(named(TOPIC_APPLY, a,
                             f"applied at {a['t_applied']:.9g}, before its deadline {a['t_deadline']:.9g}"))
        elif a['t_applied'] - a['t_deadline'] > 0.5 * h:
            late = a['t_applied'] - a['t_deadline']
            bad.append(named(TOPIC_APPLY, a, f"applied {late * time_scale:.3g} s wall ({late:.3g} model s) "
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
