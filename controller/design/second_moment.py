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

Other dropout strategies (:mod:`sdnloop.strategy`; not in the paper) keep the loop jump-linear with
the same single multiplier, on a larger state::

    hold:      z_k = [x_k, u_{k-d}, ..., u_{k-1}, v_{k-1}]             v_{k-1} the input held
    ppc (H):   z_k = [x_k, U_{k-d}, ..., U_{k-1}, b_{k-1}]             U_j = (u_j^0..u_j^{H-1}),
               U_j = [K; K A_cl; ...; K A_cl^{H-1}] xhat_{j+d|j-1}     b the unused rest of a plan

with the input the plant receives ``v_k = gamma_{k-d} S_hit z_k + (1 - gamma_{k-d}) S_drop z_k``
(``S_hit`` picks ``u_{k-d}^0``; ``S_drop`` is 0 for zero, picks ``v_{k-1}`` for hold and ``b[0]``
for ppc), ``x_{k+1} = A_h x_k + B_h v_k``, ``v_k = v`` (hold) and ``b_k = U_{k-d}^{1..H-1}`` on a
hit, ``b_{k-1}`` moved on by one input (a zero entering at its end) on a dropout (ppc). Every
block is affine in ``gamma_{k-d}``, so ``z_{k+1} = (M_0 + gamma_{k-d} M_1) z_k`` and the recursion
above holds unchanged. The controller keeps Lemma 1's gain and the zero strategy's predictor.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from sdnloop.strategy import ZERO, Strategy


@dataclass(frozen=True)
class AugmentedLoop:
    """``z_{k+1} = (M_drop + gamma M_hit) z_k``; ``n`` states, ``q`` inputs, delay ``d``; ``slot``
    numbers per command in flight (``H q``; ``q`` unless ppc); ``v_k = S_hit z_k`` on a hit and
    ``S_drop z_k`` on a dropout (None: the zero strategy's, ``u_{k-d}`` and 0)."""

    M_drop: np.ndarray  # gamma = 0: the copy of u_{k-d} missed its deadline, the strategy's input applied
    M_hit: np.ndarray  # what gamma = 1 adds: B_h u_{k-d} into x_{k+1} (and the held input, the plan)
    n: int
    q: int
    d: int
    slot: int = 0
    S_hit: np.ndarray | None = None
    S_drop: np.ndarray | None = None

    @property
    def M_apply(self) -> np.ndarray:
        return self.M_drop + self.M_hit

    @property
    def size(self) -> int:
        return self.M_drop.shape[0]

    @property
    def slot_size(self) -> int:
        return self.slot or self.q

    def applied_selectors(self) -> tuple[np.ndarray, np.ndarray]:
        """``(S_hit, S_drop)``: the input the plant receives on a hit and on a dropout, from ``z_k``."""
        if self.S_hit is not None and self.S_drop is not None:
            return self.S_hit, self.S_drop
        hit = np.zeros((self.q, self.size))
        hit[:, self.n:self.n + self.q] = np.eye(self.q)
        return hit, np.zeros_like(hit)

    def initial_state(self, x0: np.ndarray) -> np.ndarray:
        """``z_0 = [x_0, 0, ..., 0]``: the paper's ``u_{-d} = ... = u_{-1} = 0``, nothing held yet."""
        z = np.zeros(self.size)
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


