"""Everything the offline tools need to run or judge one loop: ``A_h, B_h``, ``p``, ``p_max``, ``K``.

From a scenario (Section III-A): ``(A_h, B_h)`` is the exact ZOH discretisation (eq. (3)),
``p = prod_i (1 - F_i(dh))`` (proof of Theorem 1), ``p_max`` the dropout limit (Lemma 2, Theorem 1's
closed form for scalar plants), and ``K`` Lemma 1's gain on the predicted state from the DARE with
the scenario's ``Q, R``. Two overrides make "what if" questions possible: another gain ``K``, or
the dropout rate ``design_p`` the controller is designed for (the gain and the predictor's
``(1 - p)`` both use it) - the paper's Fig. 3 runs the ``r = 0.5`` design on the ``r = 0.2`` network.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.discretize import discretize
from controller.dropout_limit import p_max as dropout_limit
from controller.riccati import NotStabilizable, solve_dare
from pathsim.distributions import dropout_probability
from sdnloop.errors import InputError
from sdnloop.matrices import parse_matrix
from sdnloop.scenario import Scenario


@dataclass(frozen=True)
class LoopSetup:
    scenario: Scenario
    A_h: np.ndarray
    B_h: np.ndarray
    d: int
    h: float
    p: float  # the dropout rate the network actually produces at dh
    p_max: float
    p_model: float  # the dropout rate the controller was designed for
    K: np.ndarray | None  # None: no gain (not stabilizable and no override)
    gain_source: str  # "design", "design at p=...", "given"

    @property
    def stabilizable(self) -> bool:
        """Theory's verdict for the scenario's own network: ``p < p_max``."""
        return self.p < self.p_max

    @property
    def dists(self) -> list:
        return self.scenario.distributions()

    @property
    def x0(self) -> np.ndarray:
        return np.asarray(self.scenario.x0, dtype=float)

    @property
    def noise_std(self) -> float:
        return float(self.scenario.run.process_noise)

    def require_gain(self) -> np.ndarray:
        if self.K is None:
            raise InputError(
                f"K: the scenario is not stabilizable (p={self.p:.6g} >= p_max={self.p_max:.6g}), so "
                "there is no designed gain; give --K GAIN or --design-p P (a dropout rate < p_max to "
                "design for, as the paper's Fig. 3 does with the r = 0.5 gain)")
        return self.K


def design_gain(A_h, B_h, Q, R, p: float, d: int) -> np.ndarray | None:
    """Lemma 1's gain at dropout rate ``p``, or None when the DARE has no stabilizing solution."""
    try:
        return solve_dare(A_h, B_h, Q, R, p, d).K
    except NotStabilizable:
        return None


def loop_setup(scenario: Scenario, *, d: int | None = None, K=None,
               design_p: float | None = None) -> LoopSetup:
    """Build a :class:`LoopSetup`; ``d`` overrides the application time, ``K``/``design_p`` the gain."""
    if d is not None:
        if int(d) != d or d < 1:
            raise InputError(f"--d: expected a whole number >= 1, got {d!r}")
        scenario = scenario.model_copy(update={"d": int(d)})
    arr = scenario.arrays()
    A_h, B_h = discretize(arr["A"], arr["B"], scenario.h)
    dd = scenario.d
    p = float(dropout_probability(scenario.distributions(), dd * scenario.h))
    pm = float(dropout_limit(A_h, B_h, dd).p_max)
    if design_p is not None and not 0.0 <= design_p < 1.0:
        raise InputError(f"--design-p: expected a probability in [0, 1), got {design_p!r}")
    p_model = p if design_p is None else float(design_p)
    if K is not None:
        gain = parse_matrix(K, "--K")
        if gain.shape != (scenario.q, scenario.n):
            raise InputError(f"--K: expected a {scenario.q} x {scenario.n} matrix, got "
                             f"{gain.shape[0]} x {gain.shape[1]}")
        source = "given"
    else:
        gain = design_gain(A_h, B_h, arr["Q"], arr["R"], p_model, dd)
        source = "design" if design_p is None else f"design at p={p_model:.6g}"
        if gain is None and design_p is not None:
            raise InputError(f"--design-p: the loop is not stabilizable at p={design_p!r} "
                             f"(p_max={pm:.6g}); choose a smaller dropout rate")
    return LoopSetup(scenario=scenario, A_h=A_h, B_h=B_h, d=dd, h=scenario.h, p=p, p_max=pm,
                     p_model=p_model, K=gain, gain_source=source)
