"""The fast path to ``p_max``: Newton on the boundary ``T_p(X) = X`` and Collatz-Wielandt certificates.

``p_max`` is where ``T_p(X) = min_K L_K^p(X)`` (Lemma 1's Riccati map with Q = R = 0,
``L_K^p(X) = Acl'X Acl + p(1-p) (A^dBK)'X(A^dBK)``) has the eigenvalue 1 with a PSD eigenvector.
Newton's method on ``T_p(X) = X, tr X = 1`` (derivatives at the minimising gain, by the envelope
theorem) converges quadratically; every PSD solution has ``p >= p_max``, so several starts are tried
(the p = 0 solution, the dominant modes' eigenvectors, power iteration with ``p`` re-tuned) and the
smallest kept. Then the bracket ``[p - delta, p + delta]`` is certified at both ends: the lower end
by an explicit gain with mean-square radius < 1 (:mod:`.riccati_oracle`); the upper end by a
Collatz-Wielandt bound ``T(X) >= lam X``, ``X >= 0`` (singular allowed), ``lam > 1``, which gives
``L_K^j(X) >= lam^j X`` for every gain, so no gain has radius < 1 (the range condition for a
singular X is checked to rounding; X is the eigenvector of T_p at ``p + delta``).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import eigh

from controller.design.pmax.riccati_oracle import compress_inputs, riccati_chain
from controller.design.riccati import (
    kron_self,
)


class HomogeneousMap:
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
            scale = max(float(np.linalg.norm(y)), 1e-300)
            # pseudo-inverse with the cut relative to ||Y||: rounding-level blocks count as zero
            ev, evec = np.linalg.eigh(0.5 * (y22 + y22.T))
            big = ev > 1e-12 * scale
            y22_pinv = (evec[:, big] / ev[big]) @ evec[:, big].T
            if np.linalg.norm(y12 - y12 @ y22 @ y22_pinv) > 1e-12 * scale:
                return -np.inf
            y11 = y11 - y12 @ y22_pinv @ y12.T
        return float(eigh(0.5 * (y11 + y11.T), np.diag(wr), eigvals_only=True)[0])

    def stabilizing_gain(self, x, p) -> tuple[float, np.ndarray | None]:
        """The best of the minimising gains at ``X + eps I`` (eps from 0 to 1e-3 tr X) at rate ``p``:
        ``(radius, K)``, ``(inf, None)`` if none has a finite radius. Regularising weights the
        directions a singular X ignores."""
        best: tuple[float, np.ndarray | None] = (np.inf, None)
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


def _newton_on_boundary(hom: HomogeneousMap, x, p: float, max_steps: int = 40):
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


def eigen_at(hom: HomogeneousMap, x, p: float, max_steps: int = 40):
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


def upper_bound_at(hom: HomogeneousMap, x, p: float) -> float:
    """A Collatz-Wielandt bound at ``p`` (every gain has mean-square radius >= it): from the boundary
    eigenvector ``x``, else from the eigenvector of ``T_p`` Newton finds near it."""
    bound = hom.lower_bound(x, p)
    if bound > 1.0:
        return bound
    x_p = eigen_at(hom, x, p)
    return bound if x_p is None else max(bound, hom.lower_bound(x_p, p))


def mode_starts(t_u: np.ndarray, count: int = 4) -> list[np.ndarray]:
    """PSD starting points ``Re(w w^H)`` from the left eigenvectors ``w`` of the unstable block, largest
    modulus first: when one mode decides p_max, the boundary eigenvector is close to its own."""
    vals, vecs = np.linalg.eig(t_u.T)
    order = np.argsort(-np.abs(vals))
    starts: list[np.ndarray] = []
    seen: list[complex] = []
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


def _boundary(hom: HomogeneousMap, x_start, hint_p: float | None = None, thorough: bool = False):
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
    from scipy.optimize import brentq  # here: scipy.optimize costs half a second of start-up, and a
    # scalar plant's p_max (the controller's, a design command's) is closed form and never needs it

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


def boundaries(hom: HomogeneousMap, p0, x_hint=None, p_hint: float | None = None):
    """Boundary estimates ``(X, p*, steps)`` (or None), cheapest first: from a hint; the smallest p*
    over the quick starts (the p = 0 solution and the dominant modes' own eigenvectors; every PSD
    boundary has p* >= p_max, so the smallest is the best); the thorough start."""
    if x_hint is not None and p_hint is not None:
        yield _boundary(hom, x_hint, p_hint)
    quick = [f for f in (_boundary(hom, start) for start in [p0, *mode_starts(hom.a)]) if f is not None]
    yield min(quick, key=lambda f: f[1]) if quick else None
    yield _boundary(hom, p0, thorough=True)


def boundary_by_newton(t_u, b_u, d, tol, p_solution):
    """Solve ``T_p(X) = X, tr X = 1`` for ``(X, p)`` by Newton's method from the starts of
    :func:`boundaries` (the next one when a boundary cannot be certified);
    then certify ``[p - delta, p + delta]``: the upper end by a Collatz-Wielandt bound, the lower end
    by a gain with radius < 1 (a minimiser at X, or Lemma 1's gain reached by :func:`riccati_chain`).
    Returns None when no start works, so the caller falls back to bisection;
    ``("estimate", p, steps)`` when X is too ill-conditioned for a bound."""
    b, _ = compress_inputs(b_u)
    n = t_u.shape[0]
    if n > 20 or b.shape[1] == 0:
        return None
    hom = HomogeneousMap(t_u, b, d)
    estimate, tried = None, []
    for found in boundaries(hom, p_solution):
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
        bound_hi = upper_bound_at(hom, x, p_hi)
        if bound_hi > 1.0:
            rad_lo = np.inf
            if kept.size == n:  # X > 0: its own minimiser often stabilizes already
                rad_lo, _ = hom.stabilizing_gain(x, p_lo)
            if not rad_lo < 1.0:  # Lemma 1's own gain at p_lo, by continuation from p = 0
                lower = riccati_chain(t_u, b_u, d, p_lo, p, p_solution)
                if lower is None:
                    return estimate  # p is not the dominant boundary, or too close to call
                rad_lo = lower[0]
            if rad_lo < 1.0:
                return "certified", p_lo, p_hi, rad_lo, bound_hi, steps
        half *= 2
        if half > 1e-2:
            return estimate
    return estimate
