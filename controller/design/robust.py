"""Theorem 3: certify a gain ``K`` for every dropout rate ``p`` in ``[0, p_hat]``.

The paper (Theorem 3, eq. (op01a)-(sos02), proof in Appendix A) asks for a matrix polynomial
``X(p) > 0`` with ``L_K(p, X(p)) > 0`` on the interval, where

    L_K(p, X) = X - [A_h + (1-p) B_h K]' X [A_h + (1-p) B_h K] - p(1-p) K'B_h'(A_h')^d X A_h^d B_h K,

written there in ``xi = p_hat/p - 1 >= 0`` and, with ``xi = t^2``, as two global SOS conditions.
Here the same positivity on the interval is certified directly (Lukacs / Markov): a univariate
matrix polynomial ``F`` of degree ``D`` is ``>= 0`` on ``[0, p_hat]`` iff

    D = 2k:   F = Z_k' W_1 Z_k + p (p_hat - p) Z_{k-1}' W_2 Z_{k-1},
    D = 2k+1: F = p Z_k' W_1 Z_k + (p_hat - p) Z_k' W_2 Z_k,        Z_k = [I; pI; ...; p^k I],

with ``W_i >= 0``: an SDP (cvxpy with Clarabel, else SCS) for ``F_1 = X(p) - I`` and
``F_2 = L_K(p, X(p)) - I`` (the paper's ``theta``, fixed to 1 by homogeneity), for degrees of ``X``
up to a bound. A feasible answer is re-checked on a fine grid of ``p`` before it counts.

A third method, exact for small plants: where the radius first reaches 1, ``I - L(p)`` is singular,
and ``L(p)`` is quadratic in ``p``, so ``p_fail`` is the smallest real root in [0, 1] of a quadratic
eigenvalue problem (:func:`exact_p_fail`).

The second method is independent: the mean-square radius ``rho(p)`` of ``X -> L'(X)`` (the
operator whose Lyapunov equation ``L_K = Q`` is) on ``[0, 1]``, scanned on a grid refined where
``rho`` comes near 1, and bisected at the first crossing: ``p_fail`` is the smallest ``p`` in
``[0, 1]`` with ``rho(p) >= 1``. The gain is certified on ``[0, p_hat]`` iff ``p_fail > p_hat``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from controller.design.riccati import check_loop_inputs, ms_radius


@dataclass(frozen=True)
class RobustResult:
    """``certified``: True iff every method that ran certifies (sweep, exact, SOS when available);
    ``p_fail``: smallest p in [0, 1] where K stops stabilizing (None if it never does);
    ``methods``: each method's own verdict and details."""

    certified: bool
    p_fail: float | None
    p_hat: float
    methods: dict = field(default_factory=dict)


def lyapunov_operator(A_h, B_h, K, p: float, d: int, X) -> np.ndarray:
    """``L_K(p, X)`` exactly as eq. (op01a)."""
    a, b, p, d, _, _ = check_loop_inputs(A_h, B_h, p, d)
    k = np.atleast_2d(np.asarray(K, dtype=float))
    acl = a + (1 - p) * b @ k
    nmat = np.linalg.matrix_power(a, d) @ b @ k
    return X - acl.T @ X @ acl - p * (1 - p) * nmat.T @ X @ nmat


def lyapunov_operator_rewritten(A_h, B_h, K, p: float, d: int, X) -> np.ndarray:
    """The Appendix's rewritten form of ``L_K(p, X)`` (proof of necessity of Theorem 3)."""
    a, b, p, d, _, _ = check_loop_inputs(A_h, B_h, p, d)
    k = np.atleast_2d(np.asarray(K, dtype=float))
    a0 = a + b @ k
    nmat = np.linalg.matrix_power(a, d) @ b @ k
    bk = b @ k
    return (X - (1 - p) * a0.T @ X @ a0 - p * a.T @ X @ a + p * (1 - p) * bk.T @ X @ bk
            - p * (1 - p) * nmat.T @ X @ nmat)


