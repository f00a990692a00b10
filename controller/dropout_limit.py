"""Lemma 2 / Theorem 1: the largest dropout rate ``p_max`` at which the loop can still be stabilized.

Scalar plant (paper, proof of Theorem 1, citing Tan et al. 2015), with ``a = A_h = e^{Ah}``:

    p_max = 1 / (a^{2(d+1)} - a^{2d} + 1)   =   1 / (e^{2Ah(d+1)} - e^{2Ahd} + 1).

Independent derivation (checked in the tests): with ``u = k y`` the predictor state's second moment
obeys ``s+ = [(a + (1-p) b k)^2 + p(1-p) a^{2d} b^2 k^2] s``; minimising the bracket over ``k`` gives
``p a^{2d+2} / (1 - p + p a^{2d})``, which is < 1 iff ``p < p_max``.

Vector plants (the paper leaves them to Lemma 2's existence statement): with ``v = (1-p) u`` the
predictor system is ``y+ = A y + B v + w A^d B v``, ``var w = p/(1-p)``, increasing in ``p``, so the
stabilizable ``p`` form an interval ``[0, p_max)`` and bisection applies. "Stabilizable at p" means:
Lemma 1's Riccati (Q = I, R = I) converges with its checks passed (residual, P > 0) AND its gain has
mean-square radius < 1 (dense eigenvalues of the second-moment operator). So the lower end of the
final bracket is certified by an explicit gain; the upper end is where the Riccati recursion was
unbounded or did not settle within its budget (near ``p_max`` the recursion slows down, so the upper
end is not a proof). ``accuracy`` is the bracket width. The tests check the method against the
scalar closed form and Theorem 4 (decoupled plants), and against a Collatz-Wielandt lower bound.

Only the unstable modes matter: in a real Schur basis with the stable eigenvalues first,
``A = Z [[T_s, T_su], [0, T_u]] Z'``, the unstable block ``y_u+ = T_u y_u + B_u v + w T_u^d B_u v``
does not see the stable one, and a gain ``[0, K_u] Z'`` gives the full loop the mean-square radius
``max(radius_u, rho(T_s)^2)``. So the bisection runs on ``(T_u, B_u)``, whose size is the number of
unstable modes. Marginal modes (``|lambda| = 1``) count as unstable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import eigh, schur

from controller.riccati import NotStabilizable, _check, solve_dare

# eigenvalues with modulus below this count as stable (asymptotic mean-square stability)
_STABLE = 1.0 - 1e-10


@dataclass(frozen=True)
class PmaxResult:
    """The maximum dropout rate and how it was obtained.

    ``p_max``: the supremum of the dropout rates at which the loop is stabilizable; ``method``:
    ``"trivial-stable"`` (A_h Schur stable, p_max = 1), ``"closed-form"`` (scalar formula),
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


def p_max_scalar(a_h: float, b_h: float, d: int) -> float:
    """The closed form ``1 / (a^{2(d+1)} - a^{2d} + 1)`` for a scalar plant, capped at 1.

    ``|a| <= 1`` gives 1 (every p < 1 is tolerated); ``b = 0`` with ``|a| >= 1`` gives 0.
    """
    a, b = float(a_h), float(b_h)
    if abs(a) < 1.0:
        return 1.0
    if b == 0.0:
        return 0.0
    a2d = a ** (2 * d)
    if not math.isfinite(a2d):
        return 0.0
    return min(1.0, 1.0 / (a2d * (a * a - 1.0) + 1.0))


def p_max_decoupled(a_diag, b_diag, d: int) -> float:
    """Theorem 4 (decoupled plant ``A_h = diag(a_i)``, ``B_h = diag(b_i)``): the minimum of the scalar
    closed form over the modes."""
    a = np.atleast_1d(np.asarray(a_diag, dtype=float))
    b = np.atleast_1d(np.asarray(b_diag, dtype=float))
    return float(min(p_max_scalar(ai, bi, d) for ai, bi in zip(a, b, strict=True)))


