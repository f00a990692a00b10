"""Lemma 1's Riccati as the "yes" side of ``p < p_max``, on the plant's unstable modes only.

Only the unstable modes matter: in a real Schur basis with the stable eigenvalues first,
``A = Z [[T_s, T_su], [0, T_u]] Z'``, the unstable block ``y_u+ = T_u y_u + B_u v + w T_u^d B_u v``
does not see the stable one, and a gain ``[0, K_u] Z'`` gives the full loop the mean-square radius
``max(radius_u, rho(T_s)^2)``. So every test runs on ``(T_u, B_u)``, whose size is the number of
unstable modes. Marginal modes (``|lambda| = 1``) count as unstable. A gain whose mean-square radius
is < 1 certifies ``p < p_max``; the gains are continued from ``p = 0``.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import schur

from controller.design.riccati import (
    NotStabilizable,
    RiccatiMap,
    closed_loop,
    newton_kleinman,
    operator_radius,
    solve_dare,
)

# eigenvalues with modulus below this count as stable (asymptotic mean-square stability)
STABLE = 1.0 - 1e-10


def unstable_part(A_h, B_h) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(T_u, B_u, Z)``: the unstable block of a real Schur form with the stable eigenvalues first."""
    a = np.asarray(A_h, dtype=float)
    b = np.asarray(B_h, dtype=float)
    t, z, n_stable = schur(a, output="real", sort=lambda re, im: math.hypot(re, im) < STABLE)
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


def compress_inputs(b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(B_r, V)`` with ``B = B_r V'`` and ``B_r`` of full column rank: the same input directions."""
    if not np.any(b):
        return np.zeros((b.shape[0], 0)), np.zeros((b.shape[1], 0))
    u, s, vt = np.linalg.svd(b, full_matrices=False)
    r = int(np.sum(s > s[0] * 1e-12))
    return u[:, :r] * s[:r], vt[:r].T


def gain_at(t_u, b_u, d, p: float, start, k_start=None, tol: float = 1e-10):
    """Lemma 1's solution (Q = I, R = I) at ``p`` by Newton-Kleinman from the gain of ``start`` (a
    solution at a nearby p, or for a nearby plant), else from ``k_start``: ``(P, K)`` with K the gain
    of P, or None if neither starting gain stabilizes. Every iterate is an exact policy evaluation whose
    positive definite cost proves that its gain stabilizes."""
    n, q = t_u.shape[0], b_u.shape[1]
    dare = RiccatiMap(t_u, b_u, np.eye(n), np.eye(q), p, d, False)
    starts = [dare.gain(np.asarray(start, dtype=float))]
    if k_start is not None:
        starts.append(k_start)
    for k0 in starts:
        try:
            x, _ = newton_kleinman(dare, k0, tol, max_steps=20)
        except (np.linalg.LinAlgError, ValueError):
            continue
        if np.all(np.isfinite(x)):
            return x, dare.gain(x)
    return None


def radius_of(t_u, b_u, d, p: float, k) -> float:
    acl, noise = closed_loop(t_u, b_u, k, p, d)
    return operator_radius(acl, noise, p * (1.0 - p))


def riccati_chain(t_u, b_u, d, p_target: float, p_ref: float, start, max_steps: int = 48):
    """Lemma 1's gain (Q = I, R = I) at ``p_target``, reached from its solution ``start`` at p = 0 by
    continuation: each step closes the gap ``p_ref - p`` (``p_ref`` >= p_target, the boundary estimate)
    by ``ratio`` and runs Newton-Kleinman (:func:`gain_at`) from the last solution; a step whose
    starting gain does not stabilize is retried with a smaller ratio. Returns ``(radius, K, P)`` with
    the mean-square radius of the final gain at ``p_target``, or None."""
    p_now, x_now, k_now = 0.0, np.asarray(start, dtype=float), None
    ratio = 10.0
    for _ in range(max_steps):
        p_next = min(p_target, p_ref - (p_ref - p_now) / ratio) if p_ref > p_target else p_target
        # the same gain on v = (1-p)u as a second start: its loop gets no worse as p falls
        k_v = None if k_now is None else k_now * (1.0 - p_now) / (1.0 - p_next)
        # intermediate steps only carry a gain forward: a loose tolerance is enough
        found = gain_at(t_u, b_u, d, p_next, x_now, k_v, 1e-10 if p_next >= p_target else 1e-6)
        if found is None:
            ratio = ratio ** 0.5
            if ratio < 1.01 or p_ref <= p_target:
                return None
            continue
        p_now, (x_now, k_now) = p_next, found
        if p_now >= p_target:
            return radius_of(t_u, b_u, d, p_now, k_now), k_now, x_now
        ratio = min(10.0, ratio * ratio)
    return None


def p0_solution(t_u, b_u, d):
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
