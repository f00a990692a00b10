"""A confidence interval for the mean quadratic cost ``E J_N`` from ``n`` independent runs, and when
to trust it.

``J_N = sum_{k<N} x_k'Q x_k + v_k'R v_k`` (:mod:`controller.design.cost`) is heavy tailed: its mean
is carried by rare runs with long dropout bursts (for the paper's example ``P(J > t)`` falls like a
power of ``t`` between 2 and 3: finite variance, infinite third moment), or by rare dropouts in an
otherwise deterministic transient. A sample that has not met them is narrow and low, so a normal
interval undercovers, and so does every interval built from the sample alone, when the sample
misses the tail. The method here is the **studentized bootstrap** (bootstrap-t: the quantiles of
``(mean* - mean) / se*`` over resamples replace the normal ones, which corrects for the skew), the
best of those compared in ``docs/paper-notes.md`` ("The quadratic cost J").

An interval is **trusted** only when

- it is one: both ends finite, in order, and around the estimate printed beside it (a bootstrap
  whose resamples hold none of the few runs that carry the mean has an infinite end: the sample
  cannot bound the mean, however its spread compares);
- and the sample's variance is near the exact one, ``Var J_N / 2 <= s^2 <= 2.5 Var J_N`` (the
  exact variance from :func:`controller.design.cost.loop_cost`): a sample that shows less has
  missed the runs that carry the mean (too narrow, too low), one that shows more has met them more
  often than they happen (too high: its lower end passes over the exact value). The ceiling is set
  by the rare-event law (n runs, each apart from the rest with probability lambda / n, as the vector
  plant's first dropouts): computed exactly over the count of such runs, the trusted intervals held
  the mean in 87 % of cases at lambda = 2 without a ceiling, 98.4 % at lambda = 3 with a ceiling of
  3, and at least 99.5 % with 2.5 for every lambda tried (1.3 to 13).

Each untrusted interval carries a short reason (:attr:`CostInterval.reason`, printed beside it) and
a longer why. The conditional coverage of the rule (the share of trusted intervals that hold the
exact value) was measured across seeds and set-ups against the exact ``E J_N``
(``tests/unit/test_interval_trust.py``, ``python -m bench.cost_coverage``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

METHOD = "studentized bootstrap (bootstrap-t)"
#: Resamples per interval: about 10 in each tail at 99 % confidence.
RESAMPLES = 2000
#: Trusted only if the sample variance is at least this share of the exact one ...
SPREAD_SHARE = 0.5
#: ... and at most this multiple of it (see the module for why 2.5).
SPREAD_CEILING = 2.5
#: Runs whose sd is at most this share of their mean agree to rounding: their interval is a point.
POINT_SHARE = 1e-9
#: Why correlated or bursty flows leave no exact spread to judge the runs by.
NOT_IID = ("not known for correlated or bursty dropouts (the recursions are for i.i.d. ones at the same "
           "marginal p)")
#: The bootstrap's generator is seeded by ``(seed, BOOTSTRAP_STREAM)``: apart from the runs' own.
BOOTSTRAP_STREAM = 1
#: Index draws per chunk of resamples (bounds the memory of one chunk to about 64 MB).
_CHUNK_DRAWS = 8_000_000
_EPS = float(np.finfo(float).eps)


class Verdict(NamedTuple):
    """Whether to trust an interval, why (a sentence), and the short reason when not ("" if trusted)."""

    trusted: bool
    why: str
    reason: str = ""


@dataclass(frozen=True)
class CostInterval:
    """The mean of ``J`` over ``runs`` runs and its interval at ``confidence``, with the verdict on
    whether the interval can be trusted, why, and (untrusted) the short reason."""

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
    reason: str = ""

    def as_dict(self, horizon: int | None = None) -> dict[str, Any]:
        out: dict[str, Any] = {"runs": self.runs, "mean": self.mean, "sd": self.sd, "ci": [self.lo, self.hi],
                               "confidence": self.confidence, "method": self.method,
                               "resamples": self.resamples, "seed": self.seed, "trusted": self.trusted,
                               "why": self.why, "untrusted_reason": self.reason or None}
        if horizon:
            out.update(mean_per_step=self.mean / horizon, ci_per_step=[self.lo / horizon, self.hi / horizon])
        return out


def studentized_resamples(samples: np.ndarray, rng: np.random.Generator,
                          resamples: int = RESAMPLES) -> np.ndarray:
    """``t* = (mean* - mean) / se*`` over ``resamples`` resamples of ``samples``, sorted. A resample
    with no spread (to rounding) has ``t* = +-inf`` (0 when its mean equals the sample's)."""
    x = np.asarray(samples, dtype=float).ravel()
    return studentized_columns(x[:, None], rng, resamples)[:, 0]


def column_mean_sd(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and sd (ddof 1) per column, taken about the first run: runs that agree to the last bit give
    that value and sd 0 exactly (a plain column mean of 10^5 equal values is off by ~1e-12 of itself)."""
    ref = x[0]
    with np.errstate(over="ignore", invalid="ignore"):
        dev = x - ref
        return ref + dev.mean(axis=0), dev.std(axis=0, ddof=1)


def studentized_columns(samples: np.ndarray, rng: np.random.Generator,
                        resamples: int = RESAMPLES) -> np.ndarray:
    """:func:`studentized_resamples` for every column of ``samples`` (runs x columns) at once, each
    resample taking the same runs in every column (the runs are the independent units): the index
    draws become counts per run, so a resample's sums are one matrix product. Returns ``t*`` sorted
    per column, shape ``(resamples, columns)``."""
    x = np.asarray(samples, dtype=float)
    n = x.shape[0]
    mean, _ = column_mean_sd(x)
    # centred first, so a resample's variance is not the difference of two large sums
    xc = x - mean
    x2 = xc * xc
    t = np.empty((resamples, x.shape[1]))
    chunk = max(1, min(resamples, _CHUNK_DRAWS // n))
    for start in range(0, resamples, chunk):
        b = min(chunk, resamples - start)
        idx = rng.integers(0, n, size=(b, n))
        counts = np.bincount((idx + n * np.arange(b)[:, None]).ravel(), minlength=b * n).reshape(b, n)
        counts = counts.astype(float)
        m = counts @ xc / n  # mean* - mean
        second = counts @ x2 / n
        var = (n * second - n * m * m) / (n - 1)
        # a variance within the rounding of its own sums is none: the resample's runs all agree, and
        # its t* is infinite (rounding noise would make it a huge finite number and the interval's
        # end a meaningless finite one)
        var = np.where(var <= 8 * (n + 2) * _EPS * second, 0.0, var)
        s = np.sqrt(var / n)
        with np.errstate(divide="ignore", invalid="ignore"):
            t[start:start + b] = np.where(s > 0, m / s, np.where(m == 0, 0.0, np.sign(m) * np.inf))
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


def is_point(sd: float, mean: float) -> bool:
    """The runs agree to rounding: no spread to bootstrap."""
    return sd <= POINT_SHARE * abs(mean)


def point_bounds(values: np.ndarray, estimate: float) -> tuple[float, float]:
    """The interval of runs that agree to rounding: from the least to the largest, the estimate
    included (its sum rounds apart from the runs' common value)."""
    return min(float(values.min()), estimate), max(float(values.max()), estimate)


def cost_interval(samples, confidence: float, seed: int, exact_sd: float | None,
                  resamples: int = RESAMPLES, unknown_why: str | None = None) -> CostInterval:
    """The interval for ``E J`` from per-run costs ``samples`` (the bootstrap seeded by
    ``(seed, BOOTSTRAP_STREAM)``) and the verdict on it against the exact standard deviation
    ``exact_sd`` (None: not known, for the reason ``unknown_why`` when given)."""
    x = np.asarray(samples, dtype=float).ravel()
    n = x.size
    if not 0 < confidence < 1:
        raise ValueError(f"confidence: expected a number in (0, 1), got {confidence!r}")
    nan = math.nan
    if n < 2:
        return CostInterval(n, float(x.mean()) if n else nan, nan, -math.inf, math.inf, confidence, False,
                            "not trusted: fewer than two runs, no interval", resamples=resamples, seed=seed,
                            reason="fewer than two runs")
    if not np.all(np.isfinite(x)):
        bad = int((~np.isfinite(x)).sum())
        return CostInterval(n, math.inf, nan, -math.inf, math.inf, confidence, False,
                            f"not trusted: {bad} run(s) overflowed, no interval", resamples=resamples,
                            seed=seed, reason="runs overflowed")
    m, s = column_mean_sd(x[:, None])
    mean, sd = float(m[0]), float(s[0])
    if is_point(sd, mean):
        lo, hi = point_bounds(x, mean)
    else:
        rng = np.random.default_rng([seed, BOOTSTRAP_STREAM])
        lo, hi = bootstrap_t_bounds(studentized_resamples(x, rng, resamples), mean, sd / math.sqrt(n),
                                    confidence)
    v = judge(lo, hi, mean, sd, exact_sd, "J", unknown_why)
    return CostInterval(n, mean, sd, lo, hi, confidence, v.trusted, v.why, resamples=resamples, seed=seed,
                        reason=v.reason)


def shape_reason(lo: float, hi: float, estimate: float) -> tuple[str, str] | None:
    """Why ``[lo, hi]`` is no interval around ``estimate`` (short reason, sentence), or None if it is:
    both ends finite, in order, the estimate between them."""
    if math.isnan(lo) or math.isnan(hi) or math.isnan(estimate):
        return "end not a number", "an end or the estimate is not a number"
    if not math.isfinite(lo) or not math.isfinite(hi):
        side = ("either side" if not (math.isfinite(lo) or math.isfinite(hi))
                else "below" if not math.isfinite(lo) else "above")
        short = {"either side": "both ends unbounded", "below": "lower end unbounded",
                 "above": "upper end unbounded"}[side]
        return short, (f"the bootstrap cannot bound the mean from {side}: too many resamples hold none of "
                       "the few runs that differ from the rest (more runs)")
    if lo > hi:
        return "ends out of order", f"its lower end {lo:.6g} is above its upper end {hi:.6g}"
    if not lo <= estimate <= hi:
        return "estimate outside", f"its estimate {estimate:.6g} is outside [{lo:.6g}, {hi:.6g}]"
    return None


def judge(lo: float, hi: float, estimate: float, sd: float, exact_sd: float | None,
          quantity: str = "J", unknown_why: str | None = None) -> Verdict:
    """The verdict on the interval ``[lo, hi]`` around ``estimate`` from runs of sample sd ``sd``: its
    shape and the runs' spread against the exact one (see the module); every reason that fails is given,
    the spread's first (the cause: more runs), then the shape's (what shows)."""
    spread = verdict(sd, exact_sd, estimate, quantity, unknown_why)
    bad = shape_reason(lo, hi, estimate)
    if bad is None:
        return spread
    if spread.trusted:
        return Verdict(False, f"not trusted: {bad[1]}", bad[0])
    return Verdict(False, f"{spread.why}; and {bad[1]}", f"{spread.reason}; {bad[0]}")


def verdict(sd: float, exact_sd: float | None, mean: float, quantity: str = "J",
            unknown_why: str | None = None) -> Verdict:
    """Whether an interval from runs with sample sd ``sd`` and mean ``mean`` can be trusted by their
    spread, and why (see the module); ``quantity`` names what was sampled in the reason, and
    ``unknown_why`` why there is no exact spread (None: it is simply not computed here)."""
    if exact_sd is None or not math.isfinite(exact_sd):
        return Verdict(False, f"not trusted: the exact spread of {quantity} is "
                       f"{unknown_why or 'not known here'}, so the sample cannot be judged",
                       "exact spread unknown")
    if exact_sd <= 1e-12 * max(abs(mean), 1e-300):
        if is_point(sd, mean):
            return Verdict(True, f"{quantity} has no spread (no dropout or noise reaches it): the interval "
                           "is a point")
        return Verdict(False, f"not trusted: the runs spread (sd {sd:.4g}) where the exact {quantity} has "
                       "none to its rounding, so the sample cannot be judged", "exact has no spread")
    low, high = math.sqrt(SPREAD_SHARE), math.sqrt(SPREAD_CEILING)
    ratio = sd / exact_sd
    if ratio < low:
        return Verdict(False, f"not trusted: the runs' spread (sd {sd:.4g}) is under {low:.3g} of the exact "
                       f"sd {exact_sd:.4g}: the sample has missed the rare runs that carry the mean, so the "
                       "interval is too narrow and too low (more runs)", "spread too small: tail missed")
    if ratio > high:
        return Verdict(False, f"not trusted: the runs' spread (sd {sd:.4g}) is over {high:.3g} times the "
                       f"exact sd {exact_sd:.4g}: the sample has met the rare runs that carry the mean more "
                       "often than they happen, so the interval is too high (more runs)",
                       "spread too large: tail over-sampled")
    return Verdict(True, f"the runs' spread (sd {sd:.4g}) is within {low:.3g} to {high:.3g} of the exact "
                   f"sd {exact_sd:.4g}: the sample has met the tail that carries the mean about as often as "
                   "it happens")
