"""Stability (Lemma 2, Theorem 1): the theory's verdict ``p < p_max`` set against the observed trend of
``|x_k|^2``, a Theil-Sen slope of ``log |x_k|^2`` against ``k`` with its 99 % interval. The check fails
only when the loop is mean-square stable with the logged gain (radius < 1) and ``|x_k|^2`` grows;
with dropouts that are not i.i.d. the theory does not decide (:data:`NOT_IID_NOTE`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sdnloop.check.verdict import Check
from sdnloop.check.view import LogView
from sdnloop.impairments import NOT_IID_NOTE

MIN_TREND_STATES = 30  # fewer states than this: the stability trend is "inconclusive"
TREND_POINTS = 500  # states used by the trend estimate (evenly spaced) on long runs


def stability_trend(sq: np.ndarray) -> dict[str, Any]:
    """Theil-Sen slope of log |x_k|^2 against k with its 99 % interval (robust to outliers)."""
    from sdnloop.check.significance import theil_sen

    k = np.arange(sq.size, dtype=float)
    finite = np.isfinite(sq) & (sq > 0)
    if finite.sum() < MIN_TREND_STATES:
        return {"verdict": "inconclusive", "why": f"only {int(finite.sum())} usable states "
                f"(< {MIN_TREND_STATES})"}
    y, kk = np.log(sq[finite]), k[finite]
    if y.size > TREND_POINTS:  # Theil-Sen is O(n^2) in pairs: an even subsample keeps the trend
        pick = np.linspace(0, y.size - 1, TREND_POINTS).round().astype(int)
        y, kk = y[pick], kk[pick]
    slope, _, lo, hi = theil_sen(y, kk, alpha=0.99)
    verdict = "decaying" if hi < 0 else "growing" if lo > 0 else "inconclusive"
    return {"verdict": verdict, "slope_per_step": float(slope), "slope_ci": [float(lo), float(hi)],
            "growth_factor_per_step": float(math.exp(slope))}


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