def unstable_part(A_h, B_h) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(T_u, B_u, Z)``: the unstable block of a real Schur form with the stable eigenvalues first."""
    a = np.asarray(A_h, dtype=float)
    b = np.asarray(B_h, dtype=float)
    t, z, n_stable = schur(a, output="real", sort=lambda re, im: math.hypot(re, im) < _STABLE)
    return t[n_stable:, n_stable:], (z.T @ b)[n_stable:], z


def stabilizable(A_h, B_h, p: float, d: int, warm_start=None, max_iter: int = 4000):
    """``(yes, radius, K, P)``: Lemma 1's Riccati (Q = I, R = I) at ``p`` and the gain's mean-square
    radius; when not, ``(False, certified, None, None)`` with ``certified`` True if a Collatz-Wielandt
    bound proved it. ``warm_start``: the solution at a smaller ``p`` (a lower bound, so the recursion stays
    monotone)."""
    a = np.asarray(A_h, dtype=float)
    b = np.asarray(B_h, dtype=float)
    try:
        sol = solve_dare(a, b, np.eye(a.shape[0]), np.eye(b.shape[1]), p, d, warm_start=warm_start,
                         max_iter=max_iter)
    except NotStabilizable as exc:
        return False, exc.certified, None, None
    return sol.ms_radius < 1.0, sol.ms_radius, sol.K, sol.P


def p_max(A_h, B_h, d: int, *, method: str = "auto", tol: float = 1e-6) -> PmaxResult:
    """The maximum tolerable dropout rate for ``(A_h, B_h)`` and application time ``d h``.

    ``method``: ``"auto"`` (closed form for scalar plants, bisection otherwise), ``"closed-form"``
    (scalar only), ``"bisection"`` (any plant). ``tol``: the bracket width at which bisection stops.
    """
    a, b, _, d, _, _ = _check(A_h, B_h, 0.0, d)
    n = a.shape[0]
    moduli = np.abs(np.linalg.eigvals(a))
    unstable = int(np.sum(moduli >= _STABLE))
    if method not in ("auto", "closed-form", "bisection"):
        raise ValueError(f"method: expected 'auto', 'closed-form' or 'bisection', got {method!r}")
    if unstable == 0:
        return PmaxResult(1.0, "trivial-stable", 0.0, 1.0, 1.0, 0,
                          note="A_h is Schur stable: the loop is mean-square stable for every p in [0, 1]")
    if method == "closed-form" or (method == "auto" and n == 1):
        if n != 1:
            raise ValueError("the closed form of p_max is for scalar plants (n = 1)")
        # several inputs on one state act as one input of gain ||B_h||
        value = p_max_scalar(a[0, 0], float(np.linalg.norm(b)), d)
        note = "closed form 1 / (a^(2(d+1)) - a^(2d) + 1)"
        if value >= 1.0:
            note = "marginal mode (|a| = 1): every p < 1 is tolerated, p = 1 is not"
        elif value == 0.0:
            note = "B_h = 0: the unstable mode cannot be controlled"
        return PmaxResult(value, "closed-form", 0.0, value, value, unstable, note=note)
    return _bisect(a, b, d, unstable, tol)


def _bisect(a, b, d, unstable, tol) -> PmaxResult:
    t_u, b_u, _ = unstable_part(a, b)
    ok, rad_lo, _, warm = stabilizable(t_u, b_u, 0.0, d)
    if not ok:
        return PmaxResult(0.0, "bisection", 0.0, 0.0, 0.0, unstable, steps=1,
                          note="not stabilizable even without dropouts (an unstable mode is uncontrollable)")
    if float(np.max(np.abs(np.linalg.eigvals(t_u)))) <= 1.0 + 1e-12:
        return PmaxResult(1.0, "bisection", 0.0, 1.0, 1.0, unstable,
                          note="marginal modes only (|lambda| = 1): every p < 1 is tolerated, p = 1 is not")
    lo, hi, steps, hi_certified = 0.0, 1.0, 1, True  # p = 1: no input ever arrives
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


def collatz_wielandt_lower_bound(A_h, B_h, p: float, d: int, X) -> float:
    """A lower bound on the mean-square radius of EVERY gain at ``p``: the largest ``lam`` with
    ``T(X) >= lam X`` for the PSD ``X > 0`` given, ``T(X) = min_K L_K(X)`` (the Riccati map with
    ``Q = R = 0``). If it exceeds 1, no gain stabilizes (``L_K^j(X) >= lam^j X`` for all K)."""
    a, b, p, d, _, _ = _check(A_h, B_h, p, d)
    x = np.asarray(X, dtype=float)
    bd = np.linalg.matrix_power(a, d) @ b
    c = p * (1.0 - p)
    phi = (1 - p) ** 2 * (b.T @ x @ b) + c * (bd.T @ x @ bd)
    k = -np.linalg.lstsq(phi, (1 - p) * (b.T @ x @ a), rcond=None)[0]
    acl, noise = a + (1 - p) * b @ k, bd @ k
    y = acl.T @ x @ acl + c * (noise.T @ x @ noise)
    return float(eigh(0.5 * (y + y.T), x, eigvals_only=True)[0])
