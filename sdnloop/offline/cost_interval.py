"""A confidence interval for the mean quadratic cost ``E J_N`` from ``n`` independent runs, and when
to trust it.

``J_N = sum_{k<N} x_k'Q x_k + v_k'R v_k`` (:mod:`controller.design.cost`) is heavy tailed: its mean
is carried by rare runs with long dropout bursts (for the paper's example ``P(J > t)`` falls like a
power of ``t`` between 2 and 3: finite variance, infinite third moment), or by rare dropouts in an
otherwise deterministic transient. A sample that has not met them is narrow and low, so a normal
interval undercovers, and so does every interval built from the sample alone, when the sample
misses the tail. The method here is the **studentized bootstrap** (bootstrap-t: the quantiles of
``(mean* - mean) / se*`` over resamples replace the normal ones, which corrects for the skew), the
best of those compared in ``docs/paper-notes.md`` ("The quadratic cost J"); and an interval is
**trusted** only when the sample's spread is at least half the exact one (``s^2 >= Var J_N / 2``,
the exact variance from :func:`controller.design.cost.loop_cost`): a sample that shows less than
that has missed the runs that carry the mean. That rule's conditional coverage was measured across
seeds against the exact ``E J_N`` (``python -m bench.cost_coverage``; figures in the docs).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

METHOD = "studentized bootstrap (bootstrap-t)"
#: Resamples per interval: about 10 in each tail at 99 % confidence.
RESAMPLES = 2000
#: Trusted only if the sample variance is at least this share of the exact one.
SPREAD_SHARE = 0.5
#: The bootstrap's generator is seeded by ``(seed, BOOTSTRAP_STREAM)``: apart from the runs' own.
BOOTSTRAP_STREAM = 1
#: Index draws per chunk of resamples (bounds the memory of one chunk to about 64 MB).
_CHUNK_DRAWS = 8_000_000


@dataclass(frozen=True)
class CostInterval:
    """The mean of ``J`` over ``runs`` runs and its interval at ``confidence``, with the verdict on
    whether the interval can be trusted and why."""

    runs: int
    mean: float
    sd: float  # sample standard deviation over runs
    lo: float
    hi: float
    confidence: float
    trusted: bool
    why: str
    method: str = METHOD
    resamples: int = RESAMPLES
    seed: int | None = None

    def as_dict(self, horizon: int | None = None) -> dict[str, Any]:
        out: dict[str, Any] = {"runs": self.runs, "mean": self.mean, "sd": self.sd, "ci": [self.lo, self.hi],
                               "confidence": self.confidence, "method": self.method,
                               "resamples": self.resamples, "seed": self.seed, "trusted": self.trusted,
                               "why": self.why}
        if horizon:
            out.update(mean_per_step=self.mean / horizon, ci_per_step=[self.lo / horizon, self.hi / horizon])
        return out


def studentized_resamples(samples: np.ndarray, rng: np.random.Generator,
                          resamples: int = RESAMPLES) -> np.ndarray:
    """``t* = (mean* - mean) / se*`` over ``resamples`` resamples of ``samples``, sorted. A resample
    with zero spread has ``t* = +-inf`` (0 when its mean equals the sample's)."""
    x = np.asarray(samples, dtype=float)
    n = x.size
    mean = float(x.mean())
    t = np.empty(resamples)
    chunk = max(1, min(resamples, _CHUNK_DRAWS // n))
    for start in range(0, resamples, chunk):
        b = min(chunk, resamples - start)
        draw = x[rng.integers(0, n, size=(b, n))]
        m = draw.mean(axis=1)
        s = draw.std(axis=1, ddof=1) / math.sqrt(n)
        diff = m - mean
        with np.errstate(divide="ignore", invalid="ignore"):
            t[start:start + b] = np.where(s > 0, diff / s, np.where(diff == 0, 0.0, np.sign(diff) * np.inf))
    t.sort()
    return t


def studentized_columns(samples: np.ndarray, rng: np.random.Generator,
                        resamples: int = RESAMPLES) -> np.ndarray:
    """:func:`studentized_resamples` for every column of ``samples`` (runs x columns) at once, each
    resample taking the same runs in every column (the runs are the independent units): the index
    draws become counts per run, so a resample's sums are one matrix product. Returns ``t*`` sorted
    per column, shape ``(resamples, columns)``."""
    x = np.asarray(samples, dtype=float)
    n = x.shape[0]
    mean = x.mean(axis=0)
    x2 = x * x
    t = np.empty((resamples, x.shape[1]))
    chunk = max(1, min(resamples, _CHUNK_DRAWS // n))
    for start in range(0, resamples, chunk):
        b = min(chunk, resamples - start)
        idx = rng.integers(0, n, size=(b, n))
        counts = np.bincount((idx + n * np.arange(b)[:, None]).ravel(), minlength=b * n).reshape(b, n)
        counts = counts.astype(float)
        m = counts @ x / n
        var = np.maximum((counts @ x2 - n * m * m) / (n - 1), 0.0)
        s = np.sqrt(var / n)
        diff = m - mean
        with np.errstate(divide="ignore", invalid="ignore"):
            t[start:start + b] = np.where(s > 0, diff / s, np.where(diff == 0, 0.0, np.sign(diff) * np.inf))
    t.sort(axis=0)
    return t


def bootstrap_t_bounds(t: np.ndarray, mean: float, se: float, confidence: float) -> tuple[float, float]:
    """``[mean - t*_(1-a/2) se, mean - t*_(a/2) se]`` from sorted ``t`` (order statistics), so a bound
    may be infinite: the sample then cannot bound it."""
    B = t.size
    alpha = 1.0 - confidence
    q_lo = float(t[min(B - 1, max(0, math.floor(alpha / 2 * B)))])
    q_hi = float(t[min(B - 1, max(0, math.ceil((1 - alpha / 2) * B) - 1))])
    if se == 0:
        return mean, mean
    lo, hi = mean - q_hi * se, mean - q_lo * se
    return (lo if math.isfinite(lo) else -math.inf), (hi if math.isfinite(hi) else math.inf)


def bootstrap_t(samples, confidence: float, rng: np.random.Generator,
                resamples: int = RESAMPLES) -> tuple[float, float]:
    """The studentized bootstrap interval for the mean of ``samples`` (finite, at least 2)."""
    x = np.asarray(samples, dtype=float)
    se = float(x.std(ddof=1)) / math.sqrt(x.size)
    return bootstrap_t_bounds(studentized_resamples(x, rng, resamples), float(x.mean()), se, confidence)


def cost_interval(samples, confidence: float, seed: int, exact_sd: float | None,
                  resamples: int = RESAMPLES) -> CostInterval:
    """The interval for ``E J`` from per-run costs ``samples`` (the bootstrap seeded by
    ``(seed, BOOTSTRAP_STREAM)``) and the verdict on it against the exact standard deviation
    ``exact_sd`` (None: not known)."""
    x = np.asarray(samples, dtype=float).ravel()
    n = x.size
    if not 0 < confidence < 1:
        raise ValueError(f"confidence: expected a number in (0, 1), got {confidence!r}")
    nan = math.nan
    if n < 2:
        return CostInterval(n, float(x.mean()) if n else nan, nan, -math.inf, math.inf, confidence, False,
                            "fewer than two runs: no interval", resamples=resamples, seed=seed)
    if not np.all(np.isfinite(x)):
        bad = int((~np.isfinite(x)).sum())
        return CostInterval(n, math.inf, nan, -math.inf, math.inf, confidence, False,
                            f"{bad} run(s) overflowed: no interval", resamples=resamples, seed=seed)
    mean, sd = float(x.mean()), float(x.std(ddof=1))
    lo, hi = bootstrap_t(x, confidence, np.random.default_rng([seed, BOOTSTRAP_STREAM]), resamples)
    trusted, why = verdict(sd, exact_sd, mean)
    return CostInterval(n, mean, sd, lo, hi, confidence, trusted, why, resamples=resamples, seed=seed)


def verdict(sd: float, exact_sd: float | None, mean: float, quantity: str = "J") -> tuple[bool, str]:
    """Whether an interval from runs with sample sd ``sd`` can be trusted, and why (see the module);
    ``quantity`` names what was sampled in the reason."""
    if exact_sd is None or not math.isfinite(exact_sd):
        return False, (f"the exact spread of {quantity} is not known here, so the sample cannot be judged: "
                       "do not trust the interval")
    if exact_sd <= 1e-12 * max(abs(mean), 1e-300):
        return True, (f"{quantity} has no spread (no dropout or noise reaches it): the interval is a point")
    if sd * sd >= SPREAD_SHARE * exact_sd * exact_sd:
        return True, (f"the runs' spread (sd {sd:.4g}) is at least {math.sqrt(SPREAD_SHARE):.3g} of the "
                      f"exact sd {exact_sd:.4g}: the sample has met the tail that carries the mean")
    return False, (f"the runs' spread (sd {sd:.4g}) is under {math.sqrt(SPREAD_SHARE):.3g} of the exact sd "
                   f"{exact_sd:.4g}: the sample has missed the rare runs that carry the mean, so the "
                   "interval is too narrow and too low; do not trust it (more runs)")
