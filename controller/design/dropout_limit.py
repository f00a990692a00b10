"""Lemma 2 / Theorem 1: the largest dropout rate ``p_max`` at which the loop can still be stabilized.

Scalar plant (paper, proof of Theorem 1, citing Tan et al. 2015), with ``a = A_h = e^{Ah}``:

    p_max = 1 / (a^{2(d+1)} - a^{2d} + 1)   =   1 / (e^{2Ah(d+1)} - e^{2Ahd} + 1).

Independent derivation (checked in the tests): with ``u = k y`` the predictor state's second moment
obeys ``s+ = [(a + (1-p) b k)^2 + p(1-p) a^{2d} b^2 k^2] s``; minimising the bracket over ``k`` gives
``p a^{2d+2} / (1 - p + p a^{2d})``, which is < 1 iff ``p < p_max``.

Vector plants (the paper leaves them to Lemma 2's existence statement): with ``v = (1-p) u`` the
predictor system is ``y+ = A y + B v + w A^d B v``, ``var w = p/(1-p)``, increasing in ``p``, so the
stabilizable ``p`` form an interval ``[0, p_max)``. Two routes, both ending in a bracket:

1. Fast path. ``p_max`` is where ``T_p(X) = min_K L_K^p(X)`` (Lemma 1's Riccati map with Q = R = 0,
   ``L_K^p(X) = Acl'X Acl + p(1-p) (A^dBK)'X(A^dBK)``) has the eigenvalue 1 with a PSD eigenvector.
   Newton's method on ``T_p(X) = X, tr X = 1`` (derivatives at the minimising gain, by the envelope
   theorem) converges quadratically; every PSD solution has ``p >= p_max``, so several starts are
   tried (the p = 0 solution, the dominant modes' eigenvectors, power iteration with ``p`` re-tuned)
   and the smallest kept. Then the bracket ``[p - delta, p + delta]`` is certified at both ends: the
   lower end by an explicit gain with mean-square radius < 1 (Lemma 1's gain, by continuation from
   p = 0); the upper end by a Collatz-Wielandt bound ``T(X) >= lam X``, ``X >= 0`` (singular
   allowed), ``lam > 1``, which gives ``L_K^j(X) >= lam^j X`` for every gain, so no gain has radius
   < 1 (the range condition for a singular X is checked to rounding; X is the eigenvector of T_p at
   ``p + delta``).
2. Fallback (when Newton fails or the eigenvector is too ill-conditioned): bisection on ``p`` where
   "yes" means Lemma 1's Riccati (Q = I, R = I) converges with its checks and its gain has radius < 1
   (lower end certified by that gain), and "no" is either a Collatz-Wielandt bound on the Riccati
   iterate (``upper_certified``) or a recursion that did not settle within its budget (not a proof).

``accuracy`` is the bracket width. The tests check both routes against the scalar closed form,
Theorem 4 (decoupled plants), each other, and the Riccati on either side of ``p_max``.

One p instead of p_max (``certified_test``, used by ``controller.design.hset``): the same pieces decide
``p < p_max`` with a certificate either way (Lemma 1's gain at p, or a Collatz-Wielandt bound at the
eigenvector of T_p), a boundary estimate only choosing which to look for.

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
from scipy.optimize import brentq

from controller.design.riccati import (
    NotStabilizable,
    _check,
    _closed_loop,
    _Dare,
    _newton,
    _operator_radius,
    kron_self,
    solve_dare,
)

# eigenvalues with modulus below this count as stable (asymptotic mean-square stability)
_STABLE = 1.0 - 1e-10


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


def _bisect(a, b, d, unstable, tol, newton: bool = True) -> PmaxResult:
    t_u, b_u, _ = unstable_part(a, b)
    warm = _p0_solution(t_u, b_u, d)  # Lemma 1 at p = 0, the start of every route below
    if warm is None:
        return PmaxResult(0.0, "bisection", 0.0, 0.0, 0.0, unstable, steps=1,
                          note="not stabilizable even without dropouts (an unstable mode is uncontrollable)")
    if float(np.max(np.abs(np.linalg.eigvals(t_u)))) <= 1.0 + 1e-12:
        return PmaxResult(1.0, "bisection", 0.0, 1.0, 1.0, unstable,
                          note="marginal modes only (|lambda| = 1): every p < 1 is tolerated, p = 1 is not")
    fast = _boundary_by_newton(t_u, b_u, d, tol, warm) if newton else None
    if fast is not None and fast[0] == "estimate":
        # Newton found the boundary but its eigenvector gives no trustworthy bound: test Lemma 1's
        # Riccati just either side of it instead of bisecting from scratch
        _, p_star, steps = fast
        half = max(tol / 2, 1e-12)
        lower = _riccati_chain(t_u, b_u, d, p_star - half, p_star, warm)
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
    rad_lo = _radius_of(t_u, b_u, d, 0.0, _Dare(t_u, b_u, eye_n, eye_q, 0.0, d, False).gain(warm))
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


def _compress_inputs(b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(B_r, V)`` with ``B = B_r V'`` and ``B_r`` of full column rank: the same input directions."""
    if not np.any(b):
        return np.zeros((b.shape[0], 0)), np.zeros((b.shape[1], 0))
    u, s, vt = np.linalg.svd(b, full_matrices=False)
    r = int(np.sum(s > s[0] * 1e-12))
    return u[:, :r] * s[:r], vt[:r].T


