"""Lemma 1 against the exact augmented-state LQ with multiplicative noise."""

import numpy as np
import pytest

from controller.design.augmented import augmented_system, solve_augmented
from controller.design.riccati import NotStabilizable, predictor_map, solve_dare
from sdnloop.discretize import discretize


def _compare(a_h, b_h, q, r, p, d, printed=False):
    aug = solve_augmented(a_h, b_h, q, r, p, d)
    lem = solve_dare(a_h, b_h, q, r, p, d, paper_printed=printed)
    return np.max(np.abs(aug.K - lem.K @ predictor_map(a_h, b_h, p, d))), aug


def test_paper_example():
    a_h, b_h = discretize(0.25, 1.0, 1.0)
    err, aug = _compare(a_h, b_h, np.eye(1), np.eye(1), np.exp(-2.0), 2)
    assert err < 1e-8
    assert aug.residual < 1e-10


def test_printed_phi_does_not_match():
    a_h, b_h = discretize(0.25, 1.0, 1.0)
    err, _ = _compare(a_h, b_h, np.eye(1), np.eye(1), np.exp(-2.0), 2, printed=True)
    assert err > 1e-2


CASES = [(n, q, d, p, seed) for seed, (n, q, d, p) in enumerate(
    [(1, 1, 1, 0.3), (2, 1, 1, 0.1), (2, 1, 3, 0.25), (3, 2, 2, 0.05), (3, 1, 4, 0.15), (4, 2, 2, 0.2),
     (4, 3, 1, 0.4), (5, 2, 3, 0.1), (3, 2, 2, 0.3), (6, 3, 2, 0.1)])]


@pytest.mark.parametrize("n,q,d,p,seed", CASES)
def test_random_vector_plants(n, q, d, p, seed):
    rng = np.random.default_rng(100 + seed)
    a = rng.standard_normal((n, n)) * 0.5
    b = rng.standard_normal((n, q))
    a_h, b_h = discretize(a, b, 0.3)
    m = rng.standard_normal((n, n))
    qm = m @ m.T + 0.5 * np.eye(n)
    rm = np.diag(rng.uniform(0.5, 2.0, q))
    try:
        err, _ = _compare(a_h, b_h, qm, rm, p, d)
    except NotStabilizable:
        # then both formulations must say so
        with pytest.raises(NotStabilizable):
            solve_dare(a_h, b_h, qm, rm, p, d)
        with pytest.raises(NotStabilizable):
            solve_augmented(a_h, b_h, qm, rm, p, d)
        return
    assert err < 1e-8
    err_printed, _ = _compare(a_h, b_h, qm, rm, p, d, printed=True)
    assert err_printed > 1e-6  # the printed Q-sum (i = 0..d) is a different controller


def test_augmented_dynamics_reproduce_the_loop():
    """F, G, F_1 step the real loop: x_{k+1} = A x_k + gamma_{k-d} B u_{k-d} and the input shift."""
    rng = np.random.default_rng(9)
    n, q, d, p = 2, 1, 3, 0.3
    a = rng.standard_normal((n, n))
    b = rng.standard_normal((n, q))
    f, g, f1 = augmented_system(a, b, p, d)
    x = rng.standard_normal(n)
    us = [rng.standard_normal(q) for _ in range(d)]  # u_{k-d}, ..., u_{k-1}
    u_new = rng.standard_normal(q)
    z = np.concatenate([x, *us])
    for gamma in (0.0, 1.0):
        z_next = f @ z + g @ u_new + (gamma - (1 - p)) * (f1 @ z)
        np.testing.assert_allclose(z_next[:n], a @ x + gamma * b @ us[0], rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(z_next[n:], np.concatenate([*us[1:], u_new]), rtol=1e-12)
