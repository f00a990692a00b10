"""Vectorised Monte Carlo of the integrated system ``x_{k+1} = A_h x_k + gamma_{k-d} B_h u_{k-d}``.

Section III-A of the paper: command ``u_k`` goes out as ``m`` copies, copy ``i`` delayed by
``d_k^i ~ F_i``; the actuator applies it at ``kh + dh`` when some copy arrived by then
(``gamma_k = 1``), otherwise applies zero (``gamma_k = 0``, a dropout, probability
``p = prod_i (1 - F_i(dh))``). The decision-maker uses Lemma 1's predictor policy
``u_k = K (A_h^d x_k + (1-p) sum_{i<d} A_h^i B_h u_{k-i-1})``.

Many runs are propagated at once: the delays of every copy of every command of a block of runs are
drawn in one call per flow, the dropout indicators follow from ``min_i d_k^i <= dh``, and the loop over
``k`` updates all runs of the block with a few array operations. The result is the Monte Carlo mean of
``|x_k|^2`` with a normal-approximation band (the runs are independent, so the CLT applies per ``k``).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

# Values drawn per block (runs x steps x flows); bounds the memory of one block to ~32 MB.
_BLOCK_VALUES = 4_000_000


@dataclass(frozen=True)
class MonteCarloResult:
    """Per-step statistics of ``|x_k|^2`` over ``runs`` independent runs, k = 0..steps."""

    runs: int
    steps: int
    ms: np.ndarray  # mean of |x_k|^2
    ms_lo: np.ndarray  # lower end of the band
    ms_hi: np.ndarray
    confidence: float
    decisions: int  # commands whose deadline fell inside the horizon, over all runs
    dropouts: int
    cost: np.ndarray | None = None  # per run, sum_{k<steps} x_k'Q x_k + v_k'R v_k (when Q, R given)

    @property
    def dropout_rate(self) -> float | None:
        return self.dropouts / self.decisions if self.decisions else None


def mean_band(sum_: np.ndarray, sum_sq: np.ndarray, runs: int, confidence: float):
    """Mean and the two-sided normal band at ``confidence`` from running sums."""
    mean = sum_ / runs
    if runs < 2:
        return mean, np.full_like(mean, -np.inf), np.full_like(mean, np.inf)
    var = np.maximum(sum_sq / runs - mean**2, 0.0) * runs / (runs - 1)
    z = stats.norm.ppf(0.5 + confidence / 2)
    half = z * np.sqrt(var / runs)
    return mean, np.maximum(mean - half, 0.0), mean + half


def dropout_indicators(dists: Sequence, deadline: float, shape: tuple[int, ...],
                       rng: np.random.Generator) -> np.ndarray:
    """``True`` where no copy of a command arrived by ``deadline`` (lost copies never arrive)."""
    drop = np.ones(shape, dtype=bool)
    size = math.prod(shape)
    for dist in dists:
        if getattr(dist, "iid", True):
            delays = np.asarray(dist.sample(rng, size), dtype=float).reshape(shape)
        else:  # a correlated or bursty flow: consecutive commands along axis 0, runs apart
            delays = dist.sample(rng, shape)
        drop &= ~(delays <= deadline)
    return drop


def simulate_batch(A_h, B_h, K, p_model: float, d: int, h: float, dists: Sequence, x0, steps: int,
                   runs: int, rng: np.random.Generator, noise_std: float = 0.0,
                   confidence: float = 0.99, Q=None, R=None) -> MonteCarloResult:
    """Monte Carlo of ``runs`` closed loops for ``steps`` periods (see the module docstring).

    With the weights ``Q`` and ``R``, also each run's realised quadratic cost over the horizon,
    ``sum_{k<steps} x_k'Q x_k + v_k'R v_k`` with ``v_k`` the input the plant held (zero on a
    dropout), as :func:`controller.design.cost.loop_cost` defines it. The draws are the same with or
    without them."""
    if steps < 1 or runs < 1:
        raise ValueError("steps and runs: expected integers >= 1")
    A = np.atleast_2d(np.asarray(A_h, dtype=float))
    B = np.atleast_2d(np.asarray(B_h, dtype=float))
    n, q = B.shape
    Kg = np.atleast_2d(np.asarray(K, dtype=float)).reshape(q, n)
    x0v = np.asarray(x0, dtype=float).reshape(n)
    Ad = np.linalg.matrix_power(A, d)
    Ad_T = Ad.T
    # (1 - p) A^j B for the command j + 1 periods old, j = 0..d-1: the predictor's sum, formed afresh
    # each period (a running sum with the oldest term subtracted drifts by rounding at |A| per step)
    G_T = [((1.0 - p_model) * np.linalg.matrix_power(A, j) @ B).T for j in range(d)]
    A_T, B_T, K_T = A.T, B.T, Kg.T
    sum_ = np.zeros(steps + 1)
    sum_sq = np.zeros(steps + 1)
    weights = None if Q is None or R is None else (np.atleast_2d(np.asarray(Q, dtype=float)),
                                                     np.atleast_2d(np.asarray(R, dtype=float)))
    costs = None if weights is None else np.zeros(runs)
    decisions = dropouts = 0
    n_commands = max(steps - d, 0)  # commands u_0..u_{steps-d-1} are applied inside the horizon
    block = max(1, min(runs, _BLOCK_VALUES // max(1, n_commands * len(dists))))
    done = 0
    with np.errstate(over="ignore", invalid="ignore"):
        while done < runs:
            r = min(block, runs - done)
            drop = dropout_indicators(dists, d * h, (n_commands, r), rng)
            decisions += drop.size
            dropouts += int(drop.sum())
            x = np.broadcast_to(x0v, (r, n)).copy()
            u_hist = deque(np.zeros((r, q)) for _ in range(d))  # u_{k-d}, ..., u_{k-1}
            sq = np.einsum("ij,ij->i", x, x)
            sum_[0] += sq.sum()
            sum_sq[0] += (sq * sq).sum()
            cost = np.zeros(r)
            for k in range(steps):
                xhat = x @ Ad_T
                for G, u_past in zip(G_T, reversed(u_hist), strict=True):  # u_{k-1}, ..., u_{k-d}
                    xhat += u_past @ G
                u = xhat @ K_T
                u_old = u_hist.popleft()  # u_{k-d}
                if weights is not None:
                    cost += np.einsum("ri,ij,rj->r", x, weights[0], x)
                x = x @ A_T
                if k >= d:  # u_{k-d} with k-d >= 0 is a real command with its own gamma
                    v = (~drop[k - d])[:, None] * u_old  # the input held over [kh, (k+1)h)
                    x += v @ B_T
                    if weights is not None:
                        cost += np.einsum("ri,ij,rj->r", v, weights[1], v)
                if noise_std > 0:
                    x += rng.normal(0.0, noise_std, size=(r, n))
                u_hist.append(u)
                sq = np.einsum("ij,ij->i", x, x)
                sum_[k + 1] += sq.sum()
                sum_sq[k + 1] += (sq * sq).sum()
            if costs is not None:
                costs[done:done + r] = cost
            done += r
    ms, lo, hi = mean_band(sum_, sum_sq, runs, confidence)
    return MonteCarloResult(runs=runs, steps=steps, ms=ms, ms_lo=lo, ms_hi=hi, confidence=confidence,
                            decisions=decisions, dropouts=dropouts, cost=costs)
