"""``sdnloop check`` on real MCAP logs written by the cores-under-a-virtual-clock simulator.

A valid log passes every check; altering one record (a late copy marked applied, an applied u
changed, a record deleted, a state nudged) makes a check fail and name that record.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from helpers import paper_scenario, sdnloop

from controller.design.loop_design import design_loop
from sdnloop.check import JOINED, arrange, check_run, realised_cost
from sdnloop.check.run import check_log
from sdnloop.log.contract import TOPIC_APPLY, TOPIC_ARRIVAL, TOPIC_COMMAND, TOPIC_META, TOPIC_STATE
from sdnloop.log.reader import read_run
from sdnloop.log.writer import RunLogWriter
from sdnloop.offline.simulate import simulate_log
from sdnloop.result import jsonable

PAPER = paper_scenario()


def simulated_log(path: Path, raw: dict, steps: int, seed: int) -> Path:
    simulate_log(path, raw, steps, seed)
    return path


@pytest.fixture(scope="module")
def good_log(tmp_path_factory) -> Path:
    return simulated_log(tmp_path_factory.mktemp("check") / "good.mcap", PAPER, 600, 5)


def rewrite(src: Path, dst: Path, edit) -> None:
    """Copy a log record by record; ``edit(topic, dict) -> dict | None`` may alter or drop one."""
    run = read_run(src)
    rows = []
    for topic, tl in run.topics.items():
        for rec, t_ns, source in zip(tl.dicts(), tl.log_time_ns, tl.sources, strict=True):
            rows.append((int(t_ns), topic, source, rec))
    rows.sort(key=lambda r: (r[0], r[1] != TOPIC_META))
    with RunLogWriter(dst, flush_interval_s=None) as w:
        for t_ns, topic, source, rec in rows:
            new = edit(topic, dict(rec))
            if new is not None:
                w.write(topic, new, t_ns, source=source)


def failing(path: Path) -> dict[str, dict]:
    return {c.name: c.as_dict() for c in check_run(read_run(path)) if not c.ok}


def test_valid_log_passes_every_check(good_log):
    checks = check_run(read_run(good_log))
    assert [c.name for c in checks] == ["deadline_rule", "model_consistency", "delays", "dropout_rate",
                                        "timing", "stability", "completeness"]
    assert all(c.ok for c in checks), [c.detail for c in checks if not c.ok]


def test_cli_exit_codes_and_json(good_log, tmp_path):
    out = sdnloop("check", str(good_log), "--json")
    assert out.returncode == 0, out.stderr
    payload = json.loads(out.stdout)
    assert payload["ok"] is True and {c["name"] for c in payload["checks"]} >= {"deadline_rule", "delays"}
    text = sdnloop("check", str(good_log))
    assert text.returncode == 0 and "all checks pass" in text.stdout
    missing = sdnloop("check", str(tmp_path / "nope.mcap"))
    assert missing.returncode == 2 and "Traceback" not in missing.stderr
    assert len(missing.stderr.strip().splitlines()) == 1


def test_the_runs_cost_is_information_beside_its_expectation(tmp_path):
    """check --json has a cost entry: the realised J_N of the run, from /plant/state and the inputs
    the plant held (/actuator/apply), equal to the virtual run's own, beside the exact E J_N of the
    loop the log names and Markov's bound P(J_N >= J) <= E J_N / J; it passes or fails nothing."""
    from controller.design.cost import path_cost
    from sdnloop.scenario import scenario_from_dict

    log = tmp_path / "run.mcap"
    raw = {**PAPER, "run": {**PAPER.get("run", {}), "process_noise": 0.3}}
    run = simulate_log(log, raw, 300, 9)
    setup = design_loop(scenario_from_dict(raw))
    out = sdnloop("check", str(log), "--json")
    assert out.returncode == 0, out.stdout
    payload = json.loads(out.stdout)
    cost = payload["cost"]
    assert cost["information"] is True and "cost" not in {c["name"] for c in payload["checks"]}
    n = 300 + setup.d  # the plant samples x_0..x_{steps+d}, as a live one
    assert cost["horizon"] == n
    assert cost["J"] == pytest.approx(path_cost(run.x[:-1], run.inputs, setup.Q, setup.R), rel=1e-12)
    assert cost["J_per_step"] == pytest.approx(cost["J"] / n, rel=1e-12)
    assert cost["J_exact"] == pytest.approx(setup.cost(n).total, rel=1e-12)
    assert cost["markov_bound"] == pytest.approx(min(1.0, cost["J_exact"] / cost["J"]))
    assert cost["note"] == ""
    text = sdnloop("check", str(log))
    assert f"cost (information, not a check): this run's J_{n} = " in text.stdout

    def drop(topic, rec):
        return None if topic == TOPIC_STATE and rec["k"] == 120 else rec

    gap = tmp_path / "gap.mcap"
    rewrite(log, gap, drop)
    short = json.loads(sdnloop("check", str(gap), "--json").stdout)["cost"]
    assert short["horizon"] == 120 and "k=120 is missing" in short["note"]
    assert short["J"] == pytest.approx(path_cost(run.x[:120], run.inputs[:120], setup.Q, setup.R), rel=1e-12)
    # a recorder that joined late has no x_0: no cost, said so
    joined = realised_cost(arrange(read_run(log)), setup, setup.d, 1, mid_run=JOINED)
    assert joined["J"] is None and "joined" in joined["note"]