class _Homogeneous:
    """``T_p(X) = min_K L_K^p(X)``, ``L_K^p(X) = Acl'X Acl + p(1-p) N'X N``, ``Acl = A + (1-p)BK``,
    ``N = A^dBK``: Lemma 1's Riccati map with Q = R = 0. ``p_max`` is the ``p`` at which ``T_p`` has
    the eigenvalue 1 with a PSD eigenvector."""

    def __init__(self, a, b, d):
        self.a, self.b, self.bd, self.n = a, b, np.linalg.matrix_power(a, d) @ b, a.shape[0]

    def gain(self, x, p):
        """A minimiser of ``L_K^p(X)`` over K. The boundary eigenvector is often singular (rank one when
        one real mode decides p_max), and so is ``phi`` then; every minimiser gives the same ``T_p(X)``,
        and the least-norm one keeps rounding in ``phi``'s null space from being amplified."""
        phi = (1 - p) ** 2 * (self.b.T @ x @ self.b) + p * (1 - p) * (self.bd.T @ x @ self.bd)
        return -np.linalg.lstsq(phi, (1 - p) * (self.b.T @ x @ self.a), rcond=1e-13)[0]

    def parts(self, k, p):
        return self.a + (1 - p) * self.b @ k, self.bd @ k

    def apply(self, k, p, x):
        acl, nm = self.parts(k, p)
        y = acl.T @ x @ acl + p * (1 - p) * (nm.T @ x @ nm)
        return 0.5 * (y + y.T)

    def radius(self, k, p) -> float:
        acl, nm = self.parts(k, p)
        op = kron_self(acl.T) + p * (1 - p) * kron_self(nm.T)
        return float(np.max(np.abs(np.linalg.eigvals(op))))

    def lower_bound(self, x, p) -> float:
        """Largest ``lam`` with ``T_p(X') >= lam X'``, ``X'`` = the PSD ``X`` with its rounding-level
        eigenvalues set to zero. A singular ``X'`` is allowed (Collatz-Wielandt needs only X' >= 0,
        X' != 0): with ``X' = U_r W U_r'`` and ``Y = T_p(X')`` in the basis ``[U_r, U_0]``, the
        condition is ``Y_11 - Y_12 Y_22^+ Y_21 >= lam W`` plus ``Y_12`` in the range of ``Y_22``
        (checked to rounding, 1e-12 relative). Every gain then has radius >= lam."""
        w, u = np.linalg.eigh(0.5 * (x + x.T))
        keep = w > 1e-10 * w.max()
        ur, wr, u0 = u[:, keep], w[keep], u[:, ~keep]
        xc = (ur * wr) @ ur.T
        phi = (1 - p) ** 2 * (self.b.T @ xc @ self.b) + p * (1 - p) * (self.bd.T @ xc @ self.bd)
        k = -np.linalg.lstsq(phi, (1 - p) * (self.b.T @ xc @ self.a), rcond=None)[0]
        y = self.apply(k, p, xc)
        y11 = ur.T @ y @ ur
        if u0.shape[1]:
            y12, y22 = ur.T @ y @ u0, u0.T @ y @ u0
            scale = max(np.linalg.norm(y), 1e-300)
            # pseudo-inverse with the cut relative to ||Y||: rounding-level blocks count as zero
            ev, evec = np.linalg.eigh(0.5 * (y22 + y22.T))
            big = ev > 1e-12 * scale
            y22_pinv = (evec[:, big] / ev[big]) @ evec[:, big].T
            if np.linalg.norm(y12 - y12 @ y22 @ y22_pinv) > 1e-12 * scale:
                return -np.inf
            y11 = y11 - y12 @ y22_pinv @ y12.T
        return float(eigh(0.5 * (y11 + y11.T), np.diag(wr), eigvals_only=True)[0])

    def stabilizing_gain(self, x, p) -> tuple[float, np.ndarray]:
        """The best of the minimising gains at ``X + eps I`` (eps from 0 to 1e-3 tr X) at rate ``p``:
        ``(radius, K)``. Regularising weights the directions a singular X ignores."""
        best = (np.inf, None)
        n = self.n
        for eps in (0.0, 1e-12, 1e-10, 1e-8, 1e-6, 1e-4, 1e-3):
            try:
                k = self.gain(x + eps * np.trace(x) * np.eye(n) / n, p)
            except np.linalg.LinAlgError:
                continue
            rad = self.radius(k, p)
            if rad < best[0]:
                best = (rad, k)
        return best


