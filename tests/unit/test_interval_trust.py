"""When ``simulate`` calls an interval trusted, it is one: the band of ``E|x_k|^2`` at every k and the
cost's interval, over many seeds and set-ups, degenerate ones included (2, 5 or 20 runs; the first
k, where nearly every run has the same ``|x_k|^2``; rare dropouts on a vector plant; heavy-tailed
Pareto delays; a plant at rest, whose ``|x_0|^2`` is 0 with no spread; bursty flows, which the
i.i.d. recursions cannot judge).

Three claims, all on fixed seeds (so the test is deterministic):

- a trusted interval is finite, ordered and holds its own estimate (the mean ``simulate`` prints
  beside it), and an untrusted one says why, in a sentence and in a short reason;
- trusted intervals hold the exact value (second-moment recursion, exact cost) at a rate the
  stated 99 % is not rejected for by the one-sided binomial test at level 0.01:
  ``P(X <= hits | trusted, 0.99) >= 0.01``, over independent trials (one interval with spread per
  sample; a point at a deterministic k holds trivially and is checked apart);
- on the rare-event law (a run differs from the rest with probability ``lambda / n``: the vector
  plant's first dropouts) the coverage among trusted intervals, computed exactly over the number of
  differing runs, is at least 99 % for every ``lambda``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import cache
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from helpers import EXAMPLES, PAPER_TOML
from scipy import stats

from controller.design.loop_design import LoopDesign, design_loop
from sdnloop.offline.backend import SerialBackend
from sdnloop.offline.cost_interval import bootstrap_t_bounds, cost_interval, judge, studentized_columns
from sdnloop.offline.simulate import loop_spec, simulate_vectorized, summary_payload, summary_text
from sdnloop.scenario import load_scenario

CONFIDENCE = 0.99
#: The one-sided binomial test's level: coverage is rejected when P(X <= hits | 0.99) < LEVEL.
LEVEL = 0.01
#: An exact value within this share of itself of an end is inside (rounding of a point interval).
ROUNDING = 1e-9

SETUPS: dict[str, Callable[[], LoopDesign]] = {
    "paper": lambda: design_loop(load_scenario(PAPER_TOML)),
    "paper-noise": lambda: design_loop(load_scenario(PAPER_TOML, {"run.process_noise": 0.5})),
    "vector-mixed": lambda: design_loop(load_scenario(EXAMPLES / "vector-mixed.toml")),
    "pareto-lab": lambda: design_loop(load_scenario(EXAMPLES / "lab-pareto-loss.toml")),
    "pareto-flow": lambda: design_loop(load_scenario(PAPER_TOML, {
        "flows": [{"delay": "pareto:scale=0.6,shape=1.5"}, {"delay": "exp:rate=0.5"}]})),
    "at-rest-noise": lambda: design_loop(load_scenario(PAPER_TOML, {
        "x0": [0.0], "run.process_noise": 0.5})),
    "bursty": lambda: design_loop(load_scenario(EXAMPLES / "bursty.toml")),
}


@cache
def _setup(name: str) -> LoopDesign:
    return SETUPS[name]()


@cache
def _payload(name: str, runs: int, steps: int, seed: int) -> dict[str, Any]:
    setup = _setup(name)
    res = simulate_vectorized(loop_spec(setup, setup.require_gain(), steps), runs, seed, CONFIDENCE,
                              SerialBackend(), 4000)
    return summary_payload(setup, res, seed, "vectorized")


def _intervals(p: dict[str, Any]):
    """(what, estimate, lo, hi, trusted, why, reason, exact, point) for every k of the band and for the
    cost; JSON's null is an infinite end (-inf below, +inf above); ``point``: the exact value has no
    spread (a deterministic k)."""
    def end(v, default):
        return default if v is None else float(v)

    sd = p["ms_sd_exact"] or [None] * (p["steps"] + 1)
    for k in range(p["steps"] + 1):
        yield (f"k={k}", p["ms"][k], end(p["ms_lo"][k], -math.inf), end(p["ms_hi"][k], math.inf),
               p["band_trusted"][k], p["band_why"][k], p["band_untrusted_reason"][k], p["ms_exact"][k],
               sd[k] == 0)
    m = p["cost"]["measured"]
    yield ("cost", m["mean"], end(m["ci"][0], -math.inf), end(m["ci"][1], math.inf), m["trusted"],
           m["why"], m["untrusted_reason"], p["cost"]["exact"]["J"], p["cost"]["exact"]["J_sd"] == 0)


#: (set-up, runs, steps, seeds): tiny samples, the first k, rare dropouts, heavy tails, bursts.
SHAPE_CASES = [
    ("paper", 2, 4, range(1, 16)),
    ("paper", 5, 4, range(1, 16)),
    ("paper", 20, 4, range(1, 16)),
    ("paper", 100_000, 3, range(1, 2)),  # the issue's k = 2 at 100k runs: a point, to rounding
    ("vector-mixed", 5, 4, range(1, 9)),
    ("vector-mixed", 20, 4, range(1, 9)),
    ("vector-mixed", 1000, 4, range(1, 9)),
    ("pareto-lab", 2, 3, range(1, 9)),
    ("pareto-lab", 20, 3, range(1, 9)),
    ("pareto-flow", 5, 4, range(1, 9)),
    ("pareto-flow", 200, 4, range(1, 9)),
    ("at-rest-noise", 5, 3, range(1, 9)),
    ("bursty", 200, 8, range(1, 4)),
]


#: Seconds of runs and bootstraps each: make test runs them, make test-fast leaves them out.
SLOW_SHAPES = {("paper", 100_000)}


@pytest.mark.parametrize("name,runs,steps,seeds", [
    pytest.param(*c, id=f"{c[0]}-{c[1]}runs", marks=[pytest.mark.slow] if c[:2] in SLOW_SHAPES else [])
    for c in SHAPE_CASES])
def test_a_trusted_interval_is_finite_ordered_and_holds_its_estimate(name, runs, steps, seeds):
    for seed in seeds:
        for what, est, lo, hi, trusted, why, reason, _exact, _point in _intervals(
                _payload(name, runs, steps, seed)):
            where = f"{name}, {runs} runs, seed {seed}, {what}: [{lo}, {hi}] around {est} ({why})"
            assert why, where
            if trusted:
                assert reason is None, where
                assert math.isfinite(lo) and math.isfinite(hi), where
                assert lo <= est <= hi, where
            else:
                assert reason and why.startswith("not trusted"), where


def test_an_interval_that_is_not_finite_says_so():
    """Two runs of the noisy plant at rest: the bootstrap cannot bound the mean from two values."""
    p = _payload("at-rest-noise", 2, 3, 1)
    for what, est, lo, hi, trusted, why, reason, _exact, _point in _intervals(p):
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= est <= hi):
            assert not trusted and "not trusted" in why and reason, (what, lo, hi, why)
    # at rest: |x_0|^2 = 0 in every run and exactly, a point
    assert p["ms_lo"][0] == p["ms_hi"][0] == 0.0 and p["band_trusted"][0]


def test_the_issue_cases_are_not_trusted_and_say_why():
    """``simulate --scenario examples/vector-mixed.toml --steps 4 --runs 1000`` (seeds 1-3): the
    cost's interval was "[inf, 28.24]" and trusted, the band at k = 3 [0.279, 162.9] and trusted (its
    162.9 the rounding noise of resamples without a dropout run, whose true t* is infinite); the
    paper's example at 100k runs wrote ms_lo 0.0 and ms_hi null at the deterministic k = 2."""
    for seed in (1, 2, 3):
        p = _payload("vector-mixed", 1000, 4, seed)
        m = p["cost"]["measured"]
        if m["ci"][0] is None or m["ci"][1] is None:
            assert not m["trusted"] and "unbounded" in m["untrusted_reason"], m
    band3 = _payload("vector-mixed", 1000, 4, 2)
    assert band3["ms_hi"][3] is None and not band3["band_trusted"][3]  # no finite rounding artifact
    assert "upper end unbounded" in band3["band_untrusted_reason"][3]
    paper = _payload("paper", 100_000, 3, 1)
    for k in range(3):  # k <= d = 2: every run alike, a point around the printed mean, trusted
        lo, hi = paper["ms_lo"][k], paper["ms_hi"][k]
        assert lo is not None and hi is not None and lo <= paper["ms"][k] <= hi, (k, lo, hi)
        assert hi - lo <= 1e-11 * hi and paper["band_trusted"][k], (k, lo, hi)


