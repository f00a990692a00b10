"""The closed forms of ``p_max``: Theorem 1 (scalar plant) and Theorem 4 (decoupled plants).

Scalar plant (paper, proof of Theorem 1, citing Tan et al. 2015), with ``a = A_h = e^{Ah}``:

    p_max = 1 / (a^{2(d+1)} - a^{2d} + 1)   =   1 / (e^{2Ah(d+1)} - e^{2Ahd} + 1).

Independent derivation (checked in the tests): with ``u = k y`` the predictor state's second moment
obeys ``s+ = [(a + (1-p) b k)^2 + p(1-p) a^{2d} b^2 k^2] s``; minimising the bracket over ``k`` gives
``p a^{2d+2} / (1 - p + p a^{2d})``, which is < 1 iff ``p < p_max``.
"""

from __future__ import annotations

import math

import numpy as np


def p_max_scalar(a_h: float, b_h: float, d: int) -> float:
    """The closed form ``1 / (a^{2(d+1)} - a^{2d} + 1)`` for a scalar plant, capped at 1.

    ``|a| <= 1`` gives 1 (every p < 1 is tolerated); ``b = 0`` with ``|a| >= 1`` gives 0.
    """
    a, b = float(a_h), float(b_h)
    if abs(a) < 1.0:
        return 1.0
    if b == 0.0:
        return 0.0
    try:
        a2d = a ** (2 * d)
    except OverflowError:  # a Python float raises where numpy gives inf: p_max is 0 all the same
        return 0.0
    if not math.isfinite(a2d):
        return 0.0
    return min(1.0, 1.0 / (a2d * (a * a - 1.0) + 1.0))


def p_max_decoupled(a_diag, b_diag, d: int) -> float:
    """Theorem 4 (decoupled plant ``A_h = diag(a_i)``, ``B_h = diag(b_i)``): the minimum of the scalar
    closed form over the modes."""
    a = np.atleast_1d(np.asarray(a_diag, dtype=float))
    b = np.atleast_1d(np.asarray(b_diag, dtype=float))
    return float(min(p_max_scalar(ai, bi, d) for ai, bi in zip(a, b, strict=True)))
