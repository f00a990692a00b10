"""Lemma 2 / Theorem 1: the largest dropout rate ``p_max`` at which the loop can still be stabilized.

Vector plants (the paper leaves them to Lemma 2's existence statement): with ``v = (1-p) u`` the
predictor system is ``y+ = A y + B v + w A^d B v``, ``var w = p/(1-p)``, increasing in ``p``, so the
stabilizable ``p`` form an interval ``[0, p_max)``. Two routes, both ending in a certified bracket:

1. the fast path (:mod:`.boundary`): Newton on the boundary, both ends certified;
2. the fallback (when Newton fails or the eigenvector is too ill-conditioned): bisection on ``p``
   where "yes" means Lemma 1's Riccati (Q = I, R = I) converges with its checks and its gain has
   radius < 1 (lower end certified by that gain), and "no" is either a Collatz-Wielandt bound on
   the Riccati iterate (``upper_certified``) or a recursion that did not settle within its budget
   (not a proof).

``accuracy`` is the bracket width. Scalar plants use Theorem 1's closed form (:mod:`.closed_form`).
The tests check both routes against the closed forms, each other, and the Riccati on either side.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.design.pmax.boundary import boundary_by_newton
from controller.design.pmax.closed_form import p_max_scalar
from controller.design.pmax.riccati_oracle import (
    STABLE,
    p0_solution,
    radius_of,
    riccati_chain,
    stabilizable,
    unstable_part,
)
from controller.design.riccati import (
    RiccatiMap,
    check_loop_inputs,
)


@dataclass(frozen=True)
class PmaxResult:
    """The maximum dropout rate and how it was obtained.

    ``p_max``: the supremum of the dropout rates at which the loop is stabilizable; ``method``:
    ``"trivial-stable"`` (A_h Schur stable, p_max = 1), ``"closed-form"`` (scalar formula),
    ``"boundary-newton"`` (Newton on the boundary eigenproblem, checked either side) or
    ``"bisection"``; ``accuracy``: bracket width (0 for closed forms); ``lower``/``upper``: the
    bracket (``lower`` certified by a gain with mean-square radius ``certificate_radius`` < 1);
    ``unstable_modes``: how many eigenvalues of A_h have modulus >= 1; ``note``: why, in words.
    """

    p_max: float
    method: str
    accuracy: float
    lower: float
    upper: float
    unstable_modes: int
    steps: int = 0
    certificate_radius: float | None = None
    upper_certified: bool = False
    note: str = ""


def p_max(A_h, B_h, d: int, *, method: str = "auto", tol: float = 1e-6) -> PmaxResult:
    """The maximum tolerable dropout rate for ``(A_h, B_h)`` and application time ``d h``.

    ``method``: ``"auto"`` (closed form for scalar plants, bisection otherwise), ``"closed-form"``
    (scalar only), ``"bisection"`` (any plant). ``tol``: the bracket width at which bisection stops.
    """
    a, b, _, d, _, _ = check_loop_inputs(A_h, B_h, 0.0, d)
    n = a.shape[0]
    moduli = np.abs(np.linalg.eigvals(a))
    unstable = int(np.sum(moduli >= STABLE))
    if method not in ("auto", "closed-form", "bisection"):
        raise ValueError(f"method: expected 'auto', 'closed-form' or 'bisection', got {method!r}")
    if unstable == 0:
        return PmaxResult(1.0, "trivial-stable", 0.0, 1.0, 1.0, 0,
                          note="A_h is Schur stable: the loop is mean-square stable for every p in [0, 1]")
    if method == "closed-form" or (method == "auto" and n == 1):
        if n != 1:
            raise ValueError("the closed form of p_max is for scalar plants (n = 1)")
        # several inputs on one state act as one input of gain ||B_h||
        top = float(np.max(np.abs(b)))
        b_norm = top * float(np.linalg.norm(b / top)) if top > 0 else 0.0  # scaled: |b|^2 may overflow
        value = p_max_scalar(a[0, 0], b_norm, d)
        note = "closed form 1 / (a^(2(d+1)) - a^(2d) + 1)"
        if value >= 1.0:
            note = "marginal mode (|a| = 1): every p < 1 is tolerated, p = 1 is not"
        elif b_norm == 0.0:
            note = "B_h = 0: the unstable mode cannot be controlled"
        elif value == 0.0:
            note = f"closed form below the smallest float: |a| = {abs(a[0, 0]):.3g} tolerates no dropout"
        return PmaxResult(value, "closed-form", 0.0, value, value, unstable, note=note)
    return bisect(a, b, d, unstable, tol)


def bisect(a, b, d, unstable, tol, newton: bool = True) -> PmaxResult:
    t_u, b_u, _ = unstable_part(a, b)
    warm = p0_solution(t_u, b_u, d)  # Lemma 1 at p = 0, the start of every route below
    if warm is None:
        return PmaxResult(0.0, "bisection", 0.0, 0.0, 0.0, unstable, steps=1,
                          note="not stabilizable even without dropouts (an unstable mode is uncontrollable)")
    if float(np.max(np.abs(np.linalg.eigvals(t_u)))) <= 1.0 + 1e-12:
        return PmaxResult(1.0, "bisection", 0.0, 1.0, 1.0, unstable,
                          note="marginal modes only (|lambda| = 1): every p < 1 is tolerated, p = 1 is not")
    fast = boundary_by_newton(t_u, b_u, d, tol, warm) if newton else None
    if fast is not None and fast[0] == "estimate":
        # Newton found the boundary but its eigenvector gives no trustworthy bound: test Lemma 1's
        # Riccati just either side of it instead of bisecting from scratch
        _, p_star, steps = fast
        half = max(tol / 2, 1e-12)
        lower = riccati_chain(t_u, b_u, d, p_star - half, p_star, warm)
        ok_lo = lower is not None and lower[0] < 1.0
        ok_hi, certified_hi, _, _ = stabilizable(t_u, b_u, p_star + half, d)
        if ok_lo and not ok_hi:
            rad_lo = lower[0]
            upper = ("every gain has mean-square radius > 1 (Collatz-Wielandt bound)" if certified_hi
                     else "the Riccati recursion did not settle within its budget (not a proof)")
            note = (f"Newton on the boundary eigenproblem T_p(X) = X of the {unstable}-dimensional unstable "
                    f"part, then Lemma 1's Riccati either side: at the lower end its gain has mean-square "
                    f"radius {rad_lo:.9f} < 1; at the upper end {upper}")
            return PmaxResult(p_star, "boundary-newton", 2 * half, p_star - half, p_star + half, unstable,
                              steps=steps + 2, certificate_radius=rad_lo,
                              upper_certified=bool(certified_hi), note=note)
        fast = None
    if fast is not None:
        _, lo, hi, rad_lo, bound_hi, steps = fast
        note = (f"Newton on the boundary eigenproblem T_p(X) = X of the {unstable}-dimensional unstable "
                f"part, then both ends certified: at the lower end a gain has mean-square radius "
                f"{rad_lo:.12f} < 1; at the upper end every gain has radius >= {bound_hi:.12f} > 1 "
                f"(Collatz-Wielandt)")
        return PmaxResult(0.5 * (lo + hi), "boundary-newton", hi - lo, lo, hi, unstable, steps=steps,
                          certificate_radius=rad_lo, upper_certified=True, note=note)
    lo, hi, steps, hi_certified = 0.0, 1.0, 1, True  # p = 1: no input ever arrives
    eye_n, eye_q = np.eye(t_u.shape[0]), np.eye(b_u.shape[1])
    rad_lo = radius_of(t_u, b_u, d, 0.0, RiccatiMap(t_u, b_u, eye_n, eye_q, 0.0, d, False).gain(warm))
    while hi - lo > tol and steps < 100:
        mid = 0.5 * (lo + hi)
        ok, rad, _, sol_p = stabilizable(t_u, b_u, mid, d, warm_start=warm)
        steps += 1
        if ok:
            lo, rad_lo, warm = mid, rad, sol_p
        else:
            hi, hi_certified = mid, bool(rad)
    upper = ("every gain has mean-square radius > 1 (Collatz-Wielandt bound)" if hi_certified
             else "the Riccati recursion did not settle within its budget (not a proof)")
    note = (f"bisection on the {unstable}-dimensional unstable part: at the lower end Lemma 1's gain has "
            f"mean-square radius {rad_lo:.9f} < 1; at the upper end {upper}")
    return PmaxResult(0.5 * (lo + hi), "bisection", hi - lo, lo, hi, unstable, steps=steps,
                      certificate_radius=rad_lo, upper_certified=hi_certified, note=note)