def _late_dropout(path: Path):
    """A k that was dropped although a copy arrived late, with that copy's flow and the command's u."""
    run = read_run(path)
    arrivals = [a for a in run.records(TOPIC_ARRIVAL) if not a.on_time]
    applies = {a.k: a for a in run.records(TOPIC_APPLY)}
    commands = {c.k: c for c in run.records(TOPIC_COMMAND)}
    for a in arrivals:
        if a.k in applies and not applies[a.k].applied:
            return applies[a.k], a, commands[a.k]
    raise AssertionError("the log has no dropout with a late copy")


def test_late_copy_marked_applied_is_named(good_log, tmp_path):
    apply, late, cmd = _late_dropout(good_log)

    def edit(topic, rec):
        if topic == TOPIC_APPLY and rec["k"] == apply.k:
            rec.update(applied=True, flow=late.flow, u=list(cmd.u))
        return rec

    bad = tmp_path / "late-applied.mcap"
    rewrite(good_log, bad, edit)
    fails = failing(bad)
    assert "deadline_rule" in fails
    named = fails["deadline_rule"]["records"]
    assert {"topic": TOPIC_APPLY, "k": apply.k, "seq": apply.seq} == {key: named[0][key] for key in
                                                                     ("topic", "k", "seq")}
    assert "after its deadline" in named[0]["why"]
    # the forged input also breaks the plant trace right after its application time
    assert fails["model_consistency"]["records"][0]["k"] == apply.k + 2 + 1


def test_late_copy_relabelled_on_time_is_named(good_log, tmp_path):
    apply, late, cmd = _late_dropout(good_log)

    def edit(topic, rec):
        if topic == TOPIC_APPLY and rec["k"] == apply.k:
            rec.update(applied=True, flow=late.flow, u=list(cmd.u))
        if topic == TOPIC_ARRIVAL and rec["k"] == late.k and rec["flow"] == late.flow:
            rec.update(on_time=True)
        return rec

    bad = tmp_path / "relabelled.mcap"
    rewrite(good_log, bad, edit)
    named = failing(bad)["deadline_rule"]["records"]
    assert any(r["topic"] == TOPIC_ARRIVAL and r["k"] == late.k and r["seq"] == late.seq for r in named)


def test_changed_applied_u_is_named(good_log, tmp_path):
    run = read_run(good_log)
    target = next(a for a in run.records(TOPIC_APPLY) if a.applied and a.k > 10)

    def edit(topic, rec):
        if topic == TOPIC_APPLY and rec["k"] == target.k:
            rec["u"] = [rec["u"][0] + 0.25]
        return rec

    bad = tmp_path / "u-changed.mcap"
    rewrite(good_log, bad, edit)
    fails = failing(bad)
    first = fails["deadline_rule"]["records"][0]
    assert (first["topic"], first["k"], first["seq"]) == (TOPIC_APPLY, target.k, target.seq)
    assert fails["deadline_rule"]["offending"] == 1
    # the plant did not see that input: x_{k+d+1} disagrees (and only that step)
    assert [r["k"] for r in fails["model_consistency"]["records"]] == [target.k + 3]