def _gain_at(t_u, b_u, d, p: float, start, k_start=None, tol: float = 1e-10):
    """Lemma 1's solution (Q = I, R = I) at ``p`` by Newton-Kleinman from the gain of ``start`` (a
    solution at a nearby p, or for a nearby plant), else from ``k_start``: ``(P, K)`` with K the gain
    of P, or None if neither starting gain stabilizes. Every iterate is an exact policy evaluation whose
    positive definite cost proves that its gain stabilizes."""
    n, q = t_u.shape[0], b_u.shape[1]
    dare = _Dare(t_u, b_u, np.eye(n), np.eye(q), p, d, False)
    starts = [dare.gain(np.asarray(start, dtype=float))]
    if k_start is not None:
        starts.append(k_start)
    for k0 in starts:
        try:
            x, _ = _newton(dare, k0, tol, max_steps=20)
        except (np.linalg.LinAlgError, ValueError):
            continue
        if np.all(np.isfinite(x)):
            return x, dare.gain(x)
    return None


def _radius_of(t_u, b_u, d, p: float, k) -> float:
    acl, noise = _closed_loop(t_u, b_u, k, p, d)
    return _operator_radius(acl, noise, p * (1.0 - p))


def _riccati_chain(t_u, b_u, d, p_target: float, p_ref: float, start, max_steps: int = 48):
    """Lemma 1's gain (Q = I, R = I) at ``p_target``, reached from its solution ``start`` at p = 0 by
    continuation: each step closes the gap ``p_ref - p`` (``p_ref`` >= p_target, the boundary estimate)
    by ``ratio`` and runs Newton-Kleinman (:func:`_gain_at`) from the last solution; a step whose
    starting gain does not stabilize is retried with a smaller ratio. Returns ``(radius, K, P)`` with
    the mean-square radius of the final gain at ``p_target``, or None."""
    p_now, x_now, k_now = 0.0, np.asarray(start, dtype=float), None
    ratio = 10.0
    for _ in range(max_steps):
        p_next = min(p_target, p_ref - (p_ref - p_now) / ratio) if p_ref > p_target else p_target
        # the same gain on v = (1-p)u as a second start: its loop gets no worse as p falls
        k_v = None if k_now is None else k_now * (1.0 - p_now) / (1.0 - p_next)
        # intermediate steps only carry a gain forward: a loose tolerance is enough
        found = _gain_at(t_u, b_u, d, p_next, x_now, k_v, 1e-10 if p_next >= p_target else 1e-6)
        if found is None:
            ratio = ratio ** 0.5
            if ratio < 1.01 or p_ref <= p_target:
                return None
            continue
        p_now, (x_now, k_now) = p_next, found
        if p_now >= p_target:
            return _radius_of(t_u, b_u, d, p_now, k_now), k_now, x_now
        ratio = min(10.0, ratio * ratio)
    return None


