"""Lemma 1: the DARE, gain, predictor, DLE and the mean-square radius, each against an independent
computation."""


import numpy as np
import pytest
from scipy.optimize import brentq

from controller.design.riccati import (
    NotStabilizable,
    generalized_lyapunov,
    innovation_weight,
    ms_radius,
    predictor_map,
    solve_dare,
    solve_dle,
)
from sdnloop.discretize import discretize

P_EXAMPLE = np.exp(-2.0)  # two exp(0.5) flows, d h = 2: p = e^{-rbar d h}


def _example():
    return discretize(0.25, 1.0, 1.0)


def _scalar_dare_root(a, b, p, d, q=1.0, r=1.0, printed=False):
    """Lemma 1's scalar DARE solved as a scalar equation by bracketing (independent of the solver)."""
    c = p * (1 - p)
    terms = d + 1 if printed else d
    rbar = r + c * sum(b * b * a ** (2 * i) * q for i in range(terms))

    def f(x):
        phi = (1 - p) ** 2 * b * b * x + c * a ** (2 * d) * b * b * x + rbar
        return a * a * x + q - ((1 - p) * b * x * a) ** 2 / phi - x

    return brentq(f, q, 1e6, xtol=1e-15)


def test_paper_example_against_scalar_root():
    a_h, b_h = _example()
    sol = solve_dare(a_h, b_h, 1.0 * np.eye(1), np.eye(1), P_EXAMPLE, 2)
    x = _scalar_dare_root(a_h[0, 0], b_h[0, 0], P_EXAMPLE, 2)
    assert sol.P[0, 0] == pytest.approx(x, rel=1e-12)
    assert sol.residual < 1e-12
    assert 0 < sol.ms_radius < 1
    # K = -Phi^{-1} L
    np.testing.assert_allclose(sol.K, -np.linalg.solve(sol.Phi, sol.L), rtol=1e-14)
    # the paper prints P = 3.7959, K = -0.7232; the corrected Q-sum gives 3.79668, -0.72312
    assert sol.P[0, 0] == pytest.approx(3.7959, abs=1e-3)
    assert sol.K[0, 0] == pytest.approx(-0.7232, abs=1e-4)


def test_printed_q_sum_gives_another_solution():
    a_h, b_h = _example()
    printed = solve_dare(a_h, b_h, np.eye(1), np.eye(1), P_EXAMPLE, 2, paper_printed=True)
    x = _scalar_dare_root(a_h[0, 0], b_h[0, 0], P_EXAMPLE, 2, printed=True)
    assert printed.P[0, 0] == pytest.approx(x, rel=1e-12)
    assert abs(printed.P[0, 0] - 3.7959) > 0.4  # far from the printed number


def test_dle_policy_evaluation_identity():
    """The DARE's P is the DLE's solution for its own gain with weight Q + K' Rbar K."""
    rng = np.random.default_rng(5)
    a = rng.standard_normal((3, 3)) * 0.6
    b = rng.standard_normal((3, 2))
    a_h, b_h = discretize(a, b, 0.4)
    q, r, p, d = np.diag([1.0, 2.0, 3.0]), np.eye(2), 0.15, 3
    sol = solve_dare(a_h, b_h, q, r, p, d)
    rbar = innovation_weight(a_h, b_h, q, r, p, d)
    x = solve_dle(a_h, b_h, sol.K, p, d, q + sol.K.T @ rbar @ sol.K)
    np.testing.assert_allclose(x, sol.P, rtol=1e-9)
    assert np.linalg.eigvalsh(solve_dle(a_h, b_h, sol.K, p, d)).min() > 0


def test_dle_rejects_a_destabilizing_gain():
    a_h, b_h = _example()
    with pytest.raises(NotStabilizable):
        solve_dle(a_h, b_h, [[0.0]], P_EXAMPLE, 2)


@pytest.mark.parametrize("method", ["stein", "dense"])
def test_generalized_lyapunov_against_kronecker(method):
    rng = np.random.default_rng(11)
    n = 6
    acl = rng.standard_normal((n, n)) * 0.25
    noise = rng.standard_normal((n, 2)) @ rng.standard_normal((2, n)) * 0.3
    c = rng.standard_normal((n, n))
    c = c @ c.T + np.eye(n)
    x = generalized_lyapunov(acl, noise, 0.2, c, method=method)
    op = np.eye(n * n) - np.kron(acl.T, acl.T) - 0.2 * np.kron(noise.T, noise.T)
    x_kron = np.linalg.solve(op, c.ravel()).reshape(n, n)
    np.testing.assert_allclose(x, x_kron, rtol=1e-9, atol=1e-10)
    # the fixed-point equation itself, independently of how the solution was found
    np.testing.assert_allclose(x, acl.T @ x @ acl + 0.2 * noise.T @ x @ noise + c, rtol=1e-9, atol=1e-10)


def test_ms_radius_dense_and_arpack_agree_and_match_moment_growth():
    rng = np.random.default_rng(2)
    n, q, d, p = 22, 2, 2, 0.2
    a_h = rng.standard_normal((n, n)) / np.sqrt(n) * 0.9
    b_h = rng.standard_normal((n, q))
    k = rng.standard_normal((q, n)) * 0.05
    rho = ms_radius(a_h, b_h, k, p, d)  # n > 20: ARPACK path
    acl = a_h + (1 - p) * b_h @ k
    noise = np.linalg.matrix_power(a_h, d) @ b_h @ k
    dense = np.max(np.abs(np.linalg.eigvals(np.kron(acl.T, acl.T) + p * (1 - p) * np.kron(noise.T, noise.T))))
    assert rho == pytest.approx(dense, rel=1e-9)


