"""Exact second moment ``E|x_k|^2`` of the closed loop ``x_{k+1} = A_h x_k + gamma_{k-d} B_h u_{k-d}``.

The paper's integrated system (eq. (3), Section III-A) under the predictor policy of Lemma 1,

    u_k = K xhat_{k+d|k-1},   xhat_{k+d|k-1} = A_h^d x_k + (1 - p) sum_{i=0}^{d-1} A_h^i B_h u_{k-i-1},

is linear in the augmented state ``z_k = [x_k, u_{k-d}, ..., u_{k-1}]`` with one Bernoulli
multiplier: ``z_{k+1} = (M_0 + gamma_{k-d} M_1) z_k (+ w_k)``. ``gamma_{k-d}`` is set by the delays
of the copies of ``u_{k-d}``, which are independent of everything in ``z_k``, so the second moment
``Z_k = E[z_k z_k']`` obeys the exact linear recursion

    Z_{k+1} = (1 - p) M_a Z_k M_a' + p M_0 Z_k M_0' + W,   M_a = M_0 + M_1,

and ``E|x_k|^2 = trace`` of the ``x`` block of ``Z_k``. Its growth rate is the spectral radius of
``(1 - p) M_a (x) M_a + p M_0 (x) M_0``: below one exactly when the loop is mean-square stable.

``p`` is the dropout probability the plant actually sees; ``p_model`` (default ``p``) the one the
predictor assumes, so a controller designed for one network can be evaluated on another (the paper's
Fig. 3 applies the gain designed for ``r = 0.5`` to the network with ``r = 0.2``).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class AugmentedLoop:
    """``z_{k+1} = (M_drop + gamma M_hit) z_k``; ``n`` states, ``q`` inputs, delay ``d``."""

    M_drop: np.ndarray  # gamma = 0: the copy of u_{k-d} missed its deadline, zero input applied
    M_hit: np.ndarray  # what gamma = 1 adds: B_h u_{k-d} into x_{k+1}
    n: int
    q: int
    d: int

    @property
    def M_apply(self) -> np.ndarray:
        return self.M_drop + self.M_hit

    def initial_state(self, x0: np.ndarray) -> np.ndarray:
        """``z_0 = [x_0, 0, ..., 0]``: the paper's ``u_{-d} = ... = u_{-1} = 0``."""
        z = np.zeros(self.n + self.d * self.q)
        z[: self.n] = np.asarray(x0, dtype=float).ravel()
        return z


def _as2d(a) -> np.ndarray:
    return np.atleast_2d(np.asarray(a, dtype=float))


def predictor_row(A_h, B_h, p_model: float, d: int) -> np.ndarray:
    """The map ``z_k -> xhat_{k+d|k-1}`` as an ``n x (n + d q)`` matrix.

    Columns: ``A_h^d`` for ``x_k``, then ``(1-p) A_h^{j-1} B_h`` for ``u_{k-j}``, j = d, ..., 1 (the
    order of ``z_k``).
    """
    A = _as2d(A_h)
    B = _as2d(B_h)
    n, q = B.shape
    blocks = [np.linalg.matrix_power(A, d)]
    for j in range(d, 0, -1):
        blocks.append((1.0 - p_model) * np.linalg.matrix_power(A, j - 1) @ B)
    out = np.hstack(blocks)
    assert out.shape == (n, n + d * q)
    return out


def augmented_loop(A_h, B_h, K, p_model: float, d: int) -> AugmentedLoop:
    """Build ``M_drop`` and ``M_hit`` for the predictor policy with gain ``K`` (``q x n``)."""
    if d < 1:
        raise ValueError(f"d: expected an integer >= 1, got {d!r}")
    A = _as2d(A_h)
    B = _as2d(B_h)
    n, q = B.shape
    Kg = _as2d(K).reshape(q, n)
    N = n + d * q
    gain_row = Kg @ predictor_row(A, B, p_model, d)  # u_k as a function of z_k
    M0 = np.zeros((N, N))
    M0[:n, :n] = A
    # shift register: the new u_{k-d+1..k-1} are the old u_{k-d+1..k-1}; the last slot is u_k.
    for j in range(d - 1):
        M0[n + j * q : n + (j + 1) * q, n + (j + 1) * q : n + (j + 2) * q] = np.eye(q)
    M0[n + (d - 1) * q :, :] = gain_row
    M1 = np.zeros((N, N))
    M1[:n, n : n + q] = B  # u_{k-d} is the oldest slot
    return AugmentedLoop(M_drop=M0, M_hit=M1, n=n, q=q, d=d)


def noise_matrix(loop: AugmentedLoop, noise_std: float) -> np.ndarray:
    """``E[w w']`` on the augmented state: ``noise_std^2 I`` on the ``x`` block, zero elsewhere."""
    N = loop.M_drop.shape[0]
    W = np.zeros((N, N))
    W[: loop.n, : loop.n] = noise_std**2 * np.eye(loop.n)
    return W


def second_moments(loop: AugmentedLoop, p: float, z0: np.ndarray, steps: int,
                   noise_std: float = 0.0) -> Iterator[np.ndarray]:
    """``Z_k = E[z_k z_k']`` for k = 0..steps, one at a time (the exact recursion above)."""
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"p: expected a probability in [0, 1], got {p!r}")
    Ma, M0 = loop.M_apply, loop.M_drop
    W = noise_matrix(loop, noise_std)
    Z = np.outer(z0, z0)
    yield Z
    for _ in range(steps):
        Z = (1.0 - p) * (Ma @ Z @ Ma.T) + p * (M0 @ Z @ M0.T) + W
        yield Z


def second_moment_matrices(loop: AugmentedLoop, p: float, z0: np.ndarray, steps: int,
                           noise_std: float = 0.0) -> np.ndarray:
    """``Z_k = E[z_k z_k']`` for k = 0..steps (shape ``(steps+1, N, N)``), exact."""
    return np.array(list(second_moments(loop, p, z0, steps, noise_std)))


def mean_square(A_h, B_h, K, p: float, d: int, x0, steps: int, noise_std: float = 0.0,
                p_model: float | None = None) -> np.ndarray:
    """Exact ``E|x_k|^2`` for k = 0..steps of the predictor-feedback loop (the Fig. 3 curve)."""
    loop = augmented_loop(A_h, B_h, K, p if p_model is None else p_model, d)
    Z = second_moment_matrices(loop, p, loop.initial_state(x0), steps, noise_std)
    n = loop.n
    return np.trace(Z[:, :n, :n], axis1=1, axis2=2)


def mean_square_operator(loop: AugmentedLoop, p: float) -> np.ndarray:
    """``Z -> (1-p) M_a Z M_a' + p M_0 Z M_0'`` as an ``N^2 x N^2`` matrix on row-major ``vec(Z)``."""
    Ma, M0 = loop.M_apply, loop.M_drop
    return (1.0 - p) * np.kron(Ma, Ma) + p * np.kron(M0, M0)


def mean_square_radius(A_h, B_h, K, p: float, d: int, p_model: float | None = None) -> float:
    """Spectral radius of ``Z -> (1-p) M_a Z M_a' + p M_0 Z M_0'``: < 1 iff mean-square stable."""
    loop = augmented_loop(A_h, B_h, K, p if p_model is None else p_model, d)
    return float(np.max(np.abs(np.linalg.eigvals(mean_square_operator(loop, p)))))
