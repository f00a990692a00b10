"""The sampled plant: ``x_{k+1} = A_h x_k + B_h v_k + w_k`` (paper eq. (3), Section III-A).

``A_h = e^{Ah}``, ``B_h = int_0^h e^{As} B ds`` are the exact zero-order-hold matrices of
``dx/dt = A x + B u``: the input ``v_k`` the actuator applies at ``kh`` is held for one period, so
stepping with them is the continuous plant seen at the sampling instants, with no integration
error. ``v_k = gamma_{k-d} u_{k-d}`` is decided by the actuator; the plant only integrates it.
``w_k ~ N(0, noise_std^2 I)`` is optional process noise (the paper has none).
"""

from __future__ import annotations

import numpy as np


def noise_generator(seed: int) -> np.random.Generator:
    """The generator of a run's process noise ``w_k``, from the run's seed: the live plant's and a
    virtual run's, so the same seed draws the same noise."""
    return np.random.default_rng([seed, 0])


class Plant:
    """Sans-IO plant: holds ``x`` and advances it one sampling period per :meth:`step`."""

    def __init__(self, A_h, B_h, x0, noise_std: float = 0.0, rng: np.random.Generator | None = None) -> None:
        self.A_h = np.atleast_2d(np.asarray(A_h, dtype=float))
        self.B_h = np.atleast_2d(np.asarray(B_h, dtype=float))
        n = self.A_h.shape[0]
        if self.A_h.shape != (n, n):
            raise ValueError(f"A_h: expected a square matrix, got shape {self.A_h.shape}")
        if self.B_h.shape[0] != n:
            raise ValueError(f"B_h: expected {n} rows, got shape {self.B_h.shape}")
        x = np.asarray(x0, dtype=float).ravel()
        if x.shape != (n,):
            raise ValueError(f"x0: expected a vector of length {n}, got shape {x.shape}")
        if noise_std < 0 or not np.isfinite(noise_std):
            raise ValueError(f"noise_std: expected a finite number >= 0, got {noise_std!r}")
        if noise_std > 0 and rng is None:
            raise ValueError("rng: a numpy Generator is needed when noise_std > 0")
        self.noise_std = float(noise_std)
        self.rng = rng
        self.x = x.copy()
        self.k = 0

    @property
    def n(self) -> int:
        return self.A_h.shape[0]

    @property
    def q(self) -> int:
        return self.B_h.shape[1]

    def step(self, u=None) -> np.ndarray:
        """Hold input ``u`` (None = zero input, a dropout) for one period; return ``x_{k+1}``."""
        v = np.zeros(self.q) if u is None else np.asarray(u, dtype=float).ravel()
        if v.shape != (self.q,):
            raise ValueError(f"u: expected a vector of length {self.q}, got shape {v.shape}")
        x_next = self.A_h @ self.x + self.B_h @ v
        if self.noise_std > 0:
            assert self.rng is not None  # required with noise_std > 0 (__init__)
            x_next = x_next + self.rng.normal(0.0, self.noise_std, size=self.n)
        self.x = x_next
        self.k += 1
        return self.x.copy()