def _newton_on_boundary(hom: _Homogeneous, x, p: float, max_steps: int = 40):
    """Newton's method on ``T_p(X) = X, tr X = 1`` for ``(X, p)`` (derivatives at the minimising gain,
    envelope theorem). Returns ``(X, p, steps)`` once the residual is at rounding level with X PSD to
    rounding and 0 < p < 1, else None."""
    n = hom.n
    eye_n = np.eye(n)
    x = 0.5 * (x + x.T) / np.trace(x)
    for steps in range(1, max_steps + 1):
        k = hom.gain(x, p)
        acl, nm = hom.parts(k, p)
        c = p * (1 - p)
        resid = hom.apply(k, p, x) - x
        if np.linalg.norm(resid) <= 1e-14 and steps > 1:
            break
        jac_x = kron_self(acl.T) + c * kron_self(nm.T) - np.eye(n * n)
        bk = hom.b @ k
        dp = -(bk.T @ x @ acl + acl.T @ x @ bk) + (1 - 2 * p) * (nm.T @ x @ nm)
        jac = np.zeros((n * n + 1, n * n + 1))
        jac[:n * n, :n * n] = jac_x
        jac[:n * n, -1] = dp.ravel()
        jac[-1, :n * n] = eye_n.ravel()
        rhs = -np.concatenate([resid.ravel(), [np.trace(x) - 1.0]])
        step = np.linalg.lstsq(jac, rhs, rcond=None)[0]
        # damped when the step would leave 0 < p < 1 (p is close to 1 for small h, to 0 for large h)
        scale = 1.0
        while not 0.0 < p + scale * step[-1] < 1.0:
            scale *= 0.5
            if scale < 1e-12:
                return None
        x = x + scale * step[:-1].reshape(n, n)
        x = 0.5 * (x + x.T)
        p = p + scale * step[-1]
        if not np.all(np.isfinite(x)):
            return None
        if scale * np.linalg.norm(step) < 1e-13:
            break
    resid = hom.apply(hom.gain(x, p), p, x) - x
    w = np.linalg.eigvalsh(x)
    if not (np.linalg.norm(resid) <= 1e-9 and w.max() > 0 and w.min() >= -1e-9 * w.max()):
        return None
    return x, p, steps


def _eigen_at(hom: _Homogeneous, x, p: float, max_steps: int = 40):
    """Newton's method on ``T_p(X) = mu X, tr X = 1`` for ``(X, mu)`` at a fixed ``p``, from ``x`` (the
    boundary eigenvector): above the boundary mu > 1 and this X gives a Collatz-Wielandt bound near mu.
    (The boundary eigenvector itself gives only ``T_p(X) >= X`` when q < n: raising p adds a term of
    rank <= q.) Returns the PSD ``X`` or None."""
    n = hom.n
    eye_n = np.eye(n)
    c = p * (1 - p)
    x = 0.5 * (x + x.T) / np.trace(x)
    mu = float(np.trace(hom.apply(hom.gain(x, p), p, x)))
    try:
        for steps in range(1, max_steps + 1):
            k = hom.gain(x, p)
            acl, nm = hom.parts(k, p)
            resid = hom.apply(k, p, x) - mu * x
            if np.linalg.norm(resid) <= 1e-14 * max(1.0, mu) and steps > 1:
                break
            jac = np.zeros((n * n + 1, n * n + 1))
            jac[:n * n, :n * n] = kron_self(acl.T) + c * kron_self(nm.T) - mu * np.eye(n * n)
            jac[:n * n, -1] = -x.ravel()
            jac[-1, :n * n] = eye_n.ravel()
            rhs = -np.concatenate([resid.ravel(), [np.trace(x) - 1.0]])
            step = np.linalg.lstsq(jac, rhs, rcond=None)[0]
            x = x + step[:-1].reshape(n, n)
            x = 0.5 * (x + x.T)
            mu = mu + step[-1]
            if not np.all(np.isfinite(x)):
                return None
            if np.linalg.norm(step) < 1e-13:
                break
    except (np.linalg.LinAlgError, ValueError):
        return None
    w = np.linalg.eigvalsh(x)
    if not (w.max() > 0 and w.min() >= -1e-9 * w.max()):
        return None
    return x