def test_simulate_prints_the_reason_beside_the_interval():
    p = _payload("vector-mixed", 1000, 4, 2)
    text = summary_text({**p, "dropout_rate": p["dropout_rate"]})
    row = next(line for line in text.splitlines() if line.split()[:1] == ["3"])
    assert row.endswith("upper end unbounded") and ", inf] ? spread too large" in row, row
    cost = next(line for line in text.splitlines() if line.startswith("  measured"))
    assert "[-inf, " in cost, cost  # an unbounded lower end is -inf, not "inf"
    verdict = next(line for line in text.splitlines() if line.startswith("  interval"))
    assert verdict.startswith("  interval  NOT TRUSTED (lower end unbounded): the bootstrap"), verdict


def test_bursty_flows_are_not_judged_by_the_iid_recursion():
    """The exact spread is the i.i.d. recursion's at the same p: it cannot judge runs whose dropouts
    cluster, so nothing is trusted, and the reason says so (simulate and the sweep alike)."""
    p = _payload("bursty", 200, 8, 1)
    assert not any(p["band_trusted"]) and not p["cost"]["measured"]["trusted"]
    assert set(p["band_untrusted_reason"]) == {"exact spread unknown"}
    assert "correlated or bursty" in p["band_why"][0]
    assert "correlated or bursty" in p["cost"]["measured"]["why"]
    from sdnloop.offline.sweep_point import (
        BaseGain,
        PointTask,
        batch_count,
        finish_point,
        point_batch,
        prepare_point,
    )

    args = SimpleNamespace(gain="design", steps=20, live=False, seed=1, runs=200, confidence=0.99,
                           batch_runs=None)
    prepared = prepare_point(PointTask(load_scenario(EXAMPLES / "bursty.toml"), {"d": 2}, BaseGain(None, 0.0),
                                       args, 0, False))
    row = finish_point(prepared, [point_batch(prepared, b) for b in range(batch_count(args))])
    assert row["J_mc_trusted"] is False and row["J_mc_untrusted_reason"] == "exact spread unknown"


