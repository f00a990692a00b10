"""The simulator: vectorised Monte Carlo against the exact second moment, and against the cores.

Statistics: fixed seeds; bands are two-sided normal bands on the mean of |x_k|^2 over independent
runs, Bonferroni-corrected over the k they are compared at (family-wise confidence 99 %).
The horizon is kept short on purpose: |x_k|^2 is heavy tailed (for the stable example the fourth
moment grows ~1.57x per step faster than the square of the second), so the CLT band is only
trustworthy for the first few tens of steps at 1e5 runs (see docs/paper-notes.md).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy import stats

from controller.discretize import discretize
from controller.riccati import solve_dare
from controller.second_moment import mean_square
from pathsim.distributions import parse_delay
from sdnloop.offline.montecarlo import simulate_batch

STEPS = 15
FAMILY = 0.99
PER_K = 1 - (1 - FAMILY) / (STEPS + 1)  # Bonferroni over k = 0..STEPS


def _paper(rate: float):
    A_h, B_h = discretize(0.25, 1.0, 1.0)
    p_design = math.exp(-0.5 * 2 * 2)  # the gain of Fig. 3 is designed for r = 0.5 on both flows
    K = solve_dare(A_h, B_h, np.eye(1), np.eye(1), p_design, 2).K
    dists = [parse_delay(f"exp:rate={rate}")] * 2
    return A_h, B_h, K, p_design, dists, math.exp(-rate * 2 * 2)


def _contains(lo, exact, hi):
    tol = 1e-9 * np.abs(exact)  # steps k <= d are deterministic: zero-width bands, rounding only
    return (lo - tol <= exact) & (exact <= hi + tol)


@pytest.mark.parametrize("rate", [0.5, 0.2])
def test_monte_carlo_band_contains_exact_second_moment(rate):
    A_h, B_h, K, p_design, dists, p = _paper(rate)
    res = simulate_batch(A_h, B_h, K, p_design, 2, 1.0, dists, [2.0], STEPS, 100_000,
                         np.random.default_rng(20260), confidence=PER_K)
    exact = mean_square(A_h, B_h, K, p, 2, [2.0], STEPS, p_model=p_design)
    inside = _contains(res.ms_lo, exact, res.ms_hi)
    assert inside.all(), f"exact outside the band at k={np.nonzero(~inside)[0].tolist()}"
    # dropout rate inside its 99.9 % Clopper-Pearson interval around the theory
    lo, hi = stats.beta.ppf([0.0005, 0.9995], [res.dropouts, res.dropouts + 1],
                            [res.decisions - res.dropouts + 1, res.decisions - res.dropouts])
    assert lo <= p <= hi


def test_band_detects_a_wrong_dropout_model():
    """The same comparison with the predictor's p mistaken for the actual one must fail (r = 0.2)."""
    A_h, B_h, K, p_design, dists, _ = _paper(0.2)
    res = simulate_batch(A_h, B_h, K, p_design, 2, 1.0, dists, [2.0], STEPS, 100_000,
                         np.random.default_rng(20260), confidence=PER_K)
    wrong = mean_square(A_h, B_h, K, p_design, 2, [2.0], STEPS)  # pretends p = e^-2
    assert not _contains(res.ms_lo, wrong, res.ms_hi).all()


def test_seed_makes_runs_identical_and_noise_matches_exact():
    A_h, B_h, K, p_design, dists, _ = _paper(0.5)
    a = simulate_batch(A_h, B_h, K, p_design, 2, 1.0, dists, [2.0], 10, 500, np.random.default_rng(7),
                       noise_std=0.3)
    b = simulate_batch(A_h, B_h, K, p_design, 2, 1.0, dists, [2.0], 10, 500, np.random.default_rng(7),
                       noise_std=0.3)
    np.testing.assert_array_equal(a.ms, b.ms)
    res = simulate_batch(A_h, B_h, K, p_design, 2, 1.0, dists, [2.0], STEPS, 100_000,
                         np.random.default_rng(11), noise_std=0.3, confidence=PER_K)
    exact = mean_square(A_h, B_h, K, p_design, 2, [2.0], STEPS, noise_std=0.3)
    assert _contains(res.ms_lo, exact, res.ms_hi).all()
    json.dumps(res.ms.tolist())
