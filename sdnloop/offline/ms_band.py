"""The band of the Monte Carlo mean of ``|x_k|^2`` at every k, and where it can be trusted.

``|x_k|^2`` of ``x_{k+1} = A_h x_k + gamma_{k-d} B_h u_{k-d}`` is heavy tailed at late k: its mean
is carried by the rare runs with long dropout bursts, so the normal band ``mean +- z s / sqrt(n)``
undercovers (on the paper's example at 20 000 runs its "99 %" band held the exact ``E|x_k|^2`` in
4 of 30 seeds at k = 60). The band here is the one the cost ``J`` uses
(:mod:`sdnloop.offline.cost_interval`): the **studentized bootstrap** (bootstrap-t) of the mean, at
each k, every resample taking the same runs at every k; and it is **trusted** at k only where the
runs' sample variance of ``|x_k|^2`` is at least half the exact one, ``Var|x_k|^2 = E|x_k|^4 -
(E|x_k|^2)^2`` (:func:`controller.design.cost.square_norm_spread`): a sample showing less has
missed the runs that carry the mean, and no interval from it can be believed. Where the exact
spread is not computed (augmented state over 12 entries) no k is trusted. The coverage of both
rules against the exact second moment is measured by ``python -m bench.band_coverage``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from sdnloop.offline.cost_interval import RESAMPLES, bootstrap_t_bounds, studentized_columns, verdict

METHOD = "studentized bootstrap (bootstrap-t) per k, trusted where the runs' spread is >= 1/2 the exact"
#: The band's bootstrap is seeded by ``(seed, BAND_STREAM)``: apart from the runs' and the cost's.
BAND_STREAM = 2


@dataclass(frozen=True)
class SquareBand:
    """``[lo_k, hi_k]`` for ``E|x_k|^2`` at ``confidence`` (each k on its own), with the verdict per k."""

    lo: np.ndarray
    hi: np.ndarray
    trusted: list[bool]
    why: list[str]
    confidence: float
    resamples: int
    seed: int

    def as_dict(self) -> dict[str, Any]:
        return {"method": METHOD, "confidence": self.confidence, "resamples": self.resamples,
                "seed": self.seed, "trusted_steps": int(sum(self.trusted)), "steps": len(self.trusted)}


def square_band(sq: np.ndarray, confidence: float, seed: int, exact_sd: np.ndarray | None,
                resamples: int = RESAMPLES) -> SquareBand:
    """The band from per-run ``|x_k|^2`` (``runs x (steps + 1)``), judged against the exact
    ``sd(|x_k|^2)`` per k (None: not known, nothing trusted)."""
    x = np.asarray(sq, dtype=float)
    runs, width = x.shape
    lo = np.full(width, -math.inf)
    hi = np.full(width, math.inf)
    trusted = [False] * width
    why = ["fewer than two runs: no band"] * width
    if runs < 2:
        return SquareBand(lo, hi, trusted, why, confidence, resamples, seed)
    finite = np.all(np.isfinite(x), axis=0)
    cols = np.nonzero(finite)[0]
    with np.errstate(over="ignore", invalid="ignore"):
        mean = x.mean(axis=0)
        sd = x.std(axis=0, ddof=1)
    if cols.size:
        t = studentized_columns(x[:, cols], np.random.default_rng([seed, BAND_STREAM]), resamples)
        for j, k in enumerate(cols.tolist()):
            lo[k], hi[k] = bootstrap_t_bounds(t[:, j], float(mean[k]), float(sd[k]) / math.sqrt(runs),
                                              confidence)
            lo[k] = max(lo[k], 0.0)  # a mean of squares
            if sd[k] <= 1e-12 * abs(mean[k]):  # rounding only (the cores engine's k <= d): a point
                lo[k] = hi[k] = mean[k]
    for k in range(width):
        if not finite[k]:
            why[k] = "some runs overflowed: no band"
            continue
        ex = None if exact_sd is None else float(exact_sd[k])
        trusted[k], why[k] = verdict(float(sd[k]), ex, float(mean[k]), "|x_k|^2")
    return SquareBand(lo, hi, trusted, why, confidence, resamples, seed)