# --------------------------------------------------------------------------- sweep


def sweep_p_fail(A_h, B_h, K, d: int, grid: int = 201, tol: float = 1e-10) -> tuple[float | None, dict]:
    """Smallest ``p`` in [0, 1] with mean-square radius >= 1, by an adaptive scan and bisection."""

    def rho(p: float) -> float:
        return ms_radius(A_h, B_h, K, p, d)

    ps = list(np.linspace(0.0, 1.0, grid))
    values = [rho(p) for p in ps]
    evaluations = len(ps)
    # refine every cell where rho comes within 5% of 1 without crossing at the nodes, so a dip above 1
    # between two stable nodes is not missed
    for _ in range(6):
        new_ps, new_vals = [ps[0]], [values[0]]
        added = False
        for i in range(len(ps) - 1):
            p0, v0, p1, v1 = ps[i], values[i], ps[i + 1], values[i + 1]
            if v0 < 1.0 and v1 < 1.0 and max(v0, v1) > 0.95 and p1 - p0 > 1e-6:
                pm = 0.5 * (p0 + p1)
                new_ps.append(pm)
                new_vals.append(rho(pm))
                evaluations += 1
                added = True
            new_ps.append(p1)
            new_vals.append(v1)
        ps, values = new_ps, new_vals
        if not added:
            break
    first = next((i for i, v in enumerate(values) if v >= 1.0), None)
    info: dict[str, Any] = {"evaluations": evaluations, "rho_at_0": values[0], "max_rho_scanned": max(values)}
    if first is None:
        return None, info
    if first == 0:
        return 0.0, info
    lo, hi = ps[first - 1], ps[first]
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if rho(mid) >= 1.0:
            hi = mid
        else:
            lo = mid
        info["evaluations"] += 1
    info["bracket"] = [lo, hi]
    return hi, info


# --------------------------------------------------------------------------- exact crossings


def exact_p_fail(A_h, B_h, K, d: int, max_n: int = 12) -> tuple[float | None, dict]:
    """``p_fail`` from the quadratic eigenvalue problem ``det(I - L(p)) = 0``.

    The operator is a matrix polynomial in ``p``: with ``A_0 = A + BK``, ``A_1 = BK``, ``N = A^dBK``,
    ``L(p) = L_0 + p L_1 + p^2 L_2``, ``L_0 = A_0'(x)A_0'``, ``L_1 = N'(x)N' - A_0'(x)A_1' - A_1'(x)A_0'``,
    ``L_2 = A_1'(x)A_1' - N'(x)N'`` (Kronecker products). The radius is a real eigenvalue of ``L(p)``
    (positive map), so where it first reaches 1 the matrix ``I - L(p)`` is singular: if the radius at
    p = 0 is < 1, ``p_fail`` is the smallest real root in [0, 1]. Solved by a companion linearisation
    (generalized eigenvalues of size 2 n^2); ``n <= max_n`` only."""
    a, b, _, d, _, _ = check_loop_inputs(A_h, B_h, 0.0, d)
    k = np.atleast_2d(np.asarray(K, dtype=float))
    n = a.shape[0]
    if n > max_n:
        return None, {"verdict": "unavailable", "reason": f"n = {n} > {max_n} (size 2 n^2 eigenproblem)"}
    from scipy.linalg import eigvals

    a0, a1 = a + b @ k, b @ k
    nm = np.linalg.matrix_power(a, d) @ b @ k
    kr = np.kron
    l0 = kr(a0.T, a0.T)
    l1 = kr(nm.T, nm.T) - kr(a0.T, a1.T) - kr(a1.T, a0.T)
    l2 = kr(a1.T, a1.T) - kr(nm.T, nm.T)
    m = n * n
    eye = np.eye(m)
    c0, c1, c2 = eye - l0, -l1, -l2
    big_a = np.block([[np.zeros((m, m)), eye], [-c0, -c1]])
    big_b = np.block([[eye, np.zeros((m, m))], [np.zeros((m, m)), c2]])
    with np.errstate(divide="ignore", invalid="ignore"):
        roots = eigvals(big_a, big_b)
    real = sorted(float(r.real) for r in roots
                  if np.isfinite(r) and abs(r.imag) <= 1e-9 * (1 + abs(r)) and -1e-12 <= r.real <= 1 + 1e-12)
    rho0 = float(np.max(np.abs(np.linalg.eigvals(l0))))
    info = {"rho_at_0": rho0, "real_roots_in_0_1": real}
    if rho0 >= 1.0:
        return 0.0, info
    return (min(max(real[0], 0.0), 1.0) if real else None), info