def _upper_bound_at(hom: _Homogeneous, x, p: float) -> float:
    """A Collatz-Wielandt bound at ``p`` (every gain has mean-square radius >= it): from the boundary
    eigenvector ``x``, else from the eigenvector of ``T_p`` Newton finds near it."""
    bound = hom.lower_bound(x, p)
    if bound > 1.0:
        return bound
    x_p = _eigen_at(hom, x, p)
    return bound if x_p is None else max(bound, hom.lower_bound(x_p, p))


def _mode_starts(t_u: np.ndarray, count: int = 4) -> list[np.ndarray]:
    """PSD starting points ``Re(w w^H)`` from the left eigenvectors ``w`` of the unstable block, largest
    modulus first: when one mode decides p_max, the boundary eigenvector is close to its own."""
    vals, vecs = np.linalg.eig(t_u.T)
    order = np.argsort(-np.abs(vals))
    starts, seen = [], []
    for i in order:
        if any(abs(vals[i] - np.conj(v)) < 1e-12 * max(1.0, abs(v)) for v in seen):
            continue  # the conjugate of a mode already taken gives the same start
        seen.append(vals[i])
        w = vecs[:, i]
        x = np.outer(w.real, w.real) + np.outer(w.imag, w.imag)
        starts.append(x / np.trace(x))
        if len(starts) == count:
            break
    return starts


def _boundary(hom: _Homogeneous, x_start, hint_p: float | None = None, thorough: bool = False):
    """``(X, p, steps)`` on the boundary ``T_p(X) = X``, or None.

    Any PSD solution is an upper bound on p_max (if ``T_p(X) = X`` then ``L_K(X) >= X`` for every
    gain, so none has radius < 1), but only the dominant one is p_max itself. Starts: with ``hint_p``
    (a boundary found for a nearby plant, ``x_start`` its eigenvector) Newton starts there; otherwise
    at ``x_start`` with p matched to it by one root-find (quick), or, with ``thorough``, after power
    iteration on T_p with p re-tuned every few steps so that T_p keeps the trace (tr T_p(X) is
    increasing in p), which approaches the dominant boundary eigenpair linearly."""
    if hint_p is not None and 0.0 < hint_p < 1.0 and not thorough:
        found = _newton_on_boundary(hom, x_start, hint_p)
        if found is not None:
            return found
    x = np.asarray(x_start, dtype=float)
    x = x / np.trace(x)
    p = 0.5
    try:
        for _ in range(12 if thorough else 1):
            def gap(q, x=x):
                return np.trace(hom.apply(hom.gain(x, q), q, x)) - 1.0

            # p_max can be far below 1e-10 for large h (and within 1e-6 of 1 for small h)
            if gap(1e-300) >= 0 or gap(1 - 1e-12) <= 0:
                return None
            p = brentq(gap, 1e-300, 1 - 1e-12, xtol=1e-300)
            for _ in range(25 if thorough else 0):
                y = hom.apply(hom.gain(x, p), p, x)
                x = y / np.trace(y)
        return _newton_on_boundary(hom, x, p)
    except (np.linalg.LinAlgError, ValueError):
        return None


