"""Delays (Section II): the copy delays on flow ``i`` follow its law ``F_i``. Per flow, a
Kolmogorov-Smirnov test of the delivered delays against the delivered law ``G_i`` and a binomial
test of the lost copies against the loss rate, each at level ``ALPHA / (2 m)`` (Bonferroni over
``m`` flows); a flow replayed from a trace must carry the trace's delay for each ``k``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sdnloop.check.verdict import ALPHA, Check, named
from sdnloop.check.view import LogView


def check_delays(v: LogView, dists, alpha: float = ALPHA, processes: list | None = None,
                 cut: bool = False) -> Check:
    """Each flow's recorded delays against its law G_i (Kolmogorov-Smirnov) and its losses against
    its loss rate (binomial). For a correlated or bursty flow the tests use every ``lag``-th copy
    only (:meth:`sdnloop.impairments.FlowProcess.lag`), so that the copies they see are as good as
    independent, as both tests assume. ``cut``: the log is cut (:class:`~sdnloop.check.cut.Cut`), so
    a flow without copies before the cut is inconclusive, not a failure."""
    from sdnloop.check.significance import binom_pvalue, ks_test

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
                bad.append(named(f"/flow/{i}/shaped", r, f"t_out={r['t_out']} != t_in + delay"))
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
            bad += [named(f"/flow/{i}/shaped", r, f"delay {r['delay']} != the trace's {trace.at(r['k'])}")
                    for r in wrong[:5]]
            info.update(test="replay of the trace", mismatches=len(wrong), ok=not wrong)
            parts.append(f"flow {i} (trace of {len(trace)}): {len(all_recs)} copies, "
                         f"{len(wrong)} off the trace")
            ok &= not wrong
            per_flow.append(info)
            continue
        # lost copies: binomial test against the configured loss probability
        p_loss = binom_pvalue(lost, len(recs), dist.loss) if len(recs) else 1.0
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
                ks_statistic, ks_pvalue = ks_test(delivered, dist.delivered_cdf)
                info["test"] = "kolmogorov-smirnov"
                info["ks_statistic"], info["ks_pvalue"] = ks_statistic, ks_pvalue
                flow_ok &= ks_pvalue >= level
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
