"""Lemma 2 / Theorem 1: the largest dropout rate ``p_max`` at which the loop can still be stabilized.

Scalar plant (paper, proof of Theorem 1, citing Tan et al. 2015), with ``a = A_h = e^{Ah}``:

    p_max = 1 / (a^{2(d+1)} - a^{2d} + 1)   =   1 / (e^{2Ah(d+1)} - e^{2Ahd} + 1).

Independent derivation (checked in the tests): with ``u = k y`` the predictor state's second moment
obeys ``s+ = [(a + (1-p) b k)^2 + p(1-p) a^{2d} b^2 k^2] s``; minimising the bracket over ``k`` gives
``p a^{2d+2} / (1 - p + p a^{2d})``, which is < 1 iff ``p < p_max``.

Vector plants (the paper leaves them to Lemma 2's existence statement): with ``v = (1-p) u`` the
predictor system is ``y+ = A y + B v + w A^d B v``, ``var w = s2 = p/(1-p)``, so the stabilizable ``p``
form an interval ``[0, p_max)``. Mean-square stabilizability at ``s2`` is decided by the Bellman map
of the second moment (the Riccati map with ``Q = R = 0``), which is monotone and homogeneous:

    T(X) = min_K L_K(X) = A'XA - A'XB (B'XB + s2 B_d'X B_d)^+ B'XA,   B_d = A^d B,
    L_K(X) = (A + BK)'X(A + BK) + s2 (B_d K)'X(B_d K).

Certificates (Collatz-Wielandt bounds for positive maps), from a normalised power iteration on T:
if ``T(X) <= lam X`` with ``X > 0`` and ``lam < 1``, the minimising gain ``K`` has ``L_K(X) <= lam X``,
so its mean-square radius is ``<= lam < 1`` (stabilizable); if ``T(X) >= lam X`` with ``X >= 0``,
``X != 0`` and ``lam > 1``, then every ``L_K(X) >= T(X) >= lam X``, so no gain has radius < 1 (not
stabilizable). Bisection on ``p`` with these two certificates gives a bracket ``[lower, upper]`` whose
ends are both certified; ``accuracy`` is its width. The scalar case of ``T(x) = x`` is the closed form
above, which the tests check. Lemma 1's Riccati (``controller.riccati.solve_dare``) converging below
``p_max`` and failing above it is checked independently in the tests.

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

from controller.riccati import _check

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


def _compress_inputs(b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(B_r, V)`` with ``B = B_r V'`` and ``B_r`` of full column rank: same input directions."""
    if not np.any(b):
        return np.zeros((b.shape[0], 0)), np.zeros((b.shape[1], 0))
    u, s, vt = np.linalg.svd(b, full_matrices=False)
    r = int(np.sum(s > s[0] * 1e-12))
    return u[:, :r] * s[:r], vt[:r].T


@dataclass(frozen=True)
class Verdict:
    """Mean-square stabilizability at one dropout rate, with its certificate.

    ``stabilizable``: True, False, or None (undecided within the iteration budget: ``p`` lies within
    rounding of ``p_max``); ``bound``: the certified radius bound (upper bound < 1 when True, lower
    bound > 1 when False); ``K``: for True, a gain on the predicted state with radius <= bound.
    """

    stabilizable: bool | None
    bound: float
    iterations: int
    K: np.ndarray | None = None


def bellman_verdict(A_h, B_h, p: float, d: int, max_iter: int = 5000) -> Verdict:
    """Decide mean-square stabilizability at dropout rate ``p`` by the certificates described above."""
    a = np.asarray(A_h, dtype=float)
    b_full = np.asarray(B_h, dtype=float)
    n = a.shape[0]
    moduli = np.abs(np.linalg.eigvals(a)) if n else np.zeros(0)
    if n == 0 or np.all(moduli < _STABLE):
        return Verdict(True, float(np.max(moduli, initial=0.0)) ** 2, 0, np.zeros((b_full.shape[1], n)))
    if p >= 1.0:
        return Verdict(False, float(np.max(moduli)) ** 2, 0)
    b, v = _compress_inputs(b_full)
    if b.shape[1] == 0:
        return Verdict(False, float(np.max(moduli)) ** 2, 0)
    s2 = p / (1.0 - p)
    bd = np.linalg.matrix_power(a, d) @ b
    x = np.eye(n)
    eye = np.eye(n)
    for it in range(1, max_iter + 1):
        phi = b.T @ x @ b + s2 * (bd.T @ x @ bd)
        ell = b.T @ x @ a
        k = -np.linalg.lstsq(phi, ell, rcond=None)[0]
        acl = a + b @ k
        noise = bd @ k
        # T(X) = L_K(X) at the minimising K (written as L_K for symmetry and positivity)
        y = acl.T @ x @ acl + s2 * (noise.T @ x @ noise)
        y = 0.5 * (y + y.T)
        ratios = eigh(y, x, eigvals_only=True)
        lam_lo, lam_hi = float(ratios[0]), float(ratios[-1])
        if lam_hi < 1.0 - 1e-12:
            return Verdict(True, lam_hi, it, (1.0 - p) ** -1 * (v @ k) if p < 1 else None)
        if lam_lo > 1.0 + 1e-12:
            return Verdict(False, lam_lo, it)
        if lam_hi - lam_lo < 1e-13:
            return Verdict(None, 0.5 * (lam_lo + lam_hi), it)
        # normalised power step; the small multiple of I keeps X positive definite
        x = y / np.trace(y) + 1e-12 * eye
    return Verdict(None, 0.5 * (lam_lo + lam_hi), max_iter)


def p_max(A_h, B_h, d: int, *, method: str = "auto", tol: float = 1e-9) -> PmaxResult:
    """The maximum tolerable dropout rate for ``(A_h, B_h)`` and application time ``d h``.

    ``method``: ``"auto"`` (closed form for scalar plants, bisection otherwise), ``"closed-form"``
    (scalar only), ``"bisection"`` (any plant, certified bracket). ``tol``: bracket width at which
    bisection stops.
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
    first = bellman_verdict(t_u, b_u, 0.0, d)
    if first.stabilizable is not True:
        return PmaxResult(0.0, "bisection", 0.0, 0.0, 0.0, unstable, steps=1,
                          note="not stabilizable even without dropouts (an unstable mode is uncontrollable)")
    lo, hi, steps = 0.0, 1.0, 1
    rad_lo, rad_hi = first.bound, None
    undecided = False
    while hi - lo > tol and steps < 200:
        mid = 0.5 * (lo + hi)
        verdict = bellman_verdict(t_u, b_u, mid, d)
        steps += 1
        if verdict.stabilizable is True:
            lo, rad_lo = mid, verdict.bound
        elif verdict.stabilizable is False:
            hi, rad_hi = mid, verdict.bound
        else:
            undecided = True  # mid is within rounding of p_max: the bracket is as tight as it gets
            break
    hi_txt = "p = 1 (no input ever arrives)" if rad_hi is None else f"radius >= {rad_hi:.12f} for every gain"
    note = (f"bisection on the {unstable}-dimensional unstable part with certified ends: lower p has a gain "
            f"with mean-square radius <= {rad_lo:.12f}, upper p: {hi_txt}")
    if undecided:
        note += "; stopped where the certificates meet rounding"
    return PmaxResult(0.5 * (lo + hi), "bisection", hi - lo, lo, hi, unstable, steps=steps,
                      certificate_radius=rad_lo, note=note)