def _boundaries(hom: _Homogeneous, p0, x_hint=None, p_hint: float | None = None):
    """Boundary estimates ``(X, p*, steps)`` (or None), cheapest first: from a hint; the smallest p*
    over the quick starts (the p = 0 solution and the dominant modes' own eigenvectors; every PSD
    boundary has p* >= p_max, so the smallest is the best); the thorough start."""
    if x_hint is not None and p_hint is not None:
        yield _boundary(hom, x_hint, p_hint)
    quick = [f for f in (_boundary(hom, start) for start in [p0, *_mode_starts(hom.a)]) if f is not None]
    yield min(quick, key=lambda f: f[1]) if quick else None
    yield _boundary(hom, p0, thorough=True)


def _boundary_by_newton(t_u, b_u, d, tol, p_solution):
    """Solve ``T_p(X) = X, tr X = 1`` for ``(X, p)`` by Newton's method from the starts of
    :func:`_boundaries` (the next one when a boundary cannot be certified);
    then certify ``[p - delta, p + delta]``: the upper end by a Collatz-Wielandt bound, the lower end
    by a gain with radius < 1 (a minimiser at X, or Lemma 1's gain reached by :func:`_riccati_chain`).
    Returns None when no start works, so the caller falls back to bisection;
    ``("estimate", p, steps)`` when X is too ill-conditioned for a bound."""
    b, _ = _compress_inputs(b_u)
    n = t_u.shape[0]
    if n > 20 or b.shape[1] == 0:
        return None
    hom = _Homogeneous(t_u, b, d)
    estimate, tried = None, []
    for found in _boundaries(hom, p_solution):
        if found is None or any(abs(found[1] - q) <= 1e-13 for q in tried):
            continue
        tried.append(found[1])
        out = _certify_bracket(hom, t_u, b_u, d, tol, p_solution, *found)
        if out[0] == "certified":
            return out
        estimate = estimate or out
    return estimate


def _certify_bracket(hom, t_u, b_u, d, tol, p_solution, x, p, steps):
    """``("certified", p_lo, p_hi, radius_lo, bound_hi, steps)`` for the boundary estimate ``(x, p)``,
    the half-width doubled from ``tol / 2`` until both ends hold; else ``("estimate", p, steps)``."""
    n = hom.n
    w = np.linalg.eigvalsh(x)
    kept = w[w > 1e-10 * w.max()]
    estimate = ("estimate", p, steps)
    if kept.max() / kept.min() > 1e8:
        return estimate  # the eigenvector is too ill-conditioned on its range for a trustworthy bound
    half = max(tol / 2, 1e-12)
    for _ in range(20):
        p_lo, p_hi = p - half, p + half
        if p_lo <= 0.0 or p_hi >= 1.0:
            return estimate
        bound_hi = _upper_bound_at(hom, x, p_hi)
        if bound_hi > 1.0:
            rad_lo = np.inf
            if kept.size == n:  # X > 0: its own minimiser often stabilizes already
                rad_lo, _ = hom.stabilizing_gain(x, p_lo)
            if not rad_lo < 1.0:  # Lemma 1's own gain at p_lo, by continuation from p = 0
                lower = _riccati_chain(t_u, b_u, d, p_lo, p, p_solution)
                if lower is None:
                    return estimate  # p is not the dominant boundary, or too close to call
                rad_lo = lower[0]
            if rad_lo < 1.0:
                return "certified", p_lo, p_hi, rad_lo, bound_hi, steps
        half *= 2
        if half > 1e-2:
            return estimate
    return estimate


@dataclass(frozen=True)
class TestHint:
    """What one :func:`certified_test` leaves for the next one on a nearby plant, in the plant's own
    coordinates (so a change of Schur basis between plants does not matter): the boundary eigenvector
    ``x`` and its ``p_star``, and Lemma 1's solution ``riccati`` at the last p tested (either may be
    None). Only starting points: every verdict is certified afresh."""

    x: np.ndarray | None = None
    p_star: float | None = None
    riccati: np.ndarray | None = None


