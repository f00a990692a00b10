"""p_max: the scalar closed form, the vector method, Theorem 4, and the edge cases."""

import numpy as np
import pytest
from scipy.optimize import brentq, minimize_scalar

from controller.design.pmax import p_max, p_max_decoupled, p_max_scalar
from controller.design.riccati import NotStabilizable, solve_dare
from sdnloop.discretize import discretize

SCALAR = [(0.25, 1.0, 1.0, 2), (0.1, 1.0, 0.5, 1), (0.5, 2.0, 0.5, 3), (1.0, 1.0, 0.5, 1),
          (2.0, -1.0, 0.2, 4)]


def _best_radius(a, b, p, d):
    """min over the gain of the scalar mean-square radius, by a 1-D numerical minimisation."""
    def rho(g):
        return (a + (1 - p) * b * g) ** 2 + p * (1 - p) * a ** (2 * d) * b * b * g * g
    res = minimize_scalar(rho, bracket=(-10 / abs(b), 0.0), tol=1e-14)
    return res.fun


@pytest.mark.parametrize("A,B,h,d", SCALAR)
def test_closed_form_is_the_minimised_scalar_dle(A, B, h, d):
    a_h, b_h = discretize(A, B, h)
    a, b = a_h[0, 0], b_h[0, 0]
    root = brentq(lambda p: _best_radius(a, b, p, d) - 1.0, 1e-12, 1 - 1e-12, xtol=1e-14)
    assert p_max_scalar(a, b, d) == pytest.approx(root, abs=1e-7)
    # and the paper's e^{2Ah} form
    assert p_max_scalar(a, b, d) == pytest.approx(
        1 / (np.exp(2 * A * h * (d + 1)) - np.exp(2 * A * h * d) + 1), rel=1e-12)


@pytest.mark.parametrize("A,B,h,d", SCALAR)
def test_vector_method_on_scalar_plants(A, B, h, d):
    a_h, b_h = discretize(A, B, h)
    closed = p_max(a_h, b_h, d)
    bis = p_max(a_h, b_h, d, method="bisection")
    assert closed.method == "closed-form"
    assert bis.method in ("boundary-newton", "bisection")
    assert bis.lower <= closed.p_max <= bis.upper + 1e-12
    assert abs(bis.p_max - closed.p_max) < 1e-6
    assert bis.certificate_radius < 1


def _decoupled(rates_a, rates_b, h, d):
    return discretize(np.diag(rates_a), np.diag(rates_b), h)


@pytest.mark.parametrize("A,B,h,d", [
    ([0.5, 0.2, -1.0], [1.0, 2.0, 1.0], 0.7, 3),
    ([0.3, 0.3001], [1.0, -1.0], 1.0, 2),
    ([1.0, 0.1, 0.0, -0.5], [0.5, 1.0, 1.0, 3.0], 0.3, 2),
])
def test_theorem_4_decoupled_plants(A, B, h, d):
    a_h, b_h = _decoupled(A, B, h, d)
    expected = p_max_decoupled(np.diag(a_h), np.diag(b_h), d)
    got = p_max(a_h, b_h, d)
    assert got.method in ("boundary-newton", "bisection")
    assert abs(got.p_max - expected) < 1e-4
    assert got.lower <= expected + 1e-9


def test_similarity_transform_does_not_change_p_max():
    rng = np.random.default_rng(3)
    a_h, b_h = _decoupled([0.4, 0.2], [1.0, 1.0], 0.5, 2)
    t = rng.standard_normal((2, 2)) + 2 * np.eye(2)
    a2, b2 = t @ a_h @ np.linalg.inv(t), t @ b_h
    assert abs(p_max(a2, b2, 2).p_max - p_max_decoupled(np.diag(a_h), np.diag(b_h), 2)) < 1e-4


@pytest.mark.parametrize("A,B", [
    ([[0.3, 1.0], [0.0, 0.1]], [[0.0], [1.0]]),              # H1 holds, one input
    ([[0.2, 1.0], [-1.0, 0.2]], [[0.0], [1.0]]),             # complex eigenvalues: H1 fails
    ([[0.3, 0.0], [0.0, 0.3]], [[1.0, 0.0], [0.0, 1.0]]),    # repeated eigenvalue: H1 fails
])
def test_riccati_agrees_on_either_side_of_p_max(A, B):
    a_h, b_h = discretize(A, B, 0.5)
    res = p_max(a_h, b_h, 2)
    assert 0 < res.p_max < 1
    sol = solve_dare(a_h, b_h, None, None, res.p_max - 1e-4, 2)
    assert sol.ms_radius < 1
    with pytest.raises(NotStabilizable):
        solve_dare(a_h, b_h, None, None, res.p_max + 1e-4, 2)