def test_ms_radius_scalar_closed_form():
    a_h, b_h = _example()
    a, b, k, p, d = a_h[0, 0], b_h[0, 0], -0.7, 0.2, 2
    expected = (a + (1 - p) * b * k) ** 2 + p * (1 - p) * a ** (2 * d) * b * b * k * k
    assert ms_radius(a_h, b_h, [[k]], p, d) == pytest.approx(expected, rel=1e-13)


def test_second_moment_of_the_simulated_loop():
    """Monte Carlo of the real delayed loop (x, gamma, predictor) against the exact second moment
    from the augmented state, and the decay rate. E y^2 obeys the delayed positive recursion
    s_{k+1} = acl^2 s_k + c n^2 s_{k-d}, so it decays at the root lam of lam^{d+1} = acl^2 lam^d + c n^2
    (the delay-free radius acl^2 + c n^2 decides stability: lam < 1 iff it is < 1)."""
    from controller.design.augmented import augmented_system

    a_h, b_h = _example()
    p, d = P_EXAMPLE, 2
    sol = solve_dare(a_h, b_h, np.eye(1), np.eye(1), p, d)
    a, b, k = a_h[0, 0], b_h[0, 0], sol.K[0, 0]
    rng = np.random.default_rng(7)
    runs, steps = 40000, 12
    x = np.full(runs, 2.0)
    hist = np.zeros((runs, d))  # u_{k-d}, ..., u_{k-1}
    simulated = []
    for _ in range(steps):
        xhat = a ** d * x + (1 - p) * sum(a ** i * b * hist[:, d - 1 - i] for i in range(d))
        u = k * xhat
        gamma = rng.random(runs) >= p
        x = a * x + gamma * b * hist[:, 0]
        hist = np.column_stack([hist[:, 1:], u])
        simulated.append((np.mean(x * x), np.std(x * x) / np.sqrt(runs)))
    f, g, f1 = augmented_system(a_h, b_h, p, d)
    kz = sol.K @ predictor_map(a_h, b_h, p, d)
    fcl = f + g @ kz
    z = np.zeros((3, 3))
    z[0, 0] = 4.0
    exact = []
    for _ in range(200):
        z = fcl @ z @ fcl.T + p * (1 - p) * f1 @ z @ f1.T
        exact.append(z[0, 0])
    for (mean, se), ex in zip(simulated, exact[:steps], strict=True):
        assert abs(mean - ex) < 5 * se + 1e-12
    acl2 = (a + (1 - p) * b * k) ** 2
    cn2 = p * (1 - p) * a ** (2 * d) * b * b * k * k
    assert acl2 + cn2 == pytest.approx(sol.ms_radius, rel=1e-12)
    lam = brentq(lambda s: s ** (d + 1) - acl2 * s ** d - cn2, 1e-9, 10.0)
    assert sol.ms_radius < lam < 1.0
    assert (exact[-1] / exact[-2]) == pytest.approx(lam, rel=1e-6)


def test_predictor_map_matches_the_formula():
    rng = np.random.default_rng(4)
    n, q, d, p = 3, 2, 4, 0.3
    a = rng.standard_normal((n, n))
    b = rng.standard_normal((n, q))
    x = rng.standard_normal(n)
    us = [rng.standard_normal(q) for _ in range(d)]  # us[i] = u_{k-i-1}
    direct = np.linalg.matrix_power(a, d) @ x + (1 - p) * sum(
        np.linalg.matrix_power(a, i) @ b @ us[i] for i in range(d))
    z = np.concatenate([x] + [us[d - 1 - j] for j in range(d)])  # [x, u_{k-d}, ..., u_{k-1}]
    np.testing.assert_allclose(predictor_map(a, b, p, d) @ z, direct, rtol=1e-12)


def test_not_stabilizable_above_p_max_is_certified():
    a_h, b_h = _example()
    a = a_h[0, 0]
    p_max = 1 / (a ** 6 - a ** 4 + 1)
    with pytest.raises(NotStabilizable) as info:
        solve_dare(a_h, b_h, np.eye(1), np.eye(1), p_max + 0.01, 2)
    assert info.value.certified
    assert solve_dare(a_h, b_h, np.eye(1), np.eye(1), p_max - 0.01, 2).ms_radius < 1


def test_bad_arguments():
    a_h, b_h = _example()
    from sdnloop.errors import InputError

    for p in (-0.1, 1.5, float("nan")):
        with pytest.raises(InputError, match="p"):
            solve_dare(a_h, b_h, None, None, p, 2)
    with pytest.raises(InputError, match="d"):
        solve_dare(a_h, b_h, None, None, 0.1, 0)


def test_large_plant_converges():
    """n = 50, q = 5, d = 10: converged to a tight residual (its speed is bench/bench_design.py's to
    measure, not a test's: the machine's load would move it)."""
    rng = np.random.default_rng(0)
    n, q = 50, 5
    u, _ = np.linalg.qr(rng.standard_normal((n, n)))
    a = u @ np.diag(rng.uniform(-2.0, 0.1, n)) @ u.T
    b = rng.standard_normal((n, q))
    a_h, b_h = discretize(a, b, 0.1)
    sol = solve_dare(a_h, b_h, None, None, 0.2, 10)
    assert sol.residual < 1e-10 and sol.ms_radius < 1