@dataclass(frozen=True)
class StabilityTest:
    """Is the loop stabilizable at this one ``p``, with the evidence.

    ``stabilizable``: True (a gain with mean-square radius ``radius`` < 1), False (``bound``: every
    gain has mean-square radius >= bound, a Collatz-Wielandt bound > 1, or no input reaches an
    unstable mode), None (undecided: p within rounding of p_max, or budgets exhausted). ``boundary``:
    the estimate of p_max used (None if none was computed); ``gain``: with True, the certifying gain
    (q x n, on the predicted state of the whole plant, zero on the stable modes); ``hint``: starting
    points for the test of a nearby plant (:class:`TestHint`).
    """

    stabilizable: bool | None
    p: float
    method: str
    radius: float | None = None
    bound: float | None = None
    boundary: float | None = None
    gain: np.ndarray | None = None
    hint: TestHint | None = None


def _p0_solution(t_u, b_u, d):
    """Lemma 1's Riccati (Q = I, R = I) at p = 0, i.e. the standard DARE: the start of every route."""
    from scipy.linalg import solve_discrete_are

    n, q = t_u.shape[0], b_u.shape[1]
    try:
        x = solve_discrete_are(t_u, b_u, np.eye(n), np.eye(q))
        if np.all(np.isfinite(x)) and np.linalg.eigvalsh(0.5 * (x + x.T)).min() > 0:
            return 0.5 * (x + x.T)
    except (np.linalg.LinAlgError, ValueError):
        pass
    ok, _, _, x = stabilizable(t_u, b_u, 0.0, d)
    return x if ok else None


