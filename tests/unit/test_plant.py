"""sdnloop.plant: exact zero-order hold against an ODE solver, dropouts, noise."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from sdnloop.plant import Plant

A = np.array([[0.0, 1.0], [-2.0, 0.3]])
B = np.array([[0.0], [1.0]])
H = 0.4


def zoh(A, B, h):
    n, q = B.shape
    M = np.zeros((n + q, n + q))
    M[:n, :n], M[:n, n:] = A, B
    E = expm(M * h)
    return E[:n, :n], E[:n, n:]


def test_step_equals_the_continuous_plant_at_the_samples():
    A_h, B_h = zoh(A, B, H)
    plant = Plant(A_h, B_h, x0=[1.0, -0.5])
    x = np.array([1.0, -0.5])
    for u in [0.3, -1.0, None, 2.0]:  # None = dropout = zero input held
        v = 0.0 if u is None else u
        sol = solve_ivp(lambda t, y, v=v: A @ y + B[:, 0] * v, (0, H), x, rtol=1e-11, atol=1e-12)
        x = sol.y[:, -1]
        got = plant.step(None if u is None else [u])
        np.testing.assert_allclose(got, x, rtol=1e-8, atol=1e-9)
    assert plant.k == 4


def test_paper_scalar_example_matrices():
    A_h, B_h = zoh(np.array([[0.25]]), np.array([[1.0]]), 1.0)
    # closed forms e^{Ah} and (e^{Ah} - 1)/A
    assert A_h[0, 0] == pytest.approx(np.exp(0.25))
    assert B_h[0, 0] == pytest.approx((np.exp(0.25) - 1) / 0.25)
    p = Plant(A_h, B_h, [2.0])
    assert p.step([0.0])[0] == pytest.approx(2 * np.exp(0.25))


def test_process_noise_has_the_configured_std():
    rng = np.random.default_rng(7)
    plant = Plant(np.zeros((1, 1)), np.zeros((1, 1)), [0.0], noise_std=0.3, rng=rng)
    xs = np.array([plant.step()[0] for _ in range(20000)])
    assert abs(xs.mean()) < 4 * 0.3 / np.sqrt(20000)
    assert xs.std() == pytest.approx(0.3, rel=0.03)


def test_bad_shapes_and_arguments_are_refused():
    with pytest.raises(ValueError, match="A_h"):
        Plant(np.ones((2, 3)), np.ones((2, 1)), [0, 0])
    with pytest.raises(ValueError, match="B_h"):
        Plant(np.eye(2), np.ones((3, 1)), [0, 0])
    with pytest.raises(ValueError, match="x0"):
        Plant(np.eye(2), np.ones((2, 1)), [0])
    with pytest.raises(ValueError, match="rng"):
        Plant(np.eye(2), np.ones((2, 1)), [0, 0], noise_std=0.1)
    plant = Plant(np.eye(2), np.ones((2, 1)), [0, 0])
    with pytest.raises(ValueError, match="u"):
        plant.step([1.0, 2.0])