@pytest.mark.parametrize("A,B,h,d", [
    ([[0.2, 1.0], [-1.0, 0.2]], [[0.0], [1.0]], 0.5, 2),
    ([[0.3, 1.0], [0.0, 0.1]], [[0.0], [1.0]], 0.5, 2),
    (np.diag([0.5, 0.2, -1.0]), np.diag([1.0, 2.0, 1.0]), 0.7, 3),
])
def test_newton_boundary_and_plain_bisection_agree(A, B, h, d):
    """The fast path (Newton on T_p(X) = X, both ends certified) against Riccati bisection."""
    from controller.design.pmax import limit

    a_h, b_h = discretize(A, B, h)
    fast = p_max(a_h, b_h, d)
    assert fast.method == "boundary-newton" and fast.upper_certified
    assert fast.certificate_radius < 1
    slow = limit.bisect(a_h, b_h, d, fast.unstable_modes, 1e-6, newton=False)
    assert abs(fast.p_max - slow.p_max) < 2e-6
    assert slow.lower <= fast.upper and fast.lower <= slow.upper


def test_stable_plant_tolerates_everything():
    a_h, b_h = discretize([[-1.0, 0.5], [0.0, -0.2]], [[1.0], [0.0]], 0.5)
    res = p_max(a_h, b_h, 3)
    assert res.p_max == 1.0 and res.method == "trivial-stable"
    # at p = 1 (no input at all) the loop is still stable
    assert solve_dare(a_h, b_h, None, None, 1.0, 3).ms_radius < 1


def test_marginal_scalar_mode():
    a_h, b_h = discretize(0.0, 1.0, 1.0)
    res = p_max(a_h, b_h, 2)
    assert res.p_max == 1.0
    assert solve_dare(a_h, b_h, None, None, 0.99, 2).ms_radius < 1


def test_double_integrator_is_marginal():
    """Eigenvalues on the unit circle only (a Jordan block at 1): every p < 1 is tolerated."""
    a_h, b_h = discretize([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]], 0.5)
    assert p_max(a_h, b_h, 2).p_max == 1.0
    for p in (0.5, 0.9, 0.97):
        assert solve_dare(a_h, b_h, None, None, p, 2).ms_radius < 1


def test_uncontrollable_unstable_mode_gives_zero():
    a_h, b_h = discretize(np.diag([0.5, -1.0]), [[0.0], [1.0]], 0.5)
    res = p_max(a_h, b_h, 2)
    assert res.p_max == 0.0
    assert "uncontrollable" in res.note
    assert p_max_scalar(1.5, 0.0, 2) == 0.0


# --------------------------------------------------------------------------- the per-p certified test


def _similar_decoupled(modes, h, t=((1.0, 0.5), (0.3, 1.0))):
    """A = T diag(modes) T^-1, B = T: decoupled in modal coordinates, coupled in these (Theorem 4)."""
    t = np.array(t)
    return discretize(t @ np.diag(modes) @ np.linalg.inv(t), t, h)


def _assert_certificate(test, a_h, b_h, p, d, near_gains=()):
    """True: the returned gain, checked on the exact augmented-state second moment (independent of the
    design core); False: a Collatz-Wielandt bound > 1, and no gain of a small family (random ones and
    ``near_gains``, e.g. a certified gain from just below the boundary) gets below 1."""
    from controller.design.second_moment import mean_square_radius

    for k in near_gains:
        assert mean_square_radius(a_h, b_h, k, p, d) > 1.0
    assert test.stabilizable is not None, test.method
    if test.stabilizable:
        assert test.radius < 1.0
        assert mean_square_radius(a_h, b_h, test.gain, p, d) < 1.0
    else:
        assert test.bound > 1.0
        rng = np.random.default_rng(0)
        for k in rng.standard_normal((20, *b_h.T.shape)):
            assert mean_square_radius(a_h, b_h, k, p, d) > 1.0


