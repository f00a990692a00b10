"""The band of the Monte Carlo mean of ``|x_k|^2`` at every k, and where it can be trusted.

``|x_k|^2`` of ``x_{k+1} = A_h x_k + gamma_{k-d} B_h u_{k-d}`` is heavy tailed at late k: its mean
is carried by the rare runs with long dropout bursts, so the normal band ``mean +- z s / sqrt(n)``
undercovers (on the paper's example at 20 000 runs its "99 %" band held the exact ``E|x_k|^2`` in
4 of 30 seeds at k = 60). The band here is the one the cost ``J`` uses
(:mod:`sdnloop.offline.cost_interval`): the **studentized bootstrap** (bootstrap-t) of the mean, at
each k, every resample taking the same runs at every k; where the runs agree to rounding (k <= d
without noise) the band is the point they agree on. It is **trusted** at k by the cost's rule
(:func:`sdnloop.offline.cost_interval.judge`): the band is finite, ordered and around the printed
mean, and the runs' sample variance of ``|x_k|^2`` is 1/2 to 2.5 times the exact one,
``Var|x_k|^2 = E|x_k|^4 - (E|x_k|^2)^2`` (:func:`controller.design.cost.square_norm_spread`): a
sample showing less has missed the runs that carry the mean, one showing more has met them more often
than they happen. Where the exact spread is not computed (augmented state over 12 entries) no k is
trusted. The coverage of the rule against the exact second moment is measured by
``python -m bench.band_coverage`` and ``tests/unit/test_interval_trust.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from sdnloop.offline.cost_interval import (
    RESAMPLES,
    bootstrap_t_bounds,
    column_mean_sd,
    is_point,
    judge,
    point_bounds,
    studentized_columns,
)

METHOD = ("studentized bootstrap (bootstrap-t) per k, trusted where finite, ordered, around the mean "
          "and the runs' variance is 1/2 to 2.5 times the exact")
#: The band's bootstrap is seeded by ``(seed, BAND_STREAM)``: apart from the runs' and the cost's.
BAND_STREAM = 2


@dataclass(frozen=True)
class SquareBand:
    """``[lo_k, hi_k]`` for ``E|x_k|^2`` at ``confidence`` (each k on its own), with the verdict per k:
    trusted, why, and the short reason where not ("" where trusted)."""

    lo: np.ndarray
    hi: np.ndarray
    trusted: list[bool]
    why: list[str]
    confidence: float
    resamples: int
    seed: int
    reasons: list[str] | None = None

    def as_dict(self) -> dict[str, Any]:
        return {"method": METHOD, "confidence": self.confidence, "resamples": self.resamples,
                "seed": self.seed, "trusted_steps": int(sum(self.trusted)), "steps": len(self.trusted)}

    def untrusted_reasons(self) -> list[str | None]:
        """Per k the short reason the band is not trusted, None where it is (JSON's null)."""
        reasons = self.reasons or [""] * len(self.trusted)
        return [None if ok else (r or "not trusted") for ok, r in zip(self.trusted, reasons, strict=True)]


def square_band(sq: np.ndarray, confidence: float, seed: int, exact_sd: np.ndarray | None,
                resamples: int = RESAMPLES, estimate: np.ndarray | None = None,
                unknown_why: str | None = None) -> SquareBand:
    """The band from per-run ``|x_k|^2`` (``runs x (steps + 1)``), judged against the exact
    ``sd(|x_k|^2)`` per k (None: not known, for the reason ``unknown_why`` when given; nothing
    trusted). ``estimate`` is the mean printed beside the band (default: the runs' own): the band is
    built and judged around it."""
    x = np.asarray(sq, dtype=float)
    runs, width = x.shape
    lo = np.full(width, -math.inf)
    hi = np.full(width, math.inf)
    trusted = [False] * width
    why = ["not trusted: fewer than two runs, no band"] * width
    reasons = ["fewer than two runs"] * width
    if runs < 2:
        return SquareBand(lo, hi, trusted, why, confidence, resamples, seed, reasons)
    finite = np.all(np.isfinite(x), axis=0)
    mean, sd = column_mean_sd(x)
    est = mean if estimate is None else np.asarray(estimate, dtype=float)
    point = [bool(finite[k]) and is_point(float(sd[k]), float(mean[k])) for k in range(width)]
    cols = np.array([k for k in range(width) if finite[k] and not point[k]], dtype=int)
    if cols.size:
        t = studentized_columns(x[:, cols], np.random.default_rng([seed, BAND_STREAM]), resamples)
        for j, k in enumerate(cols.tolist()):
            lo[k], hi[k] = bootstrap_t_bounds(t[:, j], float(est[k]), float(sd[k]) / math.sqrt(runs),
                                              confidence)
            lo[k] = max(lo[k], 0.0)  # a mean of squares
    for k in range(width):
        if not finite[k]:
            why[k], reasons[k] = "not trusted: some runs overflowed, no band", "runs overflowed"
            continue
        if point[k]:  # the runs agree to rounding (the first k): the point they agree on
            lo[k], hi[k] = point_bounds(x[:, k], float(est[k]))
        ex = None if exact_sd is None else float(exact_sd[k])
        v = judge(float(lo[k]), float(hi[k]), float(est[k]), float(sd[k]), ex, "|x_k|^2", unknown_why)
        trusted[k], why[k], reasons[k] = v.trusted, v.why, v.reason
    return SquareBand(lo, hi, trusted, why, confidence, resamples, seed, reasons)