def test_nudged_state_and_deleted_record_are_named(good_log, tmp_path):
    def nudge(topic, rec):
        if topic == TOPIC_STATE and rec["k"] == 8:
            rec["x"] = [rec["x"][0] * (1 + 1e-6)]
        return rec

    bad = tmp_path / "nudged.mcap"
    rewrite(good_log, bad, nudge)
    named = failing(bad)["model_consistency"]["records"]
    assert [(r["topic"], r["k"]) for r in named] == [(TOPIC_STATE, 8), (TOPIC_STATE, 9)]

    def drop(topic, rec):
        return None if topic == TOPIC_COMMAND and rec["k"] == 77 else rec

    gone = tmp_path / "deleted.mcap"
    rewrite(good_log, gone, drop)
    detail = failing(gone)["completeness"]["detail"]
    assert "/controller/command" in detail and "77" in detail


def test_wrong_configured_delays_fail_ks_and_dropout(tmp_path):
    log = simulated_log(tmp_path / "fast.mcap", {**PAPER, "flows": [{"delay": "exp:rate=0.8"}] * 2}, 600, 3)

    def relabel(topic, rec):
        if topic == TOPIC_META:
            rec["scenario"]["flows"] = [{"delay": "exp:rate=0.5"}] * 2
        return rec

    lie = tmp_path / "relabelled-meta.mcap"
    rewrite(log, lie, relabel)
    fails = failing(lie)
    assert {"delays", "dropout_rate"} <= set(fails)


def test_noisy_loop_passes_and_loss_is_accounted(tmp_path):
    raw = {**PAPER, "flows": [{"delay": "exp:rate=0.5,loss=0.1"}, {"delay": "gamma:shape=2,rate=1"}],
           "run": {"process_noise": 0.05}}
    log = simulated_log(tmp_path / "noisy.mcap", raw, 800, 9)
    checks = {c.name: c for c in check_run(read_run(log))}
    assert all(c.ok for c in checks.values()), {n: c.detail for n, c in checks.items() if not c.ok}
    assert checks["delays"].extra["flows"][0]["lost"] > 40


def test_short_run_trend_is_inconclusive(tmp_path):
    log = simulated_log(tmp_path / "short.mcap", PAPER, 12, 1)
    stab = next(c for c in check_run(read_run(log)) if c.name == "stability")
    assert stab.ok and stab.extra["observed"] == "inconclusive"


def test_truncated_log_needs_recovered_and_reports_unfinished(good_log, tmp_path):
    cut = tmp_path / "cut.mcap"
    shutil.copy(good_log, cut)
    data = cut.read_bytes()
    cut.write_bytes(data[: len(data) - 200])
    out = sdnloop("check", str(cut))
    assert out.returncode == 2 and "Traceback" not in out.stderr


def test_recovered_log_is_checked(good_log, tmp_path):
    """A log cut short (writer killed): --recovered reads it and flags it unfinished; after
    ``sdnloop recover`` the rescued records pass the paper's rules."""
    cut = tmp_path / "cut.mcap"
    data = good_log.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.97)])
    raw = sdnloop("check", str(cut), "--recovered", "--json")
    assert raw.returncode in (0, 1), raw.stderr
    checks = {c["name"]: c for c in json.loads(raw.stdout)["checks"]}
    assert not checks["completeness"]["ok"] and "unfinished" in checks["completeness"]["detail"]
    fixed = tmp_path / "fixed.mcap"
    rec = sdnloop("recover", str(cut), str(fixed))
    assert rec.returncode == 0, rec.stderr
    out = sdnloop("check", str(fixed), "--json")
    checks = {c["name"]: c for c in json.loads(out.stdout)["checks"]}
    for name in ("deadline_rule", "model_consistency", "delays", "dropout_rate"):
        assert checks[name]["ok"], checks[name]["detail"]


