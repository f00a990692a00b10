"""Every check on a read log: the scenario and the gain come from the log (``/run/meta`` and the
services' ``started`` events), the records are arranged once (:func:`~sdnloop.check.view.arrange`),
a joined or cut log is narrowed to the decisions it holds whole (:mod:`sdnloop.check.cut`), and each
rule judges the view; a cut log lists completeness first, since the cut is what is wrong with it.
:func:`check_log` is the whole judgement of one log as a typed :class:`Verdict` (what ``sdnloop
check`` prints and :func:`sdnloop.check_log` returns).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from sdnloop.check.attribution import attribute
from sdnloop.check.authorship import check_authorship
from sdnloop.check.completeness import check_completeness
from sdnloop.check.cost import realised_cost
from sdnloop.check.cut import (
    begins_mid_run,
    cut_before_end,
    find_cut,
    since_every_stream_began,
    until_the_cut,
)
from sdnloop.check.deadline_rule import check_deadline_rule
from sdnloop.check.delays import check_delays
from sdnloop.check.dropout import check_dropout
from sdnloop.check.links import check_links, link_records, own_attribution, own_view
from sdnloop.check.model import check_model
from sdnloop.check.stability import check_stability
from sdnloop.check.timing import check_timing
from sdnloop.check.verdict import Check
from sdnloop.check.view import arrange
from sdnloop.collector import collector_paused
from sdnloop.errors import InputError
from sdnloop.impairments import dependence_time
from sdnloop.log.contract import event_detail
from sdnloop.wire import role_of_source


def _planner(setup):
    """A ppc command's plan from its ``x_hat``, as the run's controller computes it (None: no gain)."""
    from controller.policy import PredictorPolicy

    if setup.K is None or setup.strategy.horizon == 1:
        return None
    try:
        policy = PredictorPolicy(setup.A_h, setup.B_h, setup.K, setup.p_model, setup.d,
                                 setup.strategy.horizon)
    except ValueError:  # a log whose gain does not fit the plant: every plan is unknown
        return None
    return lambda x_hat: policy.plan(x_hat).tolist()


@dataclass(frozen=True)
class Verdict:
    """What the checks say of one run log.

    Attributes
    ----------
    ok : bool
        Every check passed (also ``bool(verdict)``).
    checks : list of Check
        Each check's verdict, in the order the report shows them (authorship first when verified).
    cost : dict
        The run's realised quadratic cost beside its exact expectation
        (:func:`~sdnloop.check.cost.realised_cost`).
    authorship_verified : bool
        A keyring was given and every record is in its source's signed chain.
    log : str
        The log's path.
    """

    ok: bool
    checks: list[Check]
    cost: dict[str, Any]
    authorship_verified: bool
    log: str

    def __bool__(self) -> bool:
        return self.ok

    @property
    def failed(self) -> list[Check]:
        """The checks that failed."""
        return [c for c in self.checks if not c.ok]

    def as_dict(self) -> dict[str, Any]:
        """The verdict as ``sdnloop check --json`` prints it."""
        return {"ok": self.ok, "log": self.log, "checks": [c.as_dict() for c in self.checks],
                "cost": self.cost, "authorship_verified": self.authorship_verified}


def check_log(log: Any, *, keyring: Any = None, max_software_late: float = 0.02) -> Verdict:
    """Prove from a log that the loop kept the paper's rules (``sdnloop check``, ``sdnloop.check_log``):
    with a ``keyring`` (the run's public keys), its authorship first
    (:func:`~sdnloop.check.authorship.check_authorship`), then every rule.

    Parameters
    ----------
    log : RunLog or path
        A read log (``sdnloop.read_log(path, recovered=True)`` for a recovered one), or the path of
        a finished one.
    keyring : Keyring or path, optional
        The run's public keys (a key directory or its ``keyring.json``): verify authorship first.
    max_software_late : float, default 0.02
        The largest tolerated fraction of on-time copies made late by software.

    Returns
    -------
    Verdict
        ``verdict.ok`` (also ``bool(verdict)``), ``verdict.checks``, ``verdict.cost``.

    Raises
    ------
    LogError
        The log cannot be read.
    InputError
        A bad keyring, or ``max_software_late`` not in ``[0, 1]``.
    """
    from sdnloop.log.reader import RunLog, read_run

    if not 0 <= max_software_late <= 1:
        raise InputError(f"max_software_late: expected a fraction in [0, 1], got {max_software_late}")
    if isinstance(keyring, str | os.PathLike):  # a bad keyring fails before the log is read
        keyring = load_keyring(keyring)
    with collector_paused():
        run = log if isinstance(log, RunLog) else read_run(log)
        authorship = check_authorship(run, keyring) if keyring is not None else None
        checks, cost = judge_run(run, max_software_late)
    if authorship is not None:
        checks.insert(0, authorship)  # who wrote the log comes before what it says
    return Verdict(ok=all(c.ok for c in checks), checks=checks, cost=cost,
                   authorship_verified=authorship is not None and authorship.ok, log=str(run.path))


def load_keyring(keys: str | os.PathLike[str]):  # -> sdnloop.wire.Keyring
    """The public keyring of a key directory, or of its ``keyring.json``."""
    from sdnloop.wire import load_keys

    path = Path(keys)
    return load_keys(path.parent if path.is_file() else path, None).keyring


def check_run(run, max_software_late: float = 0.02) -> list[Check]:
    """Every check on a read :class:`sdnloop.log.RunLog`."""
    return judge_run(run, max_software_late)[0]


def judge_run(run, max_software_late: float = 0.02) -> tuple[list[Check], dict[str, Any]]:
    """Every check on a read :class:`sdnloop.log.RunLog`, and the run's cost
    (:func:`~sdnloop.check.cost.realised_cost`)."""
    from controller.design.loop_design import design_of_run

    scenario = run.scenario()
    setup = design_of_run(run)  # the gain the run used, as its log names it
    opts = run.meta.options if run.meta is not None else {}
    safe_input = opts.get("safe_input")
    hop_allowance = 0.0
    for source, e in run.sourced_events():  # live services announce their settings when they start
        if e.kind != "started":
            continue
        role, data = role_of_source(source), event_detail(e)[1]  # who said it: the stream, not the text
        if safe_input is None and role == "actuator":
            safe_input = data.get("safe_input")
        if role == "pathsim":  # logs before it was recorded: none
            hop_allowance = float(data.get("hop_allowance_s", 0.0))
    try:
        radius = setup.loop_radius() if setup.K is not None else None
    except (ValueError, TypeError):
        radius = None
    why = begins_mid_run(opts)
    v = arrange(run)
    if why is not None:
        v = since_every_stream_began(v, setup.h)
    cut = find_cut(run, setup.h, setup.d, v)
    cost_view = v
    if cut is not None:  # the rules judge what the log holds whole; the cut itself is completeness's
        v = until_the_cut(v, cut)
        # the cost over the periods whose input is known: x_k for k <= k_last + d + 1
        cost_view = replace(v, states={k: x for k, x in v.states.items() if k <= cut.k_last + setup.d + 1})
    att = attribute(v, setup.d, setup.h, scenario.m)
    time_scale = run.meta.time_scale if run.meta is not None else 1.0
    cost = realised_cost(cost_view, setup, setup.d, scenario.q, mid_run=why)
    if cut is not None:
        cost["note"] = "; ".join(filter(None, [cost["note"], f"the log is cut at t = {cut.end_t:.6g}"]))
    if safe_input is not None and any(x != 0 for x in safe_input):
        cost["note"] = "; ".join(filter(None, [cost["note"], "the watchdog's safe input is not zero: the "
                                               "exact expectation assumes the strategy's input on every "
                                               "dropout"]))
    # a loop whose flows cross shared links: the delay and dropout rules judge the flows' own draws
    links = link_records(run)
    v_flows, att_flows = v, att
    if links:
        v_flows, att_flows = own_view(v, links), own_attribution(v, links, setup.d, setup.h, scenario.m)
    rules = [
        check_deadline_rule(v, setup.d, setup.h, scenario.q, safe_input, setup.strategy, _planner(setup)),
        check_model(v, setup.A_h, setup.B_h, setup.d, setup.h, setup.noise_std),
        check_delays(v_flows, setup.dists, processes=setup.processes, cut=cut is not None),
        check_dropout(att_flows, setup.p, tau=dependence_time(setup.processes, setup.d * setup.h)),
        check_timing(v, att, setup.d, setup.h, time_scale, max_software_late, hop_allowance),
        check_stability(v, setup.p, setup.p_max, radius,
                        iid=all(getattr(pr, "iid", True) for pr in setup.processes)),
        *([check_links(v, links, setup.d, setup.h)] if links else []),
    ]
    completeness = check_completeness(run, v, mid_run=why, cut_end=cut_before_end(opts), cut=cut)
    if cut is None:
        return [*rules, completeness], cost
    for c in rules:  # each says how far it judged
        c.detail += cut.note()
    return [completeness, *rules], cost  # the cut is what is wrong with this log: it comes first
