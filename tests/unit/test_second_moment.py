"""The exact second-moment recursion against brute force over every dropout sequence.

E|x_k|^2 = sum over gamma in {0,1}^k of P(gamma) |x_k(gamma)|^2, computed by running the predictor
policy for every sequence; the recursion must agree to rounding. The spectral radius is checked
against the paper's scalar p_max (Theorem 1: stabilizable iff p < p_max) by a search over gains.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from controller.design.second_moment import augmented_loop, mean_square, mean_square_radius


def _run_sequence(A, B, K, p_model, d, x0, gammas):
    """The closed loop for one dropout sequence, straight from the paper's equations."""
    q = B.shape[1]
    us = [np.zeros(q) for _ in range(d)]  # u_{-d}..u_{-1}
    x = np.array(x0, dtype=float)
    out = [float(x @ x)]
    for k, g in enumerate(gammas):
        xhat = np.linalg.matrix_power(A, d) @ x
        for i in range(d):
            xhat = xhat + (1 - p_model) * np.linalg.matrix_power(A, i) @ B @ us[-1 - i]
        u = K @ xhat
        u_old = us[k]  # u_{k-d}
        x = A @ x + g * (B @ u_old)
        us.append(u)
        out.append(float(x @ x))
    return out


def _brute_force(A, B, K, p, d, x0, steps, p_model=None):
    p_model = p if p_model is None else p_model
    ms = np.zeros(steps + 1)
    for gammas in itertools.product((0, 1), repeat=steps):
        prob = math.prod(p if g == 0 else 1 - p for g in gammas)
        ms += prob * np.array(_run_sequence(A, B, K, p_model, d, x0, gammas))
    return ms


@pytest.mark.parametrize("d", [1, 2, 3])
def test_scalar_recursion_equals_enumeration(d):
    A, B, K = np.array([[1.284]]), np.array([[1.136]]), np.array([[-0.7]])
    p = 0.3
    exact = mean_square(A, B, K, p, d, [2.0], 10)
    brute = _brute_force(A, B, K, p, d, [2.0], 10)
    np.testing.assert_allclose(exact, brute, rtol=1e-10)


def test_vector_recursion_equals_enumeration_with_model_mismatch():
    rng = np.random.default_rng(3)
    A = np.array([[1.1, 0.2], [0.0, 0.9]])
    B = rng.normal(size=(2, 2))
    K = -0.3 * rng.normal(size=(2, 2))
    exact = mean_square(A, B, K, 0.4, 2, [1.0, -0.5], 9, p_model=0.1)
    brute = _brute_force(A, B, K, 0.4, 2, [1.0, -0.5], 9, p_model=0.1)
    np.testing.assert_allclose(exact, brute, rtol=1e-10)


def test_noise_adds_its_variance_every_step():
    A, B, K = np.array([[0.5]]), np.array([[1.0]]), np.array([[0.0]])
    ms = mean_square(A, B, K, 0.2, 1, [0.0], 50, noise_std=0.1)
    # zero gain: x_{k+1} = 0.5 x_k + w_k, stationary variance 0.01 / (1 - 0.25)
    assert ms[1] == pytest.approx(0.01)
    assert ms[-1] == pytest.approx(0.01 / 0.75, rel=1e-9)


def test_augmented_matrix_shapes_and_shift_register():
    loop = augmented_loop(np.eye(2), np.ones((2, 1)), np.ones((1, 2)), 0.1, 3)
    assert loop.M_drop.shape == (5, 5)
    # u_{k-2} moves into the oldest slot of z_{k+1}
    assert loop.M_drop[2, 3] == 1.0 and loop.M_drop[3, 4] == 1.0
    with pytest.raises(ValueError):
        augmented_loop(np.eye(2), np.ones((2, 1)), np.ones((1, 2)), 0.1, 0)


@pytest.mark.parametrize("a,h,d", [(0.25, 1.0, 2), (0.5, 0.3, 3), (1.0, 0.1, 1)])
def test_best_gain_radius_crosses_one_at_paper_pmax(a, h, d):
    """min_K radius(K, p) < 1 iff p < 1 / (e^{2ah(d+1)} - e^{2ahd} + 1) (Theorem 1's p_max)."""
    A_h = np.array([[math.exp(a * h)]])
    B_h = np.array([[(math.exp(a * h) - 1) / a]])
    p_max = 1.0 / (math.exp(2 * a * h * (d + 1)) - math.exp(2 * a * h * d) + 1)
    gains = np.linspace(-3.0 / B_h[0, 0], 0.0, 1201)

    def best(p):
        return min(mean_square_radius(A_h, B_h, np.array([[k]]), p, d) for k in gains)

    assert best(0.97 * p_max) < 1.0
    assert best(1.03 * p_max) > 1.0


def test_augmented_verdict_matches_the_predictor_operator_of_lemma1():
    """Two different operators, one verdict: the augmented-state radius is < 1 exactly when the
    delay-free predictor-state operator of controller.design.riccati (Lemma 1's DLE) has radius < 1."""
    from controller.design.riccati import ms_radius

    rng = np.random.default_rng(8)
    agree = 0
    for _ in range(60):
        n, q, d = int(rng.integers(1, 3)), 1, int(rng.integers(1, 4))
        A = np.eye(n) * rng.uniform(0.9, 1.4) + 0.1 * rng.normal(size=(n, n))
        B = rng.normal(size=(n, q))
        K = rng.normal(scale=0.6, size=(q, n))
        p = float(rng.uniform(0.0, 0.6))
        mine = mean_square_radius(A, B, K, p, d)
        theirs = ms_radius(A, B, K, p, d)
        if abs(mine - 1) > 1e-6 and abs(theirs - 1) > 1e-6:
            assert (mine < 1) == (theirs < 1), (A, B, K, p, d, mine, theirs)
            agree += 1
    assert agree >= 50


@pytest.mark.parametrize(("n", "q", "d"), [(1, 1, 1), (1, 1, 2), (2, 1, 3), (3, 2, 2), (4, 2, 5)])
def test_the_recursion_is_the_two_products_of_its_formula_to_the_bit(n, q, d):
    # Z' = (1 - p) M_a Z M_a' + p M_0 Z M_0' + W, written as it reads, on random loops
    from controller.design.second_moment import noise_matrix, second_moments

    rng = np.random.default_rng(n * 100 + q * 10 + d)
    A, B, K = rng.normal(0, 0.6, (n, n)), rng.normal(0, 1, (n, q)), rng.normal(0, 0.3, (q, n))
    loop = augmented_loop(A, B, K, 0.2, d)
    z0 = loop.initial_state(rng.normal(0, 1, n))
    p, noise = 0.137, 0.05
    Ma, M0, W = loop.M_apply, loop.M_drop, noise_matrix(loop, noise)
    Z = np.outer(z0, z0)
    for got in itertools.islice(second_moments(loop, p, z0, 200, noise), 1, None):
        Z = (1.0 - p) * (Ma @ Z @ Ma.T) + p * (M0 @ Z @ M0.T) + W
        assert np.array_equal(got, Z)
