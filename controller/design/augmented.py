"""The independent check of Lemma 1: exact LQ on the augmented state, with multiplicative noise.

The sampled loop (paper eq. (sys02)) ``x_{k+1} = A_h x_k + gamma_{k-d} B_h u_{k-d}`` is Markov in
``z_k = [x_k, u_{k-d}, ..., u_{k-1}]``:

    z_{k+1} = F z_k + G u_k + w_{k-d} F_1 z_k,     w = gamma - (1-p),  E w^2 = p(1-p),

with ``F = [[A, (1-p)B, 0..0], [0, shift]]``, ``G = [0; ..; 0; I]``, ``F_1 = [[0, B, 0..0], [0, 0]]``;
``w_{k-d}`` is independent of ``z_k`` (``x_k`` only holds dropouts up to ``k-d-1``). The cost
``sum E[x'Qx + u'Ru]`` is ``z'Q_z z + u'Ru`` with ``Q_z = diag(Q, 0)``, and the optimal control is
``u = K_z z`` with the generalized Riccati equation (Rami-Zhou / Willems-style multiplicative noise)

    P_z = Q_z + F'P_z F + p(1-p) F_1'P_z F_1 - F'P_z G (R + G'P_z G)^{-1} G'P_z F,
    K_z = -(R + G'P_z G)^{-1} G'P_z F.

Lemma 1 is right iff ``K_z = K M`` with ``M`` the predictor map
(:func:`controller.design.riccati.predictor_map`).
Solved by value iteration from 0, then Newton-Kleinman; residual reported.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import LinAlgError

from controller.design.riccati import NotStabilizable, check_loop_inputs, generalized_lyapunov, symmetric_part


@dataclass(frozen=True)
class AugmentedSolution:
    """``P_z``, ``K_z`` (q x (n + d q)), and the generalized Riccati residual."""

    P: np.ndarray
    K: np.ndarray
    residual: float
    iterations: int


def augmented_system(A_h, B_h, p: float, d: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(F, G, F_1)`` of the augmented state ``z_k = [x_k, u_{k-d}, ..., u_{k-1}]``."""
    a, b, p, d, _, _ = check_loop_inputs(A_h, B_h, p, d)
    n, q = b.shape
    big = n + d * q
    f = np.zeros((big, big))
    f1 = np.zeros((big, big))
    g = np.zeros((big, q))
    f[:n, :n] = a
    f[:n, n:n + q] = (1.0 - p) * b  # u_{k-d} sits in the first input block
    f1[:n, n:n + q] = b
    for j in range(d - 1):  # block j+1 moves to block j
        f[n + j * q:n + (j + 1) * q, n + (j + 1) * q:n + (j + 2) * q] = np.eye(q)
    g[n + (d - 1) * q:, :] = np.eye(q)
    return f, g, f1


def solve_augmented(A_h, B_h, Q, R, p: float, d: int, max_iter: int = 200000,
                    tol: float = 1e-13) -> AugmentedSolution:
    """Solve the augmented generalized Riccati equation; raise :class:`NotStabilizable` if it diverges."""
    a, b, p, d, qm, rm = check_loop_inputs(A_h, B_h, p, d, Q, R)
    n = a.shape[0]
    f, g, f1 = augmented_system(a, b, p, d)
    c = p * (1.0 - p)
    qz = np.zeros_like(f)
    qz[:n, :n] = qm

    def gain(x):
        return -np.linalg.solve(rm + g.T @ x @ g, g.T @ x @ f)

    def ricc(x):
        return symmetric_part(qz + f.T @ x @ f + c * (f1.T @ x @ f1) - f.T @ x @ g @ -gain(x))

    x = np.zeros_like(f)
    it = 0
    while it < max_iter:
        it += 1
        x_new = ricc(x)
        if not np.all(np.isfinite(x_new)) or np.linalg.norm(x_new) > 1e14:
            raise NotStabilizable("augmented Riccati recursion is unbounded")
        done = np.linalg.norm(x_new - x) <= 1e-10 * max(1.0, float(np.linalg.norm(x_new)))
        x = x_new
        if done:
            break
    # Newton-Kleinman polish: exact policy evaluation of the current gain
    for _ in range(50):
        k = gain(x)
        try:
            x_new = generalized_lyapunov(f + g @ k, f1, c, qz + k.T @ rm @ k)
        except LinAlgError:
            break
        step = np.linalg.norm(x_new - x)
        x = x_new
        if step <= tol * max(1.0, float(np.linalg.norm(x))):
            break
    residual = float(np.linalg.norm(x - ricc(x)) / max(1.0, float(np.linalg.norm(x))))
    if residual > 1e-8:
        raise NotStabilizable(f"augmented Riccati did not converge (residual {residual:.2e})")
    return AugmentedSolution(P=x, K=gain(x), residual=residual, iterations=it)
