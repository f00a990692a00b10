"""The run's cost, information rather than a check::

    J_N = sum_{k<N} x_k' Q x_k + v_k' R v_k

from the logged states and the inputs the plant held, beside the exact expectation ``E J_N`` of the
loop the log names, and Markov's bound ``P(J_N >= j) <= E J_N / j``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sdnloop.check.deadline_rule import applied_inputs
from sdnloop.check.view import LogView, first_missing_k


def realised_cost(v: LogView, setup, d: int, q: int, mid_run: str | None = None) -> dict[str, Any]:
    """The quadratic cost this run incurred, ``J_N = sum_{k<N} x_k'Q x_k + v_k'R v_k`` from
    ``/plant/state`` and the inputs the plant held (``/actuator/apply``, as
    :func:`~sdnloop.check.deadline_rule.applied_inputs`),
    set beside the exact expectation ``E J_N`` of the loop the log names
    (:meth:`controller.design.loop_design.LoopDesign.cost`). ``N`` is the last state's ``k`` (or the
    first missing one). Information only: one run's ``J`` is one draw of a heavy-tailed quantity, so
    the only bound stated is Markov's, ``P(J_N >= j) <= E J_N / j`` (``J >= 0``), which holds for any
    distribution. ``mid_run``: why the log begins with the run in progress (no cost then)."""
    from controller.design.cost import path_cost

    out: dict[str, Any] = {"name": "cost", "information": True, "horizon": None, "J": None,
                           "J_per_step": None, "J_exact": None, "J_exact_per_step": None,
                           "loop_radius": None, "markov_bound": None, "note": ""}
    if mid_run is not None:
        out["note"] = f"{mid_run}: the states from k = 0 are not in the log"
        return out
    if 0 not in v.states:
        out["note"] = "no state x_0 in the log"
        return out
    last = max(v.states)
    gap = first_missing_k(v.states, last + 1, 1)
    horizon = gap[0] if gap else last
    if horizon < 1:
        out["note"] = "fewer than two states: no period to weigh"
        return out
    held = applied_inputs(v, d, q)
    ks = range(horizon)
    xs = np.array([v.states[k]["x"] for k in ks], dtype=float)
    vs = np.array([held[k] for k in ks], dtype=float)
    J = path_cost(xs, vs, setup.Q, setup.R)
    notes = []
    if gap:
        notes.append(f"state k={gap[0]} is missing: the cost runs over k < {horizon}")
    unknown = [k for k in ks if k >= d and (k - d) not in v.applies]
    if unknown:
        notes.append(f"{len(unknown)} period(s) without their apply record (first k={unknown[0]}): "
                     "counted as zero input")
    out.update(horizon=horizon, J=J, J_per_step=J / horizon)
    if setup.K is None:
        notes.append("no gain: no exact expectation")
    else:
        try:
            exact = setup.cost(horizon)
        except (ValueError, TypeError) as exc:
            notes.append(f"no exact expectation ({exc})")
        else:
            out.update(J_exact=exact.total, J_exact_per_step=exact.per_step, loop_radius=exact.loop_radius)
            if math.isfinite(exact.total) and J > 0:
                out["markov_bound"] = min(1.0, exact.total / J)
    out["note"] = "; ".join(notes)
    return out


def cost_line(c: dict[str, Any]) -> str:
    """The text report's line for :func:`realised_cost`."""
    if c["J"] is None:
        return f"cost (information, not a check): not computed: {c['note']}"
    n = c["horizon"]
    line = (f"cost (information, not a check): this run's J_{n} = {c['J']:.6g} "
            f"({c['J_per_step']:.6g} per step)")
    if c["J_exact"] is not None:
        line += f"; exact E J_{n} = {c['J_exact']:.6g} ({c['J_exact_per_step']:.6g} per step)"
    if c["markov_bound"] is not None and c["markov_bound"] < 1:
        line += f"; P(J_{n} >= this run's) <= {c['markov_bound']:.3g} (Markov)"
    return line + (f" [{c['note']}]" if c["note"] else "")
