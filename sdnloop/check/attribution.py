"""Who made each late copy and each dropout: the emulated network or software (:class:`Attribution`).

A copy is due by its draw when its drawn delay, counted from ``kh``, is within the deadline:
``d_k^i <= dh``. A decision with no copy due is a network dropout, of probability
``p = prod_i (1 - F_i(dh))`` whatever software does; a copy due that did not arrive by
``(k + d) h`` is late through software, named with the hop that made it late.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from sdnloop.check.verdict import named
from sdnloop.check.view import LogView
from sdnloop.log.contract import TOPIC_ARRIVAL


@dataclass
class Attribution:
    """Every copy and every decision split into what the emulated network did and what software did.

    A copy's delay ``d_k^i`` is drawn by its shaper and counted from the sending instant ``kh``; by
    its draw it is due by the deadline ``(k + d) h`` exactly when ``d_k^i <= dh`` (Section III-A).
    Then:

    - a copy due by its draw that did not arrive by the deadline is **late through software**,
      whatever the cause; ``stage`` names the hop that crossed the deadline (``controller``: sent
      after it; ``to_shaper``: reached the shaper after it; ``shaper``: released after it or never;
      ``to_actuator``: released in time, arrived after it or not at all);
    - a decision with no copy due by its draw is a **network dropout**: an event of probability
      ``p = prod_i (1 - F_i(dh))`` whatever software does, so the dropout rate is judged on these;
    - a dropout with a copy due by its draw is a **software dropout**;
    - a copy not due by its draw that arrived by the deadline anyway is **early through software**
      (its shaper released it ``run.hop_allowance`` ahead and the hop was faster than that), and a
      network dropout that was applied all the same is a **software save**;
    - a decision missing a flow's shaping record (and no known copy due) is **unattributed**.

    So the dropouts observed are ``network - saves + software`` dropouts (unattributed apart).
    """

    due: int = 0  # copies due by their draw (decided k only)
    software_late: list[dict[str, Any]] = field(default_factory=list)
    stages: dict[str, int] = field(default_factory=dict)
    network_dropouts: int = 0
    software_dropouts: list[int] = field(default_factory=list)
    unattributed: int = 0
    decisions: int = 0
    dropouts: int = 0
    software_early: int = 0
    software_saves: list[int] = field(default_factory=list)

    @property
    def attributed_decisions(self) -> int:
        return self.decisions - self.unattributed


def attribute(v: LogView, d: int, h: float, m: int) -> Attribution:
    """Split the run's copies and decisions as :class:`Attribution` says (one pass over the log)."""
    tol = 1e-9 * max(1.0, h)
    budget = d * h + tol
    out = Attribution()
    arrived = {(r['k'], r['flow']): r for lst in v.arrivals.values() for r in lst}
    for k, a in v.applies.items():
        out.decisions += 1
        out.dropouts += not a['applied']
        deadline = (k + d) * h
        any_due, known = False, 0
        for flow in range(1, m + 1):
            s = _first_due(v.shaped.get(flow, {}).get(k), v.second_copies.get(flow, {}).get(k))
            if s is None:
                continue
            known += 1
            r = arrived.get((k, flow))
            if s['delay'] is None or s['delay'] > budget:
                out.software_early += r is not None and r['t_arrive'] <= deadline + tol
                continue
            any_due = True
            out.due += 1
            if r is not None and r['t_arrive'] <= deadline + tol:
                continue
            stage = _late_stage(v.commands.get(k), s, deadline + tol)
            out.stages[stage] = out.stages.get(stage, 0) + 1
            where = "never arrived" if r is None else f"arrived at {r['t_arrive']:.9g}"
            out.software_late.append(named(TOPIC_ARRIVAL if r is not None else f"/flow/{flow}/shaped",
                                           r if r is not None else s,
                                           f"due by its draw ({s['delay']:.6g} <= dh = {d * h:g}) but "
                                           f"{where}, after the deadline {deadline:.9g} ({stage})"))
        if any_due:
            if not a['applied']:
                out.software_dropouts.append(k)
        elif known < m:
            out.unattributed += 1
        else:
            out.network_dropouts += 1
            if a['applied']:
                out.software_saves.append(k)
    return out


def _first_due(copy, second):
    """Of copy ``k``'s record and its duplicate's (if any), the one with the shorter delivered delay:
    the copy that, by its draw, reaches the actuator first."""
    if second is None or second.get("delay") is None:
        return copy
    if copy is None or copy.get("delay") is None or second["delay"] < copy["delay"]:
        return second
    return copy


def _late_stage(cmd, s, deadline: float) -> str:
    """The first hop of a copy that is past ``deadline`` (see :class:`Attribution`)."""
    if cmd is not None and cmd['t_send'] > deadline:
        return "controller"
    t_recv, t_release = s.get('t_recv'), s.get('t_release')
    if t_recv is None:  # a log from before the shaper recorded its own times
        return "shaper_or_transport"
    if t_recv > deadline:
        return "to_shaper"
    if t_release is None or t_release > deadline:
        return "shaper"
    return "to_actuator"
