"""Exact ZOH discretization against closed forms and numerical quadrature."""

import numpy as np
import pytest
from scipy.integrate import quad_vec
from scipy.linalg import expm

from sdnloop.discretize import discretize
from sdnloop.errors import InputError


@pytest.mark.parametrize("a,b,h", [(0.25, 1.0, 1.0), (-2.0, 0.5, 0.3), (1.3, -2.0, 0.01)])
def test_scalar_closed_form(a, b, h):
    a_h, b_h = discretize(a, b, h)
    assert a_h[0, 0] == pytest.approx(np.exp(a * h), rel=1e-14)
    assert b_h[0, 0] == pytest.approx(b * (np.exp(a * h) - 1.0) / a, rel=1e-12)


def test_singular_scalar_is_an_integrator():
    a_h, b_h = discretize(0.0, 2.0, 0.7)
    assert a_h[0, 0] == 1.0
    assert b_h[0, 0] == pytest.approx(1.4, rel=1e-14)


def test_double_integrator_nilpotent():
    h = 0.37
    a_h, b_h = discretize([[0, 1], [0, 0]], [[0], [1]], h)
    np.testing.assert_allclose(a_h, [[1, h], [0, 1]], atol=1e-15)
    np.testing.assert_allclose(b_h, [[h * h / 2], [h]], rtol=1e-14)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_against_quadrature(seed):
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((4, 4))
    a[:, 0] = 0.0  # make A singular on purpose
    b = rng.standard_normal((4, 2))
    h = 0.8
    a_h, b_h = discretize(a, b, h)
    integral, _err = quad_vec(lambda t: expm(a * t) @ b, 0.0, h, epsabs=1e-13, epsrel=1e-13)
    np.testing.assert_allclose(a_h, expm(a * h), rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(b_h, integral, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("A,B,h,word", [
    ([[1, 2]], [[1]], 1.0, "square"),
    ([[1, 0], [0, 1]], [[1, 1, 1]], 1.0, "B"),
    (1.0, 1.0, 0.0, "h"),
    (1.0, 1.0, -1.0, "h"),
    (1.0, 1.0, float("nan"), "h"),
    ([[float("inf")]], 1.0, 1.0, "finite"),
])
def test_bad_input(A, B, h, word):
    with pytest.raises(InputError, match=word):
        discretize(A, B, h)