@pytest.mark.parametrize("A,B,h,d", [
    ([[0.3, 1.0], [0.0, 0.2]], [[0.0], [1.0]], 0.5, 2),       # coupled, one input
    ([[0.2, 1.0], [-1.0, 0.2]], [[0.0], [1.0]], 0.5, 2),      # complex pair
    ([[0.2, 1.0, 0.0], [0.0, 0.1, 1.0], [0.3, 0.0, -0.4]], [[0.0], [0.0], [1.0]], 0.3, 3),
])
def test_certified_test_agrees_with_p_max_either_side(A, B, h, d):
    from controller.design.pmax import certified_test

    a_h, b_h = discretize(A, B, h)
    res = p_max(a_h, b_h, d)
    below = certified_test(a_h, b_h, res.lower - 1e-4, d)
    assert below.stabilizable is True, below.method
    _assert_certificate(below, a_h, b_h, res.lower - 1e-4, d)
    above = certified_test(a_h, b_h, res.upper + 1e-4, d)
    assert above.stabilizable is False, above.method
    # the gain that works just below the boundary fails just above it
    _assert_certificate(above, a_h, b_h, res.upper + 1e-4, d, near_gains=[below.gain])


@pytest.mark.parametrize("h,d", [(2e-6, 1), (2e-6, 2), (1e-3, 1), (1e-3, 2), (0.5, 3), (1.9, 8)])
def test_certified_test_small_and_large_h_against_theorem_4(h, d):
    """Small h (A_h close to I, p and p_max within 1e-6 of 1) and large h (p_max far below 1e-10):
    the verdict at the dropout rate of two exp(0.2) flows matches Theorem 4 for the modes 0.25, 0.1."""
    from controller.design.pmax import certified_test

    a_h, b_h = _similar_decoupled([0.25, 0.1], h)
    p = float(np.exp(-0.4 * d * h))
    expected = p < min(p_max_scalar(np.exp(m * h), 1.0, d) for m in (0.25, 0.1))
    test = certified_test(a_h, b_h, p, d)
    assert test.stabilizable is expected, test.method
    _assert_certificate(test, a_h, b_h, p, d)


def test_certified_test_hint_from_a_nearby_plant():
    """A hint only starts the search: from the neighbour's hint the verdict and its certificate stand,
    also when the neighbour was on the other side of the boundary."""
    from controller.design.pmax import certified_test

    A, B, d = [[0.3, 1.0], [0.0, 0.2]], [[0.0], [1.0]], 2
    flows_p = lambda h: float(np.exp(-1.0 * d * h))  # noqa: E731 - two exp(0.5) flows
    prev = None
    verdicts = []
    for h in (0.40, 0.45, 0.49, 0.51, 0.55, 0.49, 0.40):
        a_h, b_h = discretize(A, B, h)
        test = certified_test(a_h, b_h, flows_p(h), d, hint=prev)
        cold = certified_test(a_h, b_h, flows_p(h), d)
        assert test.stabilizable == cold.stabilizable
        _assert_certificate(test, a_h, b_h, flows_p(h), d)
        verdicts.append(test.stabilizable)
        prev = test.hint
    assert verdicts == [True, True, True, False, False, True, True]  # the d = 2 edge is h = 0.49874


def test_p_max_below_every_real_mode_closed_form_and_attained_on_the_bench_plant():
    """Each real unstable mode w'y is a scalar loop driven by w'Bv, so p_max <= its closed form
    (necessary for every plant). On the bench plant (A symmetric, 5 inputs) the largest mode's closed
    form lies inside the certified bracket."""
    rng = np.random.default_rng(7)
    for _ in range(3):
        a = rng.standard_normal((4, 4)) * 0.4
        a_h, b_h = discretize(a, rng.standard_normal((4, 2)), 0.5)
        lam = np.linalg.eigvals(a_h)
        real_unstable = [v.real for v in lam if abs(v.imag) < 1e-12 and abs(v) >= 1]
        res = p_max(a_h, b_h, 2)
        for v in real_unstable:
            assert res.lower <= p_max_scalar(v, 1.0, 2) + 1e-12
    rng = np.random.default_rng(0)  # the plant of bench/bench_design.py
    u, _ = np.linalg.qr(rng.standard_normal((50, 50)))
    a, b = u @ np.diag(rng.uniform(-2.0, 0.5, 50)) @ u.T, rng.standard_normal((50, 5))
    a_h, b_h = discretize(a, b, 0.1)
    res = p_max(a_h, b_h, 10)
    assert res.method == "boundary-newton" and res.upper_certified and res.certificate_radius < 1
    lam = float(np.max(np.abs(np.linalg.eigvals(a_h))))
    assert res.lower <= p_max_scalar(lam, 1.0, 10) <= res.upper