def certified_test(A_h, B_h, p: float, d: int, *, hint: TestHint | None = None) -> StabilityTest:
    """Decide ``p < p_max(A_h, B_h, d)`` with a certificate either way, without computing p_max.

    On the unstable part (``unstable_part``), certificates are looked for in this order:
    1. from ``hint`` (a nearby plant's test): Newton-Kleinman at p from its Riccati solution (a gain
       with mean-square radius < 1), and the eigenvector of T_p near its boundary eigenvector (a
       Collatz-Wielandt bound > 1);
    2. the boundary ``T_p*(X) = X`` by Newton (from the hint, else a quick start from the p = 0
       solution, else the thorough power-iteration start). Any PSD boundary eigenvector has
       p* >= p_max, so for p > p* a Collatz-Wielandt bound at p is looked for; for p < p*, Lemma 1's
       gain at p by continuation from p = 0 (if that fails, p* may be a non-dominant boundary, and the
       thorough start is tried);
    3. the plain Riccati test ``stabilizable`` at p (a gain, a Collatz-Wielandt bound on its iterate,
       or undecided).
    The estimate p* only chooses which certificate to look for; the verdict rests on the certificate.
    """
    a, b, p, d, _, _ = _check(A_h, B_h, p, d)
    t_u, b_u, z = unstable_part(a, b)
    n_u = t_u.shape[0]
    if n_u == 0:
        rho = float(np.max(np.abs(np.linalg.eigvals(a)))) if a.size else 0.0
        return StabilityTest(True, p, "trivial-stable", radius=rho * rho)
    rho_u = float(np.max(np.abs(np.linalg.eigvals(t_u))))
    b_r, _ = _compress_inputs(b_u)
    if p >= 1.0 or b_r.shape[1] == 0:  # no input ever reaches the unstable modes: radius rho_u^2 >= 1
        return StabilityTest(False, p, "no input", bound=rho_u * rho_u)
    z_u = z[:, a.shape[0] - n_u:]
    if n_u > 20:
        return _riccati_test(t_u, b_u, z_u, p, d, "Riccati test")
    hom = _Homogeneous(t_u, b_r, d)
    hint = hint or TestHint()

    def into(m):  # plant coordinates -> this unstable part's Schur coordinates
        return None if m is None else z_u.T @ np.asarray(m, dtype=float) @ z_u

    def out(m):
        return z_u @ m @ z_u.T

    def yes(radius, riccati, k_u, method, p_star=hint.p_star, x=hint.x):
        # the lifted gain [0, K_u] Z' gives the whole loop the radius max(radius, rho(T_s)^2)
        return StabilityTest(True, p, method, radius=radius, boundary=p_star, gain=k_u @ z_u.T,
                             hint=TestHint(x, p_star, out(riccati)))

    def no(bound, method, p_star=hint.p_star, x=hint.x):
        return StabilityTest(False, p, method, bound=bound, boundary=p_star,
                             hint=TestHint(x, p_star, hint.riccati))

    ric_hint, x_hint = into(hint.riccati), into(hint.x)
    if x_hint is not None and not np.trace(x_hint) > 1e-9 * max(np.trace(hint.x), 1e-300):
        x_hint = None  # the hint's eigenvector lies (almost) in this plant's stable part
    if ric_hint is not None:
        found = _gain_at(t_u, b_u, d, p, ric_hint)
        if found is not None:
            radius = _radius_of(t_u, b_u, d, p, found[1])
            if radius < 1.0:
                return yes(radius, found[0], found[1], "Newton-Kleinman from a nearby solution")
    if x_hint is not None and hint.p_star is not None and p > hint.p_star:
        x_p = _eigen_at(hom, x_hint, p)
        bound = -np.inf if x_p is None else hom.lower_bound(x_p, p)
        if bound > 1.0:
            return no(bound, "Collatz-Wielandt near a nearby boundary eigenvector")
    p0 = _p0_solution(t_u, b_u, d)
    if p0 is None:
        return _riccati_test(t_u, b_u, z_u, p, d, "Riccati test")
    if rho_u <= 1.0 + 1e-12:  # marginal modes only: p_max = 1
        chain = _riccati_chain(t_u, b_u, d, p, 1.0, p0)
        if chain is not None and chain[0] < 1.0:
            return yes(chain[0], chain[2], chain[1], "Riccati continuation", 1.0, None)
        return _riccati_test(t_u, b_u, z_u, p, d, "Riccati test")
    fallback, tried = "Riccati test", []
    for found in _boundaries(hom, p0, x_hint, hint.p_star):
        if found is None or any(abs(found[1] - q) <= 1e-13 for q in tried):
            continue
        x, p_star, _ = found
        tried.append(p_star)
        x_out = out(x)
        if p > p_star:  # p_star >= p_max for any PSD boundary eigenvector: look for a "no"
            bound = _upper_bound_at(hom, x, p)
            if bound > 1.0:
                return no(bound, "Collatz-Wielandt at the boundary eigenvector", p_star, x_out)
        elif p < p_star:
            chain = _riccati_chain(t_u, b_u, d, p, p_star, p0)
            if chain is not None and chain[0] < 1.0:
                return yes(chain[0], chain[2], chain[1], "Riccati continuation", p_star, x_out)
        # no certificate: p within rounding of p_star, or p_star is a non-dominant boundary
        estimates = ", ".join(f"{q:.12g}" for q in tried)
        fallback = f"Riccati test (boundary estimates {estimates} gave no certificate)"
    if not tried:  # no boundary found: the eigenvector of T_p itself, from the same quick starts
        for start in [p0 / np.trace(p0), *_mode_starts(t_u)]:
            x_p = _eigen_at(hom, start, p)
            bound = -np.inf if x_p is None else hom.lower_bound(x_p, p)
            if bound > 1.0:
                return no(bound, "Collatz-Wielandt at the eigenvector of T_p")
    return _riccati_test(t_u, b_u, z_u, p, d, fallback)


def _riccati_test(t_u, b_u, z_u, p: float, d: int, method: str) -> StabilityTest:
    ok, info, k_u, _ = stabilizable(t_u, b_u, p, d)
    if ok:
        return StabilityTest(True, p, method, radius=float(info), gain=k_u @ z_u.T)
    return StabilityTest(False if info is True else None, p, method)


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