def test_a_resample_without_spread_has_an_infinite_t():
    """The k = 3 runs of vector-mixed, seed 2: 996 alike, 4 after a dropout. 1.8 % of resamples hold
    none of the 4: their spread is zero, so t* = -inf and the 99 % band has no finite upper end (a
    one-pass variance left them ~1e-17, t* about -9e5, and the band a finite 162.9)."""
    setup = _setup("vector-mixed")
    res = simulate_vectorized(loop_spec(setup, setup.require_gain(), 4), 1000, 2, CONFIDENCE,
                              SerialBackend(), 4000)
    x = res.sq[:, 3]
    assert np.unique(x).size == 2 and int(np.sum(x > x.min())) == 4
    t = studentized_columns(x[:, None], np.random.default_rng([2, 2]), 2000)[:, 0]
    share = float(np.mean(t == -np.inf))
    assert 0.01 < share < 0.03, share  # (1 - 4/1000)^1000 = 1.8 %
    assert np.all(np.abs(t[np.isfinite(t)]) < 100), t[:12]  # no rounding noise taken for a spread
    se = float(x.std(ddof=1)) / math.sqrt(x.size)
    assert bootstrap_t_bounds(t, float(x.mean()), se, 0.99)[1] == math.inf


def test_the_verdict_names_every_failing_reason():
    v = judge(0.2, math.inf, 0.3, 0.01, 1.0, "J")
    assert not v.trusted and v.reason == "spread too small: tail missed; upper end unbounded"
    assert "missed" in v.why and "from above" in v.why
    over = judge(0.2, 0.5, 0.3, 2.0, 1.0, "J")
    assert not over.trusted and over.reason == "spread too large: tail over-sampled"
    assert judge(0.2, 0.5, 0.3, 1.0, 1.0, "J").trusted
    assert judge(0.5, 0.2, 0.3, 1.0, 1.0, "J").reason == "ends out of order"
    assert judge(0.4, 0.5, 0.3, 1.0, 1.0, "J").reason == "estimate outside"
    assert judge(-math.inf, math.inf, 0.3, 1.0, 1.0, "J").reason == "both ends unbounded"
    assert judge(math.nan, 0.5, 0.3, 1.0, 1.0, "J").reason == "end not a number"
    point = cost_interval(np.full(10, 4.0), 0.99, 1, 0.0)
    assert point.trusted and point.lo == point.hi == 4.0 and point.reason == ""
    spread_where_none = cost_interval(np.r_[np.full(9, 4.0), 5.0], 0.99, 1, 0.0)
    assert not spread_where_none.trusted and spread_where_none.reason.startswith("exact has no spread")


