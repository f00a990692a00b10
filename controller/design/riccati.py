"""Lemma 1: the delay-dependent DARE, the gain on the predicted state, the DLE, mean-square radius.

The paper (Lemma 1, eq. (dare01)-(gare02)) states, with ``A = A_h``, ``B = B_h``, ``c = p(1-p)``,

    P   = A'PA + Q - L' Phi^{-1} L,          L = (1-p) B'PA,
    Phi = (1-p)^2 B'PB + c B'(A')^d P A^d B + sum_i c B'(A')^i Q A^i B + R,
    u_k = K xhat_{k+d|k-1},  K = -Phi^{-1} L,
    xhat_{k+d|k-1} = A^d x_k + (1-p) sum_{i<d} A^i B u_{k-i-1}.

The paper prints the Q-sum over ``i = 0..d``. The exact LQ problem on the augmented state
``z_k = [x_k, u_{k-d}, ..., u_{k-1}]`` (see :mod:`controller.design.augmented`) gives the same gain only
when the sum runs over ``i = 0..d-1``: ``x_{k+d} - xhat_{k+d|k-1}`` holds the ``d`` dropout
innovations ``w_{k-i-1} A^i B u_{k-i-1}``, ``i < d``, each costing ``c u'B'(A')^i Q A^i B u``.
So this module uses ``i = 0..d-1``; ``paper_printed=True`` reproduces the printed form for comparison.

Why the DARE is one of a delay-free system: ``y_k = xhat_{k+d|k-1}`` obeys
``y_{k+1} = A y_k + (1-p) B u_k + w_{k-d} A^d B u_{k-d}``; with ``u = K y`` its second moment
``Y_{k+1} = Acl Y_k Acl' + c A^d B K Y_{k-d} K'B'(A')^d`` is a positive system, stable iff the
mean-square operator ``X -> Acl'X Acl + c (A^dBK)' X (A^dBK)`` has spectral radius < 1
(:func:`ms_radius`), independently of the delay. The DLE (eq. (dle)) is that operator's Lyapunov
equation (:func:`solve_dle`).

Solver: value iteration (the Riccati recursion from ``P = 0``, monotone, converges iff the loop is
stabilizable) until its gain stabilizes in the mean square, then Newton-Kleinman (exact policy
evaluation through the generalized Lyapunov equation) to machine precision. The DARE residual and
the mean-square radius of the returned gain are checked, never assumed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import LinAlgError, eigh, eigvals, get_lapack_funcs, schur

from sdnloop.errors import InputError, SdnloopError


class NotStabilizable(SdnloopError):
    """The DARE has no stabilizing solution (the loop cannot be stabilized in the mean square).

    ``certified`` is True when the message carries a proof (a Collatz-Wielandt bound > 1), False
    when the Riccati recursion merely failed to settle within its budget.
    """

    def __init__(self, message: str, certified: bool = False):
        super().__init__(message)
        self.certified = certified


@dataclass(frozen=True)
class DareSolution:
    """A checked solution of Lemma 1's DARE.

    ``K`` acts on the predicted state ``xhat_{k+d|k-1}``; ``residual`` is
    ``||P - Ricc(P)||_F / max(1, ||P||_F)``; ``ms_radius`` is the closed loop's mean-square radius.
    """

    P: np.ndarray
    K: np.ndarray
    Phi: np.ndarray
    L: np.ndarray
    p: float
    d: int
    residual: float
    ms_radius: float
    iterations: int
    newton_steps: int
    method: str


# --------------------------------------------------------------------------- inputs


def check_loop_inputs(A_h, B_h, p: float, d: int, Q=None, R=None):
    """``(A_h, B_h, p, d, Q, R)`` as float arrays and numbers, or :class:`InputError` naming the bad
    one (shapes, finiteness, ``p`` in [0, 1], ``d >= 1``); ``Q``, ``R`` default to identities."""
    a = np.asarray(A_h, dtype=float)
    b = np.asarray(B_h, dtype=float)
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise InputError(f"A_h: expected a square matrix (n x n), got shape {a.shape}")
    n = a.shape[0]
    if b.ndim != 2 or b.shape[0] != n:
        raise InputError(f"B_h: expected a {n} x q matrix, got shape {b.shape}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise InputError("A_h, B_h: entries must be finite numbers (no NaN or infinity)")
    if isinstance(p, bool) or not math.isfinite(float(p)) or not 0.0 <= float(p) <= 1.0:
        raise InputError(f"p: expected a dropout probability in [0, 1], got {p!r}")
    if isinstance(d, bool) or int(d) != d or int(d) < 1:
        raise InputError(f"d: expected an integer >= 1, got {d!r}")
    q = b.shape[1]
    qm = np.eye(n) if Q is None else np.asarray(Q, dtype=float)
    rm = np.eye(q) if R is None else np.asarray(R, dtype=float)
    if qm.shape != (n, n):
        raise InputError(f"Q: expected a {n} x {n} matrix, got shape {qm.shape}")
    if rm.shape != (q, q):
        raise InputError(f"R: expected a {q} x {q} matrix, got shape {rm.shape}")
    return a, b, float(p), int(d), qm, rm


def predictor_map(A_h, B_h, p: float, d: int) -> np.ndarray:
    """The n x (n + d q) matrix M with ``xhat_{k+d|k-1} = M z_k``, ``z_k = [x_k, u_{k-d}, ..., u_{k-1}]``.

    ``M = [A^d, (1-p) A^{d-1} B, (1-p) A^{d-2} B, ..., (1-p) B]`` (Lemma 1's predictor).
    """
    a, b, p, d, _, _ = check_loop_inputs(A_h, B_h, p, d)
    n, q = b.shape
    m = np.zeros((n, n + d * q))
    m[:, :n] = np.linalg.matrix_power(a, d)
    power_b = b.copy()  # A^i B for i = 0, 1, ...
    for i in range(d):
        # u_{k-i-1} sits in block d-1-i of the input history
        col = n + (d - 1 - i) * q
        m[:, col:col + q] = (1.0 - p) * power_b
        power_b = a @ power_b
    return m


def _delayed_input_matrix(a: np.ndarray, b: np.ndarray, d: int) -> np.ndarray:
    return np.linalg.matrix_power(a, d) @ b


def innovation_weight(A_h, B_h, Q, R, p: float, d: int, paper_printed: bool = False) -> np.ndarray:
    """``R + p(1-p) sum_{i=0}^{d-1} B'(A')^i Q A^i B`` (upper limit ``d`` if ``paper_printed``)."""
    a, b, p, d, qm, rm = check_loop_inputs(A_h, B_h, p, d, Q, R)
    terms = d + 1 if paper_printed else d
    acc = np.zeros_like(rm)
    power_b = b.copy()
    for _ in range(terms):
        acc += power_b.T @ qm @ power_b
        power_b = a @ power_b
    return symmetric_part(rm + p * (1.0 - p) * acc)


# --------------------------------------------------------------------------- Lyapunov pieces


def symmetric_part(x: np.ndarray) -> np.ndarray:
    """``(X + X') / 2``: keeps iterates symmetric against rounding."""
    return 0.5 * (x + x.T)


def kron_self(m: np.ndarray) -> np.ndarray:
    """``np.kron(m, m)`` (so ``vec(M' X M) = kron_self(M') vec(X)`` for row-major vec), without
    numpy's generic kron overhead, which dominates for the small n of the unstable parts."""
    r, c = m.shape
    return (m[:, None, :, None] * m[None, :, None, :]).reshape(r * r, c * c)


class _Stein:
    """Solves ``X = acl' X acl + c`` for many right-hand sides with one Schur decomposition.

    Same route as :func:`scipy.linalg.solve_discrete_lyapunov` (bilinear map to a continuous
    Lyapunov equation, then Bartels-Stewart via LAPACK ``trsyl``), with the factorisations kept.
    """

    def __init__(self, acl: np.ndarray):
        n = acl.shape[0]
        a = acl.T  # scipy form: a X a' - X + c = 0 with a = acl'
        eye = np.eye(n)
        self.left = np.linalg.inv(a + eye)
        self.right = np.linalg.inv(a.T + eye)
        bmat = (a.T - eye) @ self.right
        self.r, self.u = schur(bmat.T, output="real")
        self.trsyl = get_lapack_funcs("trsyl", (self.r,))

    def __call__(self, c: np.ndarray) -> np.ndarray:
        rhs = -2.0 * (self.left @ c @ self.right)
        f = self.u.T @ rhs @ self.u
        y, scale, info = self.trsyl(self.r, self.r, f, tranb="T")
        if info < 0:
            raise LinAlgError(f"trsyl failed (info={info})")
        return symmetric_part(self.u @ (y * scale) @ self.u.T)


# up to this n the n^2 x n^2 Kronecker solve is cheaper than r(r+1)/2 + 1 Stein solves
DENSE_LYAPUNOV_MAX_N = 12


def generalized_lyapunov(acl: np.ndarray, noise: np.ndarray, weight: float, c: np.ndarray,
                         factors: tuple[np.ndarray, np.ndarray] | None = None,
                         method: str = "auto") -> np.ndarray:
    """Solve ``X = acl' X acl + weight * noise' X noise + c`` exactly.

    ``method="stein"``: ``noise`` (n x n) has low rank r (it is A^d B K): with ``noise = F G``
    (F n x r), the equation is ``X = S(c) + weight * S(G' W G)``, ``W = F' X F``, a linear system in
    the r(r+1)/2 entries of W, after r(r+1)/2 + 1 Stein solves; no n^2 x n^2 Kronecker matrix is
    formed. ``method="dense"``: one LU solve of the n^2 x n^2 Kronecker system (cheaper for small n).
    ``"auto"`` picks dense for n <= ``DENSE_LYAPUNOV_MAX_N``.
    Raises :class:`LinAlgError` when the mean closed loop ``acl`` has spectral radius >= 1.
    """
    if method not in ("auto", "stein", "dense"):
        raise ValueError(f"method: expected 'auto', 'stein' or 'dense', got {method!r}")
    n = acl.shape[0]
    dense = method == "dense" or (method == "auto" and n <= DENSE_LYAPUNOV_MAX_N)
    # numpy's eigvals: scipy's wrapper costs more than the whole dense solve for small n
    if np.max(np.abs(np.linalg.eigvals(acl) if dense else eigvals(acl))) >= 1.0:
        raise LinAlgError("mean closed loop is not Schur stable")
    if dense:
        op = np.eye(n * n) - kron_self(acl.T) - weight * kron_self(noise.T)
        return symmetric_part(np.linalg.solve(op, np.asarray(c, dtype=float).ravel()).reshape(n, n))
    stein = _Stein(acl)
    x0 = stein(c)
    if weight == 0.0 or not np.any(noise):
        return x0
    if factors is not None:  # noise = F G given (A^d B and K): no decomposition needed
        f, g = factors
        r = f.shape[1]
    else:
        u, s, vt = np.linalg.svd(noise, full_matrices=False)
        r = int(np.sum(s > s[0] * 1e-13))
        f = u[:, :r]
        g = s[:r, None] * vt[:r]
    pairs = [(i, j) for i in range(r) for j in range(i, r)]
    basis_solutions = []
    t = np.zeros((len(pairs), len(pairs)))
    for col, (i, j) in enumerate(pairs):
        e = np.zeros((r, r))
        e[i, j] = 1.0
        e[j, i] = 1.0
        z = stein(g.T @ e @ g)
        basis_solutions.append(z)
        fz = f.T @ z @ f
        t[:, col] = [fz[a, b] for a, b in pairs]
    w0 = f.T @ x0 @ f
    rhs = np.array([w0[a, b] for a, b in pairs])
    coeffs = np.linalg.solve(np.eye(len(pairs)) - weight * t, rhs)
    x = x0 + weight * sum(cf * z for cf, z in zip(coeffs, basis_solutions, strict=True))
    return symmetric_part(x)


def closed_loop(a, b, k, p, d):
    """The predictor loop's mean and noise matrices for gain ``k``: ``(A + (1-p) B K, A^d B K)``."""
    acl = a + (1.0 - p) * b @ k
    noise = _delayed_input_matrix(a, b, d) @ k
    return acl, noise


def solve_dle(A_h, B_h, K, p: float, d: int, Q=None) -> np.ndarray:
    """Lemma 1 item 3, eq. (dle): ``P = Q + Acl'P Acl + p(1-p) K'B'(A')^d P A^d B K``.

    Returns ``P``; raises :class:`NotStabilizable` unless the solution is positive definite, i.e.
    unless ``K`` stabilizes the loop in the mean square.
    """
    a, b, p, d, qm, _ = check_loop_inputs(A_h, B_h, p, d, Q)
    k = np.atleast_2d(np.asarray(K, dtype=float))
    if k.shape != (b.shape[1], a.shape[0]):
        raise InputError(f"K: expected a {b.shape[1]} x {a.shape[0]} matrix, got shape {k.shape}")
    acl, noise = closed_loop(a, b, k, p, d)
    try:
        x = generalized_lyapunov(acl, noise, p * (1.0 - p), qm,
                                 factors=(_delayed_input_matrix(a, b, d), k))
    except LinAlgError as exc:
        raise NotStabilizable(f"the DLE has no positive solution for this K ({exc})") from None
    if not np.all(np.isfinite(x)) or np.linalg.eigvalsh(x).min() <= 0:
        raise NotStabilizable("the DLE has no positive definite solution for this K")
    return x


def ms_operator(A_h, B_h, K, p: float, d: int):
    """The pair ``(Acl, A^d B K)`` of the mean-square operator ``X -> Acl'X Acl + c N'X N``."""
    a, b, p, d, _, _ = check_loop_inputs(A_h, B_h, p, d)
    k = np.atleast_2d(np.asarray(K, dtype=float))
    if k.shape != (b.shape[1], a.shape[0]):
        raise InputError(f"K: expected a {b.shape[1]} x {a.shape[0]} matrix, got shape {k.shape}")
    return closed_loop(a, b, k, p, d)


def ms_radius(A_h, B_h, K, p: float, d: int) -> float:
    """Spectral radius of ``X -> Acl'X Acl + p(1-p) (A^dBK)' X (A^dBK)``, ``Acl = A_h + (1-p) B_h K``.

    The loop is mean-square stable iff this is < 1. Dense Kronecker eigenvalues for n <= 20, else
    ARPACK on the operator itself (each product costs a few n x n matrix products).
    """
    acl, noise = ms_operator(A_h, B_h, K, p, d)
    c = float(p) * (1.0 - float(p))
    return operator_radius(acl, noise, c)


def operator_radius(acl: np.ndarray, noise: np.ndarray, c: float) -> float:
    """Spectral radius of ``X -> Acl' X Acl + c N' X N`` (dense for n <= 20, Arnoldi above)."""
    n = acl.shape[0]
    if n <= 20:
        # vec(A' X A) = kron(A', A') vec(X) for row-major vec
        op = kron_self(acl.T) + c * kron_self(noise.T)
        return float(np.max(np.abs(np.linalg.eigvals(op))))
    from scipy.sparse.linalg import ArpackNoConvergence, LinearOperator, eigs

    def matvec(v):
        x = np.asarray(v).reshape(n, n)
        return (acl.T @ x @ acl + c * (noise.T @ x @ noise)).ravel()

    op = LinearOperator((n * n, n * n), matvec=matvec, dtype=float)
    try:
        vals = eigs(op, k=3, which="LM", return_eigenvectors=False, tol=1e-12, maxiter=20000,
                    v0=np.eye(n).ravel())
        return float(np.max(np.abs(vals)))
    except ArpackNoConvergence:
        return _power_radius(acl, noise, c)


def _power_radius(acl, noise, c, iters: int = 20000, tol: float = 1e-13) -> float:
    # positive map: the dominant eigenvector is positive semidefinite, so start from I
    x = np.eye(acl.shape[0])
    rho = 0.0
    for _ in range(iters):
        y = acl.T @ x @ acl + c * (noise.T @ x @ noise)
        nrm = np.linalg.norm(y)
        if nrm == 0:
            return 0.0
        new = float(nrm / np.linalg.norm(x))
        x = y / nrm
        if abs(new - rho) <= tol * max(1.0, new):
            return float(new)
        rho = new
    return float(rho)


# --------------------------------------------------------------------------- the DARE


class RiccatiMap:
    """The pieces of Lemma 1's Riccati map for fixed (A_h, B_h, Q, R, p, d): ``phi_l``, the gain of a
    cost matrix, one Riccati step, the cost of a gain. Shared by the DARE solver and ``p_max``."""

    def __init__(self, a, b, qm, rm, p, d, paper_printed):
        self.a, self.b, self.q, self.p, self.d = a, b, qm, p, d
        self.c = p * (1.0 - p)
        self.bd = _delayed_input_matrix(a, b, d)
        self.rbar = innovation_weight(a, b, qm, rm, p, d, paper_printed)

    def phi_l(self, x):
        b, bd, p = self.b, self.bd, self.p
        phi = (1 - p) ** 2 * (b.T @ x @ b) + self.c * (bd.T @ x @ bd) + self.rbar
        ell = (1 - p) * (b.T @ x @ self.a)
        return symmetric_part(phi), ell

    def gain(self, x):
        phi, ell = self.phi_l(x)
        return -np.linalg.solve(phi, ell)

    def riccati(self, x):
        phi, ell = self.phi_l(x)
        return symmetric_part(self.a.T @ x @ self.a + self.q - ell.T @ np.linalg.solve(phi, ell))

    def homogeneous_lower_bound(self, x):
        """Largest ``lam`` with ``T(X) >= lam X``, ``T(X) = min_K [Acl'X Acl + c (A^dBK)'X(A^dBK)]``
        (X > 0). Since ``L_K(X) >= T(X)`` for every K and positive maps keep the order,
        ``L_K^j(X) >= lam^j X``: every gain has mean-square radius >= lam."""
        b, bd, p = self.b, self.bd, self.p
        phi = (1 - p) ** 2 * (b.T @ x @ b) + self.c * (bd.T @ x @ bd)
        k = -np.linalg.lstsq(phi, (1 - p) * (b.T @ x @ self.a), rcond=None)[0]
        acl, noise = closed_loop(self.a, b, k, p, self.d)
        y = symmetric_part(acl.T @ x @ acl + self.c * (noise.T @ x @ noise))
        try:
            return float(eigh(y, x, eigvals_only=True)[0])
        except LinAlgError:
            return -np.inf

    def evaluate(self, k):
        """Cost matrix of gain k: ``X = Q + K'Rbar K + Acl'X Acl + c (A^dBK)'X(A^dBK)``."""
        acl, noise = closed_loop(self.a, self.b, k, self.p, self.d)
        x = generalized_lyapunov(acl, noise, self.c, self.q + k.T @ self.rbar @ k, factors=(self.bd, k))
        if not np.all(np.isfinite(x)) or np.linalg.eigvalsh(x).min() <= 0:
            raise LinAlgError("gain does not stabilize in the mean square")
        return x


def solve_dare(A_h, B_h, Q=None, R=None, p: float = 0.0, d: int = 1, *, paper_printed: bool = False,
               max_iter: int = 20000, tol: float = 1e-11, warm_start=None) -> DareSolution:
    """Solve Lemma 1's DARE (corrected Q-sum, see the module docstring) and check the answer.

    Raises :class:`NotStabilizable` if the Riccati recursion is unbounded or does not settle within
    ``max_iter`` steps (the loop cannot be stabilized at this ``p``), or if the final checks fail.
    ``warm_start``: a P known to lie below the solution (e.g. the solution at a smaller ``p``).
    """
    a, b, p, d, qm, rm = check_loop_inputs(A_h, B_h, p, d, Q, R)
    # An unstabilizable plant overflows the iterates; every result is checked below (finite, bounded,
    # its residual), so numpy's warnings would only print before the one line that says why.
    with np.errstate(over="ignore", invalid="ignore"):
        return _solve_checked_dare(a, b, qm, rm, p, d, paper_printed, max_iter, tol, warm_start)


def _solve_checked_dare(a, b, qm, rm, p, d, paper_printed, max_iter, tol, warm_start) -> DareSolution:
    dare = RiccatiMap(a, b, qm, rm, p, d, paper_printed)
    x = np.zeros_like(a) if warm_start is None else np.array(warm_start, dtype=float)
    scale = 1.0 + np.linalg.norm(qm) + np.linalg.norm(rm)
    next_try, iters, newton = 8, 0, 0
    solution, method = None, "value-iteration+newton-kleinman"
    if warm_start is not None:
        try:  # the gain of a nearby solution often still stabilizes: Newton from it directly
            solution, newton = newton_kleinman(dare, dare.gain(x), tol)
            method = "warm-start+newton-kleinman"
        except (LinAlgError, ValueError):
            solution = None
    tried_standard = False
    while solution is None and iters < max_iter:
        if not tried_standard and (iters == 256 or (iters == 0 and a.shape[0] > DENSE_LYAPUNOV_MAX_N)):
            # slow start (or a large plant, where every value-iteration step costs O(n^3)): a standard
            # DARE's gain (noise weight frozen) often stabilizes at once
            tried_standard = True
            solution, newton, method = _from_standard_dare(dare, tol)
            if solution is not None:
                break
        x_new = dare.riccati(x)
        iters += 1
        nrm = np.linalg.norm(x_new)
        if not np.isfinite(nrm) or nrm > 1e14 * scale:
            raise NotStabilizable(
                f"the Riccati recursion is unbounded (||P|| > {1e14 * scale:.3g} after {iters} steps): "
                f"no gain stabilizes the loop at p={p:.6g}, d={d}")
        settled = np.linalg.norm(x_new - x) <= 1e-9 * max(1.0, float(nrm))
        x = x_new
        if iters % 16 == 0:
            # Collatz-Wielandt: T(X) >= lam X with lam > 1 proves that no gain stabilizes
            lam = dare.homogeneous_lower_bound(x)
            if lam > 1.0 + 1e-9:
                raise NotStabilizable(
                    f"no gain stabilizes the loop at p={p:.6g}, d={d}: every gain has mean-square radius "
                    f">= {lam:.9f} (Collatz-Wielandt bound on the Riccati iterate)", certified=True)
        if iters >= next_try or settled:
            next_try = 2 * iters
            try:
                solution, newton = newton_kleinman(dare, dare.gain(x), tol)
                break
            except LinAlgError:
                continue  # this iterate's gain is not yet stabilizing: keep iterating
    if solution is None:
        raise NotStabilizable(
            f"the Riccati recursion did not settle in {max_iter} steps (||P|| = {np.linalg.norm(x):.3g}): "
            f"the loop is not stabilizable at p={p:.6g}, d={d}, or is on the boundary")
    x = solution
    k = dare.gain(x)
    phi, ell = dare.phi_l(x)
    residual = float(np.linalg.norm(x - dare.riccati(x)) / max(1.0, float(np.linalg.norm(x))))
    acl, noise = closed_loop(a, b, k, p, d)
    rho = operator_radius(acl, noise, dare.c)
    if residual > 1e-8 or np.linalg.eigvalsh(x).min() <= 0 or not rho < 1.0:
        raise NotStabilizable(
            f"Riccati solution failed its checks (residual {residual:.2e}, mean-square radius {rho:.6f})")
    return DareSolution(P=x, K=k, Phi=phi, L=ell, p=p, d=d, residual=residual, ms_radius=rho,
                        iterations=iters, newton_steps=newton,
                        method=method)


def _from_standard_dare(dare: RiccatiMap, tol: float):
    """Newton-Kleinman started from a standard DARE's gain (noise weight frozen at a P); often
    stabilizing at once. Returns ``(None, 0, method)`` when it is not, so value iteration takes over."""
    from scipy.linalg import solve_discrete_are

    method = "value-iteration+newton-kleinman"
    if dare.p >= 1.0:
        return None, 0, method
    x = np.zeros_like(dare.a)
    for _ in range(3):
        try:
            weight = symmetric_part(dare.rbar + dare.c * (dare.bd.T @ x @ dare.bd))
            x = symmetric_part(solve_discrete_are(dare.a, (1.0 - dare.p) * dare.b, dare.q, weight))
            if not np.all(np.isfinite(x)):
                break
            solution, steps = newton_kleinman(dare, dare.gain(x), tol)
            return solution, steps, "standard-dare-start+newton-kleinman"
        except (LinAlgError, ValueError):
            continue
    return None, 0, method


def newton_kleinman(dare: RiccatiMap, k: np.ndarray, tol: float,
                    max_steps: int = 60) -> tuple[np.ndarray, int]:
    """Newton-Kleinman from a mean-square stabilizing gain; raises LinAlgError if k is not one.

    Stops when the step is below ``tol`` (relative), or one step after the Riccati residual is: near
    the boundary P is ill-conditioned (||P|| ~ 1/(p_max - p)) and the step stalls at a rounding floor
    far above ``tol`` while the residual is already at machine precision, so the step alone would
    run to ``max_steps``."""
    x = dare.evaluate(k)
    for step in range(1, max_steps + 1):
        k = dare.gain(x)
        x_new = dare.evaluate(k)
        scale = max(1.0, float(np.linalg.norm(x_new)))
        if np.linalg.norm(x_new - x) <= tol * scale:
            return x_new, step
        if np.linalg.norm(x_new - dare.riccati(x_new)) <= tol * scale:
            # quadratic convergence: one more step takes the error from ~sqrt(tol) to rounding
            return dare.evaluate(dare.gain(x_new)), step + 1
        x = x_new
    return x, max_steps
