"""Model consistency, eq. (3): every step of the logged states follows the discretised plant::

    x_{k+1} = A_h x_k + B_h v_k

with ``v_k`` the input held over ``[kh, (k+1)h)``
(:func:`~sdnloop.check.deadline_rule.applied_inputs`). Without process noise only rounding remains
(1e-9 relative); with noise ``w_k ~ N(0, s^2 I)`` each component may be off by ``z s``, ``z`` at
family level :data:`~sdnloop.check.verdict.ALPHA` over all steps and components.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy import special

from sdnloop.check.deadline_rule import applied_inputs
from sdnloop.check.verdict import ALPHA, Check, named, show_record
from sdnloop.check.view import LogView
from sdnloop.log.contract import TOPIC_STATE


def check_model(v: LogView, A_h, B_h, d: int, h: float, noise_std: float) -> Check:
    n_states = len(v.states)
    q = B_h.shape[1]
    zeros = [0.0] * q
    held = applied_inputs(v, d, q)
    # steps whose decision record exists (a missing one is for completeness to report)
    pairs = [k for k in sorted(v.states) if k + 1 in v.states and (k < d or (k - d) in v.applies)]
    # Noise-free: the record's JSON floats are exact, so only rounding remains. With noise
    # w_k ~ N(0, s^2 I): |w| per component stays below z s for all components at family level ALPHA.
    # (-ndtri is stats.norm.isf, without importing scipy.stats for it)
    z = -special.ndtri(ALPHA / (2 * max(1, len(pairs) * A_h.shape[0]))) if noise_std > 0 else 0.0
    bad: list[dict[str, Any]] = []
    worst = 0.0
    if pairs:
        ks = np.array(pairs)
        X = np.array([v.states[k]['x'] for k in pairs], dtype=float)
        X1 = np.array([v.states[k + 1]['x'] for k in pairs], dtype=float)
        V = np.array([held[k] for k in pairs], dtype=float)
        V_prev = np.array([held[k - 1] if k - 1 in v.states else zeros for k in pairs], dtype=float)
        pred = X @ A_h.T + V @ B_h.T
        # rounding in A_h x + B_h v is relative to the size of its terms
        scale = (np.abs(X) @ np.abs(A_h).T + np.abs(V) @ np.abs(B_h).T).max(axis=1) + 1e-300
        # an input switched delta after kh (a plant integrating the switch time) moves x_{k+1} by at
        # most ||e^{A h}|| ||B_h / h|| delta ||v_k - v_{k-1}||: allow for it when the log shows a delta
        delta = np.array([max(0.0, v.applies[k - d]['t_applied'] - v.applies[k - d]['t_deadline'])
                          if k >= d else 0.0 for k in pairs])
        gain = np.linalg.norm(A_h, 2) * np.linalg.norm(B_h, 2) / h
        switch = 1.5 * gain * delta * np.linalg.norm(V - V_prev, axis=1)
        tol = 1e-9 * scale + z * noise_std + switch
        err = np.abs(X1 - pred).max(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(tol > 0, err / tol, np.inf)
        worst = float(np.nanmax(ratio)) if ratio.size else 0.0
        for idx in np.nonzero(err > tol)[0]:
            k = int(ks[idx])
            bad.append(named(TOPIC_STATE, v.states[k + 1],
                             f"x_{k + 1}={v.states[k + 1]['x']} but A_h x_{k} + B_h v_{k} = "
                             f"{pred[idx].tolist()} "
                             f"(error {err[idx]:.3g} > tolerance {tol[idx]:.3g}; "
                             f"v_{k} from /actuator/apply k={k - d})"))
    how = (f"noise std {noise_std:g}: tolerance {z:.2f} sigma per component (family level {ALPHA:g})"
           if noise_std > 0 else "no process noise: tolerance 1e-9 relative to |A_h||x_k| + |B_h||v_k|")
    if bad:
        detail = (f"{len(bad)} of {len(pairs)} steps break x_(k+1) = A_h x_k + B_h v_k; "
                  f"first: {show_record(bad[0])}")
    else:
        detail = f"{len(pairs)} of {max(n_states - 1, 0)} steps obey x_(k+1) = A_h x_k + B_h v_k ({how})"
    return Check("model_consistency", not bad, detail, bad, {"worst_error_over_tolerance": worst})
