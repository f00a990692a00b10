"""The checks' own KS, binomial and Theil-Sen tests (:mod:`sdnloop.check.significance`) against
``scipy.stats`` on many inputs and the edge cases: the same numbers to 1e-12 (relative), every branch
of the Kolmogorov distribution included (Ruben-Gambino, Durbin's matrix, Pomeranz, Pelz-Good, the
one-sided tail), and the verdicts they lead to unchanged.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from sdnloop.check.significance import binom_pvalue, kolmogorov_sf, ks_test, theil_sen
from sdnloop.distributions import parse_delay

REL = 1e-12


def close(a: float, b: float) -> bool:
    return bool(a == b or abs(a - b) <= REL * max(abs(a), abs(b)) or (np.isnan(a) and np.isnan(b)))


@pytest.mark.parametrize("n", [1, 2, 3, 5, 10, 37, 100, 140, 141, 500, 2_000, 14_285, 100_001])
def test_kolmogorov_sf_is_scipys_kstwo_on_every_range(n):
    # x from below 1/2n (sf 1) through 1/n, the small-n*x^2 and large-n*x^2 ranges, to 1 and past it
    xs = np.concatenate([[-0.1, 0.0, 0.25 / n, 0.5 / n, 0.75 / n, 1.0 / n, 1.5 / n],
                         np.sqrt(np.geomspace(0.05, 400.0, 40) / n),
                         [0.3, 0.5, 0.7, 1 - 1 / n, 0.999, 1.0, 1.2]])
    for x in xs:
        x = float(x)
        if not np.isfinite(x) or (x > 1.0 and n == 1):
            continue
        ours, theirs = kolmogorov_sf(n, x), float(stats.kstwo.sf(x, n))
        assert close(ours, theirs), (n, x, ours, theirs)


@pytest.mark.parametrize("spec", ["exp:rate=0.5", "lognormal:mu=0,sigma=0.5", "uniform:low=0.1,high=3"])
@pytest.mark.parametrize("n", [5, 6, 20, 139, 141, 1_000, 14_285])
def test_ks_test_is_scipys_kstest(spec, n):
    dist = parse_delay(spec)
    rng = np.random.default_rng(n)
    for sample in (rng.exponential(2.0, n), rng.uniform(0.0, 4.0, n), np.round(rng.exponential(2.0, n), 1)):
        d, p = ks_test(sample, dist.delivered_cdf)
        res = stats.kstest(sample, lambda t: dist.delivered_cdf(t))
        assert close(d, float(res.statistic)) and close(p, float(res.pvalue)), (spec, n, d, p, res)


@pytest.mark.parametrize("p", [0.0, 1e-4, 0.01, 0.05, 0.1353, 0.3, 0.5, 0.7, 0.99, 1.0])
def test_binom_pvalue_is_scipys_binomtest(p):
    for n in (1, 2, 3, 7, 20, 101, 1_000, 14_285):
        ks = sorted({0, 1, n // 3, int(p * n), int(p * n) + 1, n // 2, n - 1, n} & set(range(n + 1)))
        for k in ks:
            ours, theirs = binom_pvalue(k, n, p), stats.binomtest(k, n, p).pvalue
            assert close(ours, theirs), (k, n, p, ours, theirs)


def test_binom_pvalue_refuses_what_binomtest_refuses():
    for k, n, p in ((3, 2, 0.5), (-1, 2, 0.5), (1, 0, 0.5), (1, 2, 1.5)):
        with pytest.raises(ValueError):
            binom_pvalue(k, n, p)
        with pytest.raises(ValueError):
            stats.binomtest(k, n, p)


# two points whose x tie leave no slope: both warn (no slopes, a NaN interval) and agree on NaN
@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.parametrize("alpha", [0.95, 0.99, 0.01])
@pytest.mark.parametrize("n", [2, 3, 30, 101, 500])
def test_theil_sen_is_scipys_theilslopes(alpha, n):
    rng = np.random.default_rng(n)
    x = np.arange(n, dtype=float)
    for y in (-0.2 * x + rng.normal(0, 1, n), np.round(rng.normal(0, 1, n), 1), np.ones(n),
              np.log(0.9 ** (2 * x) + 1e-3)):
        for xx in (x, np.round(x / 3)):  # ties in x too
            ours = theil_sen(y, xx, alpha=alpha)
            theirs = stats.theilslopes(y, xx, alpha=alpha)
            assert all(close(a, float(b)) for a, b in zip(ours, theirs, strict=True)), (n, ours, theirs)