# --------------------------------------------------------------------------- SOS / LMI


def _sos_on_interval(cp, coeffs: list, n: int, p_hat: float) -> list:
    """Constraints making ``sum_j coeffs[j] p^j >= 0`` on ``[0, p_hat]`` (Lukacs form)."""
    deg = len(coeffs) - 1
    cons = []

    def gram(k):
        w = cp.Variable((n * (k + 1), n * (k + 1)), symmetric=True)
        cons.append(w >> 0)
        return w

    def poly_of(w, k):
        # coefficients of Z_k' W Z_k: block (a, b) contributes to p^(a+b)
        out = [0 for _ in range(2 * k + 1)]
        for i in range(k + 1):
            for j in range(k + 1):
                out[i + j] = out[i + j] + w[i * n:(i + 1) * n, j * n:(j + 1) * n]
        return out

    target = [0 for _ in range(deg + 1)]
    if deg % 2 == 0:
        k = deg // 2
        s1 = poly_of(gram(k), k)
        for j, c in enumerate(s1):
            target[j] = target[j] + c
        if k >= 1:
            s2 = poly_of(gram(k - 1), k - 1)
            for j, c in enumerate(s2):  # times p (p_hat - p) = p_hat p - p^2
                target[j + 1] = target[j + 1] + p_hat * c
                target[j + 2] = target[j + 2] - c
    else:
        k = (deg - 1) // 2
        s1 = poly_of(gram(k), k)
        s2 = poly_of(gram(k), k)
        for j, c in enumerate(s1):  # times p
            target[j + 1] = target[j + 1] + c
        for j, c in enumerate(s2):  # times (p_hat - p)
            target[j] = target[j] + p_hat * c
            target[j + 1] = target[j + 1] - c
    for j in range(deg + 1):
        cons.append(coeffs[j] == target[j])
    return cons


