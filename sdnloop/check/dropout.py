"""Dropout rate (proof of Theorem 1): the network's dropouts happen at rate::

    p = prod_i (1 - F_i(dh))

tested with a Clopper-Pearson interval at confidence ``1 - ALPHA`` on the network's own dropouts
(no copy due by its draw, :mod:`sdnloop.check.attribution`); software's dropouts are counted apart.
For correlated or bursty flows the interval is on the effective counts ``k / tau`` of ``n / tau``
(:func:`dropout_interval`).
"""

from __future__ import annotations

import math

from scipy import special

from sdnloop.check.attribution import Attribution
from sdnloop.check.verdict import ALPHA, Check
from sdnloop.impairments import MIN_TRACE_FOR_DEPENDENCE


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
