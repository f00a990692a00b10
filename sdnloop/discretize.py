"""Exact zero-order hold, paper eq. (sys02): ``A_h = e^{Ah}``, ``B_h = int_0^h e^{A tau} B dtau``.

Both come from one matrix exponential of the block matrix ``[[A, B], [0, 0]] * h`` (Van Loan):

    expm([[A, B], [0, 0]] h) = [[A_h, B_h], [0, I]]

which needs no inverse of ``A`` and so works for singular ``A`` (integrators, double integrators).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import expm

from sdnloop.errors import InputError
from sdnloop.matrices import check_shape, parse_matrix, quiet_float_errors


def discretize(A, B, h: float,
               names: tuple[str, str, str] = ("A", "B", "h")) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(A_h, B_h)`` for ``dx/dt = A x + B u`` held constant over each period ``h``.

    ``A`` (n x n) and ``B`` (n x q) may be anything :func:`sdnloop.matrices.parse_matrix` accepts.
    Raises :class:`InputError` for bad shapes, non-finite entries, ``h <= 0``, or sampled matrices
    that overflow (one line naming the inputs by ``names``).
    """
    a = parse_matrix(A, "A")
    b = parse_matrix(B, "B")
    check_shape(a, "A", square=True)
    n = a.shape[0]
    check_shape(b, "B", rows=n)
    if isinstance(h, bool) or not isinstance(h, int | float | np.floating | np.integer):
        raise InputError(f"h: expected a finite number > 0, got {h!r}")
    h = float(h)
    if not math.isfinite(h) or h <= 0:
        raise InputError(f"h: expected a finite number > 0, got {h!r}")
    q = b.shape[1]
    block = np.zeros((n + q, n + q))
    block[:n, :n] = a * h
    block[:n, n:] = b * h
    with quiet_float_errors():  # overflow is checked below; scipy's warnings would come first
        e = expm(block)
    a_h, b_h = e[:n, :n].copy(), e[:n, n:].copy()
    if not np.all(np.isfinite(a_h)):
        raise InputError(overflow_message(a, h, names))
    if not np.all(np.isfinite(b_h)):
        raise InputError(overflow_message(a, h, names, b=b))
    return a_h, b_h


def overflow_message(a: np.ndarray, h: float, names: tuple[str, str, str] = ("A", "B", "h"),
                     b: np.ndarray | None = None) -> str:
    """Why a plant cannot be sampled at ``h``, naming the inputs (``names`` of A, B and h) it came
    from: ``e^(A h)`` overflows, or (``b`` given: ``A_h`` is finite) ``B_h`` does."""
    na, nb, nh = names
    if b is not None:
        return (f"{nb}, {nh}: B_h = int_0^h e^(A s) B ds overflows for h = {h:g} (largest |B| entry "
                f"{float(np.abs(b).max()):.3g}); expected a plant whose sampled matrices are finite: "
                "a smaller B or h")
    return (f"{na}, {nh}: e^(A h) overflows for h = {h:g} (largest |A| entry {float(np.abs(a).max()):.3g}); "
            "expected a plant whose sampled matrices are finite: slower dynamics in A or a smaller h")