def _deadline_rule_by_hand(v, d: int, h: float, q: int, safe_input) -> list[dict]:
    """The deadline rule read clause by clause, one record at a time, as Section II states it: an
    independent reading to hold the column-wise check against."""
    def same(a, b):
        return len(a) == len(b) and all(abs(x - y) <= 1e-12 * (1.0 + abs(y))
                                        for x, y in zip(a, b, strict=True))

    def name(topic, r, why):
        return {"topic": topic, "k": r["k"], "seq": r["seq"], "why": why}

    bad, tol = [], 1e-9 * max(1.0, h)
    for r in (r for lst in v.arrivals.values() for r in lst):
        deadline = (r["k"] + d) * h
        if r["on_time"] != (r["t_arrive"] <= deadline + tol):
            bad.append(name(TOPIC_ARRIVAL, r, f"on_time={r['on_time']} but t_arrive={r['t_arrive']:.9g} "
                                              f"and the deadline is {deadline:.9g}"))
    allowed = [[0.0] * q] + ([list(safe_input)] if safe_input is not None else [])
    for k, a in sorted(v.applies.items()):
        deadline = (k + d) * h
        if abs(a["t_deadline"] - deadline) > tol:
            bad.append(name(TOPIC_APPLY, a,
                            f"t_deadline={a['t_deadline']:.9g}, expected (k+d)h = {deadline:.9g}"))
        on_time = sorted((r for r in v.arrivals.get(k, []) if r["t_arrive"] <= deadline + tol),
                         key=lambda r: (r["t_arrive"], r["flow"]))
        if a["applied"]:
            mine = [r for r in v.arrivals.get(k, []) if r["flow"] == a["flow"]]
            if not mine:
                bad.append(name(TOPIC_APPLY, a,
                                f"applied a copy from flow {a['flow']} that never arrived"))
            elif mine[0]["t_arrive"] > deadline + tol:
                bad.append(name(TOPIC_APPLY, a, f"applied the copy from flow {a['flow']} that arrived at "
                                                f"{mine[0]['t_arrive']:.9g}, after its deadline "
                                                f"{deadline:.9g}"))
            elif on_time and mine[0]["t_arrive"] > on_time[0]["t_arrive"] + tol:
                bad.append(name(TOPIC_APPLY, a, f"applied flow {a['flow']} "
                                                f"(t={mine[0]['t_arrive']:.9g}), but "
                                                f"flow {on_time[0]['flow']} arrived first "
                                                f"(t={on_time[0]['t_arrive']:.9g})"))
            cmd = v.commands.get(k)
            if cmd is None:
                bad.append(name(TOPIC_APPLY, a, "applied a command that was never sent"))
            elif not same(a["u"], cmd["u"]):
                bad.append(name(TOPIC_APPLY, a,
                                f"applied u={a['u']}, but the command of k={k} is u={cmd['u']}"))
        else:
            expired = a["t_applied"] > deadline + h + tol
            if on_time and not expired:
                bad.append(name(TOPIC_APPLY, a, f"dropout, but flow {on_time[0]['flow']} arrived on time "
                                                f"(t={on_time[0]['t_arrive']:.9g} <= {deadline:.9g})"))
            if not any(same(a["u"], w) for w in allowed):
                bad.append(name(TOPIC_APPLY, a, f"dropout applied u={a['u']}, expected zeros"))
    return bad


def test_the_deadline_screen_names_exactly_what_the_full_rule_names(good_log):
    """The column-wise deadline rule names exactly the records a clause-by-clause reading names: on
    a log with many kinds of tampering, with and without a safe input."""
    import random

    from sdnloop.check import arrange, check_deadline_rule

    run = read_run(good_log)
    setup = design_loop(run.scenario())
    view = arrange(run)
    rng = random.Random(3)
    for k in rng.sample(sorted(view.applies), 60):
        a = dict(view.applies[k])
        how = rng.choice(["flip", "flow", "u", "deadline", "safe"])
        if how == "flip":
            a["applied"] = not a["applied"]
        elif how == "flow":
            a["flow"] = rng.choice([None, 1, 2, 3])
        elif how == "u":
            a["u"] = [a["u"][0] + rng.choice([1e-13, 1e-6, 1.0])]
        elif how == "deadline":
            a["t_deadline"] += rng.choice([1e-12, 1e-6])
        else:
            a["u"] = [0.5]
        view.applies[k] = a
    for k in rng.sample(sorted(view.arrivals), 40):
        view.arrivals[k] = [dict(r, on_time=not r["on_time"]) if rng.random() < 0.5
                            else dict(r, t_arrive=r["t_arrive"] + 3.0) for r in view.arrivals[k]]
    for safe in (None, [0.5]):
        fast = check_deadline_rule(view, setup.d, setup.h, 1, safe)
        full = _deadline_rule_by_hand(view, setup.d, setup.h, 1, safe)
        assert not fast.ok and len(fast.records) > 50
        first = full[0]
        assert fast.records == full and fast.detail == (
            f"{len(full)} violation(s); first: "
            f"{first['topic']} k={first['k']} seq={first['seq']}: {first['why']}")


