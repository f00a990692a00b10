"""Theorem 3: the SOS/LMI certificate and the radius sweep, and the Appendix's rewriting of L_K."""

import numpy as np
import pytest

from controller.design.riccati import ms_radius, solve_dare
from controller.design.robust import (
    lyapunov_operator,
    lyapunov_operator_rewritten,
    robust_check,
    sos_certificate,
    sweep_p_fail,
)
from sdnloop.discretize import discretize


def _scalar_p_fail(a, b, k, d):
    """Smallest p in [0, 1] with (a + (1-p) b k)^2 + p(1-p) a^{2d} b^2 k^2 = 1 (a quadratic in p)."""
    g, n2 = b * k, a ** (2 * d) * b * b * k * k
    # (a + g - g p)^2 + n2 p - n2 p^2 - 1 = 0
    coeffs = [g * g - n2, -2 * g * (a + g) + n2, (a + g) ** 2 - 1]
    roots = sorted(r.real for r in np.roots(coeffs) if abs(r.imag) < 1e-12 and 0 <= r.real <= 1)
    return roots[0] if roots else None


def test_sweep_matches_the_scalar_quadratic():
    a_h, b_h = discretize(0.25, 1.0, 1.0)
    for k in (-0.7231, -0.5, -1.0):
        p_fail, _ = sweep_p_fail(a_h, b_h, [[k]], 2)
        expected = _scalar_p_fail(a_h[0, 0], b_h[0, 0], k, 2)
        assert p_fail == pytest.approx(expected, abs=1e-8)


def test_sweep_reports_none_for_a_stable_plant():
    a_h, b_h = discretize(-1.0, 1.0, 1.0)
    p_fail, _ = sweep_p_fail(a_h, b_h, [[-0.1]], 2)
    assert p_fail is None


def _two_state():
    a_h, b_h = discretize([[0.2, 1.0], [0.0, -0.3]], [[0.0], [1.0]], 0.5)
    k = solve_dare(a_h, b_h, None, None, 0.1, 2).K
    return a_h, b_h, k


@pytest.mark.parametrize("plant", ["scalar", "two-state"])
def test_sos_and_sweep_agree_with_a_margin(plant):
    if plant == "scalar":
        a_h, b_h = discretize(0.25, 1.0, 1.0)
        k = np.array([[-0.7231]])
    else:
        a_h, b_h, k = _two_state()
    p_fail, _ = sweep_p_fail(a_h, b_h, k, 2)
    assert p_fail is not None
    inside = robust_check(a_h, b_h, k, p_fail - 0.05, 2)
    outside = robust_check(a_h, b_h, k, min(1.0, p_fail + 0.05), 2)
    assert inside.methods["sos"]["verdict"] == "certified"
    assert inside.methods["sweep"]["verdict"] == "certified"
    assert inside.certified and inside.methods["agree"]
    assert outside.methods["sos"]["verdict"] == "not certified"
    assert outside.methods["sweep"]["verdict"] == "not certified"
    assert not outside.certified and outside.methods["agree"]


def test_sos_certificate_is_a_real_lyapunov_family():
    a_h, b_h, k = _two_state()
    p_fail, _ = sweep_p_fail(a_h, b_h, k, 2)
    cert = sos_certificate(a_h, b_h, k, p_fail - 0.05, 2)
    coeffs = [np.array(c) for c in cert["X_coefficients"]]
    for p in np.linspace(0, p_fail - 0.05, 57):
        x = sum(c * p ** j for j, c in enumerate(coeffs))
        assert np.linalg.eigvalsh(x).min() > 0
        assert np.linalg.eigvalsh(lyapunov_operator(a_h, b_h, k, p, 2, x)).min() > 0
        assert ms_radius(a_h, b_h, k, p, 2) < 1


def test_appendix_rewriting_of_the_operator():
    rng = np.random.default_rng(8)
    for n, q, d in [(1, 1, 2), (3, 2, 1), (4, 1, 3)]:
        a = rng.standard_normal((n, n))
        b = rng.standard_normal((n, q))
        k = rng.standard_normal((q, n))
        m = rng.standard_normal((n, n))
        x = m @ m.T
        for p in (0.0, 0.3, 0.9):
            np.testing.assert_allclose(lyapunov_operator_rewritten(a, b, k, p, d, x),
                                       lyapunov_operator(a, b, k, p, d, x), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("n,q,d,seed", [(1, 1, 2, 0), (3, 2, 2, 1), (5, 2, 3, 2), (6, 1, 1, 3)])
def test_exact_quadratic_eigenproblem_matches_the_sweep(n, q, d, seed):
    from controller.design.robust import exact_p_fail

    rng = np.random.default_rng(seed)
    a_h, b_h = discretize(rng.standard_normal((n, n)) * 0.4, rng.standard_normal((n, q)), 0.3)
    k = solve_dare(a_h, b_h, None, None, 0.05, d).K
    exact, _info = exact_p_fail(a_h, b_h, k, d)
    swept, _ = sweep_p_fail(a_h, b_h, k, d)
    if exact is None:
        assert swept is None
    else:
        assert swept == pytest.approx(exact, abs=1e-8)
        assert ms_radius(a_h, b_h, k, max(exact - 1e-6, 0), d) < 1 <= ms_radius(a_h, b_h, k, exact + 1e-6, d)


def test_robust_check_reports_all_three_methods():
    a_h, b_h, k = _two_state()
    res = robust_check(a_h, b_h, k, 0.5, 2)
    assert set(res.methods) >= {"sweep", "sos", "exact", "agree"}
    assert res.methods["exact"]["p_fail"] == pytest.approx(res.p_fail, abs=1e-8)
