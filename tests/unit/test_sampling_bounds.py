"""Theorem 2, Proposition 1 and the exact stabilizable-h set, against brute force over (h, d).

The brute force never uses the root finding or the case analysis of the module: it evaluates the
closed-form condition ``p(dh) < p_max(h, d)`` in the log domain on a grid of h and every d up to a
large cap.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from controller.design import sampling_bounds as sb
from sdnloop.errors import InputError

# (A, rbar) with rbar < 2A: the paper's Tables I and II, the r = 0.2 example, and harder ones.
BOUNDED = [(0.6, 1.0), (1.2, 1.0), (0.4, 0.1), (0.4, 0.7), (0.5, 0.9), (0.5, 0.15), (0.25, 0.4),
           (2.0, 0.3), (0.3, 0.59), (5.0, 9.9)]


def brute_margin_sign(A: float, rbar: float, hs: np.ndarray, d_max: int) -> np.ndarray:
    """log p_max - log p on a (d, h) grid: p_max = 1/(e^{2Ah(d+1)} - e^{2Ahd} + 1), p = e^{-rbar d h}."""
    d = np.arange(1, d_max + 1)[:, None]
    h = hs[None, :]
    with np.errstate(divide="ignore"):
        log_pmax = -np.logaddexp(2 * A * h * d + np.log(np.expm1(2 * A * h)), 0.0)
    return log_pmax - (-rbar * d * h)


def brute_stabilizable(A, rbar, hs, d_max=4000):
    return (brute_margin_sign(A, rbar, hs, d_max) > 0).any(axis=0)


@pytest.mark.parametrize(("A", "rbar"), BOUNDED)
def test_exact_set_matches_brute_force_grid(A, rbar):
    s = sb.stabilizable_set(A, rbar)
    b = sb.theorem2(A, rbar)
    assert s.intervals == [(0.0, s.h_star)]
    hs = np.linspace(b.h_u * 1e-3, 1.5 * b.h_u, 1500)
    hs = hs[np.abs(hs - s.h_star) > 1e-9 * s.h_star]  # the edge itself is a tie
    assert np.array_equal(brute_stabilizable(A, rbar, hs), hs < s.h_star)


@pytest.mark.parametrize(("A", "rbar"), BOUNDED)
def test_h_star_is_the_supremum_with_the_reported_d(A, rbar):
    s = sb.stabilizable_set(A, rbar)
    d_best, _, hi = max(s.by_d, key=lambda piece: piece[2])
    assert hi == s.h_star
    below, above = s.h_star * (1 - 1e-9), s.h_star * (1 + 1e-9)
    assert sb.margin(A, rbar, below, d_best) > 0
    assert not brute_stabilizable(A, rbar, np.array([above]), d_max=20000)[0]


@pytest.mark.parametrize(("A", "rbar"), BOUNDED)
def test_paper_bounds_enclose_the_exact_supremum(A, rbar):
    b = sb.theorem2(A, rbar)
    s = sb.stabilizable_set(A, rbar)
    # h_l <= inf of the unstabilizable part (= h_star, the set being (0, h_star)) <= h_u.
    assert 0 < b.h_l <= s.h_star < b.h_u
    assert b.h_l == max(b.h_l1, b.h_l2)
    # the step the proof of h_l2 relies on, t_bar > h_u, holds (t_bar >= 1/2A > ln2/2A > h_u)
    assert b.t_bar >= 1 / (2 * A) > math.log(2) / (2 * A) > b.h_u


def test_h_u_closed_form_as_printed_and_as_a_continuous_maximum():
    for A, rbar in BOUNDED:
        b = sb.theorem2(A, rbar)
        q = 2 * A / rbar
        printed = math.log(rbar * (2 * A - rbar) ** (q - 1) / (2 * A) ** q + 1) / (2 * A)
        assert b.h_u == pytest.approx(printed, rel=1e-12)
        t = np.linspace(1e-6, 40 * b.t_bar, 400001)
        f_max = np.max(np.exp((rbar - 2 * A) * t) - np.exp(-2 * A * t))
        assert math.log1p(f_max) / (2 * A) == pytest.approx(b.h_u, rel=1e-8)


def test_worked_example_h_u():
    # Section IV, r1 = r2 = 0.2: h_u = 0.8571, and h = 1 > h_u is not stabilizable
    b = sb.theorem2(0.25, 0.4)
    assert round(b.h_u, 4) == 0.8571
    assert not sb.best_d(0.25, 0.4, 1.0).stabilizable


def test_cases_any_critical_and_no_bound_needed():
    assert sb.theorem2(0.25, 1.0).case == "any"
    crit = sb.theorem2(0.5, 1.0)
    assert crit.case == "critical" and crit.h_bar == pytest.approx(math.log(2))
    for A in (-1.0, 0.0):
        b = sb.theorem2(A, 0.3)
        assert b.case == "any" and b.h_u is None and "no sampling bound" in b.note
        assert sb.stabilizable_set(A, 0.3).h_star == math.inf
        assert sb.d_intervals(A, 0.3, 1) == [(0.0, math.inf)]
        assert sb.best_d(A, 0.3, 5.0).stabilizable


def test_critical_case_union_tends_to_ln2_over_2A():
    A = 0.5
    assert sb.d_intervals(A, 2 * A, 1) == []
    his = [sb.d_intervals(A, 2 * A, d)[0][1] for d in (2, 3, 5, 10, 20)]
    assert all(a < b for a, b in itertools.pairwise(his))
    assert his[-1] < math.log(2) / (2 * A) < his[-1] + 1e-2
    s = sb.stabilizable_set(A, 2 * A)
    assert s.h_star == pytest.approx(math.log(2) / (2 * A))
    hs = np.linspace(0.01, 1.2, 300)
    hs = hs[np.abs(hs - s.h_star) > 2e-3]
    assert np.array_equal(brute_stabilizable(A, 2 * A, hs, d_max=20000), hs < s.h_star)


@pytest.mark.parametrize(("A", "rbar"), [(0.25, 1.0), (1.0, 2.2), (0.5, 1.5), (0.5, 0.6), (0.5, 1.0)])
def test_d_intervals_match_brute_force(A, rbar):
    hs = np.linspace(1e-3, 12.0, 4000)
    sign = brute_margin_sign(A, rbar, hs, 40)
    for d in range(1, 41):
        pieces = sb.d_intervals(A, rbar, d)
        exact = np.array([any(lo < h < hi for lo, hi in pieces) for h in hs])
        clear = np.abs(sign[d - 1]) > 1e-9  # skip floating ties at the edges
        assert np.array_equal(exact[clear], sign[d - 1][clear] > 0), d


def test_any_case_every_h_has_a_d():
    A, rbar = 0.5, 1.1
    hs = np.array([0.01, 0.5, 2.0, 8.0, 30.0])
    assert brute_stabilizable(A, rbar, hs, d_max=2000).all()
    for h in hs:
        assert sb.best_d(A, rbar, float(h)).stabilizable


@pytest.mark.parametrize(("A", "rbar"), [*BOUNDED[:5], (0.25, 1.0), (0.5, 1.0), (1.0, 2.5)])
def test_best_d_is_the_argmax_of_the_margin(A, rbar):
    b = sb.theorem2(A, rbar)
    top = b.h_u if b.h_u else 2.0
    for h in np.linspace(top * 0.05, top * 1.1, 23):
        res = sb.best_d(A, rbar, float(h))
        d = np.arange(1, 5001)
        margins = np.array([sb.margin(A, rbar, float(h), int(k)) for k in d])
        if margins.max() <= 0:
            assert not res.stabilizable and res.d is None
            continue
        assert res.stabilizable
        assert res.margin == pytest.approx(margins.max(), rel=1e-12, abs=1e-300)
        assert margins[res.d - 1] == res.margin


@pytest.mark.parametrize(("A", "rbar"), BOUNDED)
def test_proposition1_is_exact(A, rbar):
    """Paper: sufficient on (h_l, h_u]. Since f is unimodal, the lattice max is at d1 or d2, so it is
    also necessary, for every h."""
    s = sb.stabilizable_set(A, rbar)
    b = sb.theorem2(A, rbar)
    hs = np.linspace(b.h_l * 0.5, b.h_u * 1.3, 400)
    hs = hs[np.abs(hs - s.h_star) > 1e-9]
    verdicts = np.array([sb.proposition1(A, rbar, float(h)).holds for h in hs])
    assert np.array_equal(verdicts, brute_stabilizable(A, rbar, hs))


def test_proposition1_d2_zero_is_skipped():
    A, rbar = 0.5, 0.9
    tb = sb.t_bar(A, rbar)
    res = sb.proposition1(A, rbar, 1.5 * tb)  # h > t_bar: d2 = 0
    assert res.d2 == 0 and res.d_star == res.d1 == 1


def test_appendix_step_claim_is_false_but_the_equivalence_holds():
    """The proof says e^{2A dbar}(e^{2Ah} - 1) > 1 for every h; it is false for small h, yet
    (pro01) <=> (pro02) holds anyway (both sides are multiplied by positive numbers)."""
    A, rbar, h, d = 0.25, 0.4, 0.1, 2
    assert math.exp(2 * A * d * h) * math.expm1(2 * A * h) < 1
    rng = np.random.default_rng(7)
    for _ in range(2000):
        A, rbar, h = rng.uniform(0.05, 2), rng.uniform(0.05, 4), rng.uniform(0.01, 3)
        d = int(rng.integers(1, 30))
        dbar = d * h
        pro01 = math.exp(-rbar * dbar) < 1 / (math.exp(2 * A * dbar) * math.expm1(2 * A * h) + 1)
        pro02 = math.expm1(2 * A * h) < math.exp((rbar - 2 * A) * dbar) - math.exp(-2 * A * dbar)
        gap = abs(math.exp(-rbar * dbar) * (math.exp(2 * A * dbar) * math.expm1(2 * A * h) + 1) - 1)
        if gap > 1e-12:
            assert pro01 == pro02


def test_closed_form_p_max_limits():
    assert sb.p_max_exp(0.25, 1.0, 2) == pytest.approx(1 / (math.exp(1.5) - math.exp(1.0) + 1), rel=1e-14)
    assert sb.p_max_exp(0.0, 1.0, 3) == 1.0
    assert sb.p_max_exp(-0.5, 1.0, 3) == 1.0  # capped: every p < 1 is tolerated
    assert sb.p_max_exp(1.0, 100.0, 10) == 0.0  # underflow side, no OverflowError


@pytest.mark.parametrize(("A", "rbar", "h"), [
    (float("nan"), 1.0, None), (math.inf, 1.0, None), (0.5, 0.0, None), (0.5, -1.0, None),
    (0.5, math.nan, None), (0.5, 1.0, 0.0), (0.5, 1.0, -1.0), (0.5, 1.0, math.inf)])
def test_bad_inputs_raise_input_error(A, rbar, h):
    with pytest.raises(InputError):
        if h is None:
            sb.theorem2(A, rbar)
        else:
            sb.best_d(A, rbar, h)


def test_d_must_be_positive():
    with pytest.raises(InputError, match="d:"):
        sb.d_intervals(0.5, 0.9, 0)


def test_random_bounded_cases_h_l_below_h_star_below_h_u():
    rng = np.random.default_rng(2026)
    for _ in range(150):
        A = float(rng.uniform(0.05, 3.0))
        rbar = float(2 * A * rng.uniform(0.05, 0.98))
        b, s = sb.theorem2(A, rbar), sb.stabilizable_set(A, rbar)
        assert b.h_l <= s.h_star < b.h_u, (A, rbar)
        d_best = max(s.by_d, key=lambda piece: piece[2])[0]
        assert sb.stabilizing(A, rbar, s.h_star * (1 - 1e-7), d_best)
        over = np.array([s.h_star * (1 + 1e-7)])
        assert not brute_stabilizable(A, rbar, over, d_max=3000)[0], (A, rbar)


@pytest.mark.parametrize("scale", [1e-9, 1e-4, 1.0, 1e3, 1e6])
def test_extreme_scales(scale):
    """A and rbar scaled together scale every h by 1/scale (h_u, h_l, h_star); the d do not change.
    At h_star(1 + 1e-7) Proposition 1 (exact, see above) must fail."""
    A, rbar = 0.25 * scale, 0.4 * scale
    b, s = sb.theorem2(A, rbar), sb.stabilizable_set(A, rbar)
    ref = sb.stabilizable_set(0.25, 0.4)
    assert s.h_star * scale == pytest.approx(ref.h_star, rel=1e-9)
    assert b.h_u * scale == pytest.approx(sb.theorem2(0.25, 0.4).h_u, rel=1e-9)
    assert b.h_l <= s.h_star < b.h_u
    def best(x):
        return max(x.by_d, key=lambda piece: piece[2])[0]

    assert best(s) == best(ref) == 5
    assert not sb.proposition1(A, rbar, s.h_star * (1 + 1e-7)).holds
    assert sb.proposition1(A, rbar, s.h_star * (1 - 1e-7)).holds


def test_best_d_for_tiny_h_uses_the_unimodal_search():
    # h = 1e-7 leaves ~10^8 stabilizing d; the answer must beat its neighbours and sit near the
    # continuous optimum of m(u) = p_max - p over u = d h.
    for A, rbar in ((0.25, 0.4), (0.25, 1.0)):
        h = 1e-7
        res = sb.best_d(A, rbar, h)
        assert res.stabilizable and res.d > 1000
        for k in (res.d - 5, res.d - 1, res.d + 1, res.d + 5):
            assert sb.margin(A, rbar, h, k) <= res.margin
        u = np.linspace(0.01, 60, 200001)
        m = 1 / (np.expm1(2 * A * h) * np.exp(2 * A * u) + 1) - np.exp(-rbar * u)
        assert res.d * h == pytest.approx(u[np.argmax(m)], abs=1e-3)