@pytest.mark.timeout(60)
def test_a_forged_huge_k_is_reported_not_a_hang(good_log, tmp_path):
    bad = tmp_path / "huge_k.mcap"
    rewrite(good_log, bad, lambda topic, r: {**r, "k": 10**15} if topic == TOPIC_STATE and r["k"] == 300
            else r)
    fails = failing(bad)
    assert "/plant/state: k missing [300, 603, 604, 605, 606]..." in fails["completeness"]["detail"]


def test_a_dropout_despite_an_on_time_copy_passes_only_if_decided_after_the_next_sample(good_log, tmp_path):
    """The actuator's expired decision (frozen past t_d + h): a dropout although a copy came on time is
    the rule only when the decision came after the plant's next sample; a moment earlier it is named."""
    run = read_run(good_log)
    sc = run.scenario()
    applies = {a.k: a for a in run.records(TOPIC_APPLY)}
    k = next(a.k for a in run.records(TOPIC_ARRIVAL) if a.on_time and applies[a.k].applied)
    deadline = (k + sc.d) * sc.h

    def dropped_at(t_applied):
        def edit(topic, rec):
            if topic == TOPIC_APPLY and rec["k"] == k:
                rec.update(applied=False, flow=None, u=[0.0] * sc.q, t_applied=t_applied)
            return rec
        return edit

    expired, early = tmp_path / "expired.mcap", tmp_path / "early.mcap"
    rewrite(good_log, expired, dropped_at(deadline + sc.h * 1.001))
    rewrite(good_log, early, dropped_at(deadline + sc.h * 0.999))
    assert "deadline_rule" not in failing(expired)
    named = failing(early)["deadline_rule"]["records"]
    assert named[0]["k"] == k and "arrived on time" in named[0]["why"]


def _scipy_stats_tests(monkeypatch) -> None:
    """The checks' KS, binomial and Theil-Sen tests replaced by scipy.stats's own."""
    from scipy import stats

    from sdnloop.check import significance

    def ks_test(sample, cdf):
        res = stats.kstest(sample, lambda t: cdf(t))
        return float(res.statistic), float(res.pvalue)

    def theil_sen(y, x, alpha=0.95):
        return tuple(float(v) for v in stats.theilslopes(y, x, alpha=alpha))

    monkeypatch.setattr(significance, "ks_test", ks_test)
    monkeypatch.setattr(significance, "binom_pvalue", lambda k, n, p: stats.binomtest(k, n, p).pvalue)
    monkeypatch.setattr(significance, "theil_sen", theil_sen)


def test_the_verdict_is_the_one_scipy_stats_gives(good_log, demo_log, tmp_path, monkeypatch):
    # a live demo, a simulated run, one with losses and a gamma flow, one whose delays fail KS
    noisy = simulated_log(tmp_path / "noisy.mcap", {
        **PAPER, "flows": [{"delay": "exp:rate=0.5,loss=0.1"}, {"delay": "gamma:shape=2,rate=1"}]}, 800, 9)
    fast = simulated_log(tmp_path / "fast.mcap", {**PAPER, "flows": [{"delay": "exp:rate=0.8"}] * 2}, 600, 3)
    lie = tmp_path / "relabelled-meta.mcap"
    rewrite(fast, lie, lambda topic, rec: {**rec, "scenario": {**rec["scenario"], "flows": [
        {"delay": "exp:rate=0.5"}] * 2}} if topic == TOPIC_META else rec)
    logs = [demo_log[0], good_log, noisy, lie]
    printed = [sdnloop("check", "--json", str(log)) for log in logs]
    _scipy_stats_tests(monkeypatch)
    for log, out in zip(logs, printed, strict=True):
        assert out.returncode in (0, 1), out.stderr
        expected = jsonable({**check_log(log).as_dict(), "log": str(log)})
        assert json.loads(out.stdout) == json.loads(json.dumps(expected)), log
    relabelled = {c["name"]: c for c in json.loads(printed[-1].stdout)["checks"]}
    assert not relabelled["delays"]["ok"]  # the KS test did fail where it must