def sos_certificate(A_h, B_h, K, p_hat: float, d: int, max_degree: int = 4) -> dict:
    """Search ``X(p)`` of degree 0..max_degree with ``X - I >= 0`` and ``L_K(p, X) - I >= 0`` on
    ``[0, p_hat]``. Returns ``{"verdict": "certified" | "not certified" | "unavailable", ...}``."""
    try:
        import cvxpy as cp
    except ImportError:
        return {"verdict": "unavailable", "reason": "cvxpy is not installed (pip install 'sdnloop[sos]')"}
    a, b, _, d, _, _ = check_loop_inputs(A_h, B_h, 0.0, d)
    k = np.atleast_2d(np.asarray(K, dtype=float))
    n = a.shape[0]
    a0 = a + b @ k
    a1 = b @ k  # Acl(p) = a0 - p a1
    nm = np.linalg.matrix_power(a, d) @ b @ k
    solvers = [s for s in ("CLARABEL", "SCS") if s in cp.installed_solvers()]
    if not solvers:
        return {"verdict": "unavailable", "reason": "no SDP solver (clarabel or scs) is installed"}
    eye = np.eye(n)
    tried: list[dict[str, Any]] = []
    for m in range(max_degree + 1):
        xs = [cp.Variable((n, n), symmetric=True) for _ in range(m + 1)]

        def coef(seq, j):
            return seq[j] if 0 <= j < len(seq) else 0

        f1 = [xs[j] - (eye if j == 0 else 0) for j in range(m + 1)]
        f2 = []
        for j in range(m + 3):
            xj, xj1, xj2 = coef(xs, j), coef(xs, j - 1), coef(xs, j - 2)
            term: int | np.ndarray = 0
            if not isinstance(xj, int):
                term = term + xj - a0.T @ xj @ a0
            if not isinstance(xj1, int):
                term = term + (a0.T @ xj1 @ a1 + a1.T @ xj1 @ a0) - nm.T @ xj1 @ nm
            if not isinstance(xj2, int):
                term = term - a1.T @ xj2 @ a1 + nm.T @ xj2 @ nm
            if j == 0:
                term = term - eye
            f2.append(term)
        cons = _sos_on_interval(cp, f1, n, p_hat) + _sos_on_interval(cp, f2, n, p_hat)
        problem = cp.Problem(cp.Minimize(0), cons)
        status = None
        for solver in solvers:
            try:
                problem.solve(solver=solver)
                status = problem.status
            except cp.error.SolverError:
                status = "solver error"
                continue
            break
        tried.append({"degree": m, "status": status})
        if status in ("optimal", "optimal_inaccurate"):
            coeffs: list[np.ndarray] = []
            for x in xs:
                assert x.value is not None  # every variable has a value once the solve is optimal
                coeffs.append(x.value)
            ok, worst = _verify(a, b, k, d, coeffs, p_hat)
            tried[-1]["grid_min_eig"] = worst
            if ok:
                return {"verdict": "certified", "degree": m, "solver": problem.solver_stats.solver_name,
                        "X_coefficients": [np.atleast_2d(c).tolist() for c in coeffs], "tried": tried,
                        "grid_min_eig": worst}
    return {"verdict": "not certified", "max_degree": max_degree, "tried": tried}


def _verify(a, b, k, d, coeffs, p_hat, points: int = 2001) -> tuple[bool, float]:
    """Re-check a solver's X(p): min eigenvalue of X(p) and of L_K(p, X(p)) on a grid of [0, p_hat]."""
    worst = np.inf
    for p in np.linspace(0.0, p_hat, points):
        x = sum(c * p ** j for j, c in enumerate(coeffs))
        e1 = np.linalg.eigvalsh(x).min()
        e2 = np.linalg.eigvalsh(lyapunov_operator(a, b, k, p, d, x)).min()
        worst = min(worst, e1, e2)
    return bool(worst > 0.0), float(worst)


# --------------------------------------------------------------------------- both


def robust_check(A_h, B_h, K, p_hat: float, d: int, use_sos: bool = True) -> RobustResult:
    """Theorem 3's test for a given gain: SOS/LMI certificate and the radius sweep."""
    check_loop_inputs(A_h, B_h, p_hat, d)
    p_fail, info = sweep_p_fail(A_h, B_h, K, d)
    sweep_ok = p_fail is None or p_fail > p_hat
    methods: dict[str, Any] = {
        "sweep": {"verdict": "certified" if sweep_ok else "not certified", "p_fail": p_fail, **info}}
    exact, exact_info = exact_p_fail(A_h, B_h, K, d)
    if exact_info.get("verdict") == "unavailable":
        methods["exact"] = exact_info
    else:
        exact_ok = exact is None or exact > p_hat
        methods["exact"] = {"verdict": "certified" if exact_ok else "not certified", "p_fail": exact,
                            **exact_info}
    if use_sos:
        methods["sos"] = sos_certificate(A_h, B_h, K, p_hat, d)
    # every method that ran must say "certified"; "agree" records whether they all said the same
    verdicts = [m["verdict"] for m in methods.values() if m.get("verdict") in ("certified", "not certified")]
    certified = all(v == "certified" for v in verdicts)
    methods["agree"] = len(set(verdicts)) == 1
    return RobustResult(certified=bool(certified), p_fail=p_fail, p_hat=float(p_hat), methods=methods)