def augmented_loop(A_h, B_h, K, p_model: float, d: int, strategy: Strategy = ZERO) -> AugmentedLoop:
    """Build ``M_drop`` and ``M_hit`` for the predictor policy with gain ``K`` (``q x n``) under the
    dropout ``strategy`` (the module's docstring; zero: the paper's loop, exactly as before)."""
    if d < 1:
        raise ValueError(f"d: expected an integer >= 1, got {d!r}")
    A = _as2d(A_h)
    B = _as2d(B_h)
    n, q = B.shape
    Kg = _as2d(K).reshape(q, n)
    H = strategy.horizon
    c = H * q  # one command in flight: u^0 (and its plan, ppc)
    extra = strategy.held_size(q)
    tail = n + d * c  # where the held input or the plan's rest begins
    N = strategy.augmented_size(n, q, d)
    # xhat_{k+d|k-1} on z_k: A^d x_k and (1-p) A^{d-1-s} B u^0 of slot s (s = 0: u_{k-d})
    pred = np.zeros((n, N))
    blocks = predictor_row(A, B, p_model, d)
    pred[:, :n] = blocks[:, :n]
    for s in range(d):
        pred[:, n + s * c:n + s * c + q] = blocks[:, n + s * q:n + (s + 1) * q]
    A_cl = A + B @ Kg
    plan = np.vstack([Kg @ np.linalg.matrix_power(A_cl, i) for i in range(H)])  # U = plan @ xhat
    S_hit = np.zeros((q, N))
    S_hit[:, n:n + q] = np.eye(q)  # u^0 of the oldest slot
    S_drop = np.zeros((q, N))
    if extra:
        S_drop[:, tail:tail + q] = np.eye(q)  # hold: v_{k-1}; ppc: b[0]
    M0 = np.zeros((N, N))
    M0[:n, :n] = A
    M0[:n, :] += B @ S_drop
    # shift register: the new U_{k-d+1..k-1} are the old ones; the last slot is U_k
    for j in range(d - 1):
        M0[n + j * c:n + (j + 1) * c, n + (j + 1) * c:n + (j + 2) * c] = np.eye(c)
    M0[n + (d - 1) * c:tail, :] = plan @ pred
    M1 = np.zeros((N, N))
    M1[:n, :] = B @ (S_hit - S_drop)
    if strategy.name == "hold":  # v_k: the input just applied
        M0[tail:, :] = S_drop
        M1[tail:, :] = S_hit - S_drop
    elif extra:  # ppc: a hit loads U_{k-d}^{1..H-1}; a dropout moves b on by one input
        M0[tail:N - q, tail + q:] = np.eye(extra - q)
        M1[tail:, n + q:n + c] = np.eye(extra)
        M1[tail:, :] -= M0[tail:, :]
    return AugmentedLoop(M_drop=M0, M_hit=M1, n=n, q=q, d=d, slot=c, S_hit=S_hit, S_drop=S_drop)


def noise_matrix(loop: AugmentedLoop, noise_std: float) -> np.ndarray:
    """``E[w w']`` on the augmented state: ``noise_std^2 I`` on the ``x`` block, zero elsewhere."""
    N = loop.size
    W = np.zeros((N, N))
    W[: loop.n, : loop.n] = noise_std**2 * np.eye(loop.n)
    return W


def second_moments(loop: AugmentedLoop, p: float, z0: np.ndarray, steps: int,
                   noise_std: float = 0.0) -> Iterator[np.ndarray]:
    """``Z_k = E[z_k z_k']`` for k = 0..steps, one at a time (the exact recursion above)."""
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"p: expected a probability in [0, 1], got {p!r}")
    W = noise_matrix(loop, noise_std)
    Z = np.outer(z0, z0)
    yield Z
    # both branches in one stacked product a step: each is the same product, the same numbers
    M = np.stack([loop.M_apply, loop.M_drop])
    MT = M.transpose(0, 2, 1)
    weight = np.array([1.0 - p, p])[:, None, None]
    for _ in range(steps):
        S = weight * (M @ Z @ MT)
        Z = S[0] + S[1] + W
        yield Z


def second_moment_matrices(loop: AugmentedLoop, p: float, z0: np.ndarray, steps: int,
                           noise_std: float = 0.0) -> np.ndarray:
    """``Z_k = E[z_k z_k']`` for k = 0..steps (shape ``(steps+1, N, N)``), exact."""
    return np.array(list(second_moments(loop, p, z0, steps, noise_std)))


def mean_square(A_h, B_h, K, p: float, d: int, x0, steps: int, noise_std: float = 0.0,
                p_model: float | None = None, strategy: Strategy = ZERO) -> np.ndarray:
    """Exact ``E|x_k|^2`` for k = 0..steps of the predictor-feedback loop (the Fig. 3 curve)."""
    loop = augmented_loop(A_h, B_h, K, p if p_model is None else p_model, d, strategy)
    Z = second_moment_matrices(loop, p, loop.initial_state(x0), steps, noise_std)
    n = loop.n
    return np.trace(Z[:, :n, :n], axis1=1, axis2=2)


def mean_square_operator(loop: AugmentedLoop, p: float) -> np.ndarray:
    """``Z -> (1-p) M_a Z M_a' + p M_0 Z M_0'`` as an ``N^2 x N^2`` matrix on row-major ``vec(Z)``."""
    Ma, M0 = loop.M_apply, loop.M_drop
    return (1.0 - p) * np.kron(Ma, Ma) + p * np.kron(M0, M0)


def mean_square_radius(A_h, B_h, K, p: float, d: int, p_model: float | None = None,
                       strategy: Strategy = ZERO) -> float:
    """Spectral radius of ``Z -> (1-p) M_a Z M_a' + p M_0 Z M_0'``: < 1 iff mean-square stable."""
    loop = augmented_loop(A_h, B_h, K, p if p_model is None else p_model, d, strategy)
    return float(np.max(np.abs(np.linalg.eigvals(mean_square_operator(loop, p)))))
