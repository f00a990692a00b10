"""The design step: from a continuous plant, ``h``, ``d`` and the flows' delays to a checked controller.

Paper: eq. (sys02) (exact sampling), eq. (packet) ``p = prod_i (1 - F_i(d h))`` (Theorem 1's proof),
Lemma 1 (DARE, gain on the predicted state), Lemma 2 / Theorem 1 (``p_max``). The loop is
stabilizable iff ``p < p_max``; this module reports both the Riccati verdict at ``p`` and the margin
``p_max - p`` so the two can be compared.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from controller.discretize import discretize
from controller.dropout_limit import PmaxResult, p_max
from controller.riccati import DareSolution, NotStabilizable, solve_dare
from sdnloop.errors import InputError
from sdnloop.matrices import check_positive_definite, check_shape, parse_matrix


@dataclass(frozen=True)
class Design:
    """A designed loop. ``K`` (q x n) acts on ``xhat_{k+d|k-1}``; ``P``/``K`` are None when the loop
    cannot be stabilized at this ``p``. ``margin = p_max - p``."""

    A_h: np.ndarray
    B_h: np.ndarray
    p: float
    p_max: float
    stabilizable: bool
    margin: float
    P: np.ndarray | None
    K: np.ndarray | None
    h: float
    d: int
    pmax_result: PmaxResult
    dare: DareSolution | None = None
    note: str = ""

    @property
    def ms_radius(self) -> float | None:
        return None if self.dare is None else self.dare.ms_radius


def design(A, B, h: float, d: int, dists: Sequence, Q=None, R=None) -> Design:
    """Design the predictor-feedback controller for ``m = len(dists)`` flows (Lemma 1)."""
    a = parse_matrix(A, "A")
    b = parse_matrix(B, "B")
    check_shape(a, "A", square=True)
    n = a.shape[0]
    check_shape(b, "B", rows=n)
    q = b.shape[1]
    if isinstance(d, bool) or not isinstance(d, int | np.integer) or d < 1:
        raise InputError(f"d: expected an integer >= 1, got {d!r}")
    d = int(d)
    qm = np.eye(n) if Q is None else parse_matrix(Q, "Q")
    rm = np.eye(q) if R is None else parse_matrix(R, "R")
    check_shape(qm, "Q", rows=n, cols=n)
    check_positive_definite(qm, "Q")
    check_shape(rm, "R", rows=q, cols=q)
    check_positive_definite(rm, "R")
    dists = list(dists)
    if not dists:
        raise InputError("flows: expected at least one delay distribution (m >= 1)")
    a_h, b_h = discretize(a, b, h)
    from pathsim.distributions import dropout_probability

    p = float(dropout_probability(dists, d * float(h)))
    limit = p_max(a_h, b_h, d, tol=1e-5)  # the margin needs no more; the Riccati at p decides
    try:
        sol = solve_dare(a_h, b_h, qm, rm, p, d)
    except NotStabilizable as exc:
        return Design(a_h, b_h, p, limit.p_max, False, limit.p_max - p, None, None, float(h), d, limit,
                      None, note=str(exc))
    note = ""
    if p >= limit.p_max:
        note = (f"Riccati converged although p = {p:.9g} >= p_max = {limit.p_max:.9g} "
                f"(within the p_max accuracy {limit.accuracy:.1e})")
    return Design(a_h, b_h, p, limit.p_max, True, limit.p_max - p, sol.P, sol.K, float(h), d, limit, sol,
                  note=note)


def design_scenario(scenario) -> Design:
    """:func:`design` for a :class:`sdnloop.scenario.Scenario`."""
    arr = scenario.arrays()
    return design(arr["A"], arr["B"], scenario.h, scenario.d, scenario.distributions(), arr["Q"], arr["R"])