#: (set-up, runs, steps, seeds): one sample (seed) per trial. Its intervals at neighbouring k share
#: its runs, so they miss together (a sample that drew too many dropouts is high at every later k):
#: counting them all as trials would test 99 % on far fewer independent ones than it claims.
COVERAGE_CASES = [
    ("paper", 100, 20, range(1, 201)),
    ("paper-noise", 200, 20, range(1, 151)),
    ("vector-mixed", 1000, 20, range(1, 101)),
    ("pareto-lab", 200, 12, range(1, 201)),
    ("at-rest-noise", 50, 10, range(1, 151)),
]


@pytest.mark.slow  # about 800 simulated samples and their bootstraps: make test, not make test-fast
def test_trusted_intervals_hold_the_exact_value_at_the_stated_confidence():
    """One interval with spread per sample (the band at one k, or the cost, by the seed), against the
    exact value; and every trusted point (a deterministic k) holds its exact value to rounding."""
    trusted = hits = 0
    misses = []
    for name, runs, steps, seeds in COVERAGE_CASES:
        for seed in seeds:
            intervals = list(_intervals(_payload(name, runs, steps, seed)))
            for what, _est, lo, hi, ok, _why, _reason, exact, point in intervals:
                if ok and point:
                    tol = ROUNDING * abs(exact)
                    assert lo - tol <= exact <= hi + tol, (name, runs, seed, what, lo, hi, exact)
            spread = [iv for iv in intervals if not iv[8] and iv[7] is not None]
            what, _est, lo, hi, ok, _why, _reason, exact, _point = spread[seed % len(spread)]
            if not ok:
                continue
            trusted += 1
            if lo <= exact <= hi:
                hits += 1
            else:
                misses.append((name, runs, seed, what, lo, hi, exact))
    assert trusted >= 400, trusted  # enough independent trusted intervals to test 99 % on
    p_value = float(stats.binom.cdf(hits, trusted, CONFIDENCE))
    assert p_value >= LEVEL, (hits, trusted, p_value, misses[:10])


@pytest.mark.slow  # 6 x about 100 bootstraps of 1000 runs: make test, not make test-fast
@pytest.mark.parametrize("lam", [1.3, 2.0, 3.0, 4.0, 6.0, 13.0])
def test_rare_events_trusted_coverage_is_exactly_at_least_the_stated(lam):
    """A two-point law: of n = 1000 runs each differs from the rest with probability lam / n (the
    vector plant's first dropouts, lam = 1.3 there). The sample is fixed by the count c of differing
    runs, so the coverage among trusted intervals is a sum over c weighted by the binomial law (three
    bootstrap seeds per c). A finite bootstrap upper end needs c >= 6; a trust rule without a ceiling
    on the spread then trusts the samples that met the rare runs far more often than they happen, and
    their lower end passes over the mean (87 % at lam = 2, 97 % at lam = 3)."""
    n = 1000
    p = lam / n
    exact_sd = math.sqrt(p * (1 - p))
    trusted = held = 0.0
    for c in range(0, 36):
        weight = float(stats.binom.pmf(c, n, p)) / 3
        if weight < 1e-8:  # no mass left to move the coverage
            continue
        x = np.r_[np.ones(c), np.zeros(n - c)]
        for seed in range(3):
            ci = cost_interval(x, CONFIDENCE, seed, exact_sd)
            if ci.trusted:
                trusted += weight
                held += weight * (ci.lo <= p <= ci.hi)
    if trusted > 0:
        assert held / trusted >= CONFIDENCE, (lam, trusted, held / trusted)
