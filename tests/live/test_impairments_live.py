"""A bursty flow end to end: the live shaper draws the correlated delays and the Gilbert-Elliott
losses, the log records them, and ``check`` judges the run with the burst-aware interval."""

from __future__ import annotations

import itertools
import json
import math

from helpers import demo, scalar_plant_toml, sdnloop

PLANT = scalar_plant_toml(2) + "\n"

BURSTY = PLANT + """\
[[flows]]
delay = "exp:rate=0.5"
correlation = 0.6
loss_model = "gemodel:p=0.05,r=0.25"

[[flows]]
delay = "exp:rate=0.5"

[run]
steps = 300
time_scale = 0.01
seed = 4
"""


def test_a_live_run_over_a_bursty_flow_keeps_the_rules_and_is_judged_burst_aware(tmp_path):
    scenario = tmp_path / "bursty.toml"
    scenario.write_text(BURSTY, encoding="utf-8")
    out = tmp_path / "bursty.mcap"
    run = demo("--scenario", str(scenario), "--out", str(out), "--no-plot", timeout=180)
    assert run.returncode == 0, run.stderr.decode()[-2000:]
    summary = json.loads(run.stdout)
    assert summary["dependence_time"] > 1 and summary["p_interval_method"].startswith("clopper-pearson on")
    checked = sdnloop("check", str(out), "--json")
    verdict = {c["name"]: c for c in json.loads(checked.stdout)["checks"]}
    for rule in ("deadline_rule", "model_consistency", "completeness", "delays"):
        assert verdict[rule]["ok"], verdict[rule]
    dropout = verdict["dropout_rate"]
    assert dropout["dependence_time"] > 1 and "effective counts" in dropout["method"], dropout
    assert dropout["ok"], dropout  # network dropouts only: what software did is apart
    # the delays test used every lag-th copy of the correlated flow, all of the i.i.d. one
    flows = {f["flow"]: f for f in verdict["delays"]["flows"]}
    assert flows[1]["every_nth_copy"] > 1 and "every_nth_copy" not in flows[2]
    # the shaper's draws are the model's: some bursts of two or more consecutive losses on flow 1
    lost = sorted(r["k"] for r in _shaped(out, 1) if r["delay"] is None)
    assert any(b - a == 1 for a, b in itertools.pairwise(lost))
    assert verdict["stability"]["iid_dropouts"] is False


def _shaped(path, flow: int) -> list[dict]:
    from sdnloop.log.reader import read_run

    return [r.model_dump() for r in read_run(path).flows()[flow].records]


DUPLICATING = PLANT + """\
[[flows]]
delay = "exp:rate=0.5"
duplicate = 0.5

[[flows]]
trace = "trace.csv"

[run]
steps = 150
time_scale = 0.01
seed = 6
"""

TRACE = "delay\n" + "\n".join(["0.4", "lost", "2.5", "1.2", "0.1", "3.0", "lost", "0.9", "1.9", "5.0"] * 4)


def test_a_live_run_with_a_duplicating_and_a_trace_flow_shapes_exactly_the_keyed_draws(tmp_path):
    """Through the real pathsim service: every copy's delay, every duplicate's and every trace
    entry is the deterministic draw of (seed, flow, k); the actuator keeps one arrival per
    (k, flow) and refuses each later one; check judges the run (the trace is too short for a
    dropout verdict, and says so)."""
    from pathsim.draws import KeyedDelays
    from sdnloop.scenario import load_scenario

    scenario = tmp_path / "dup.toml"
    scenario.write_text(DUPLICATING, encoding="utf-8")
    (tmp_path / "trace.csv").write_text(TRACE, encoding="utf-8")
    out = tmp_path / "dup.mcap"
    run = demo("--scenario", str(scenario), "--out", str(out), "--no-plot", timeout=180)
    assert run.returncode == 0, run.stderr.decode()[-2000:]
    sc = load_scenario(scenario)
    draws = {i: KeyedDelays(sc.flows[i - 1].process, 6, i) for i in (1, 2)}
    copies = {i: [r for r in _shaped(out, i) if not r["duplicate"]] for i in (1, 2)}
    dups = [r for r in _shaped(out, 1) if r["duplicate"]]
    assert len(copies[1]) == len(copies[2]) == 150
    for i in (1, 2):
        for r in copies[i]:
            expected = draws[i](r["k"])
            assert (r["delay"] is None) == math.isinf(expected) and r["delay"] in (None, expected), (i, r)
    assert not any(r["duplicate"] for r in _shaped(out, 2))
    assert [r["delay"] for r in dups] == [draws[1].duplicate(r["k"]) for r in dups]
    assert {r["k"] for r in dups} == {k for k in range(150) if math.isfinite(draws[1].duplicate(k))}
    from sdnloop.log.reader import read_run

    log = read_run(out)
    arrivals = [(a.k, a.flow) for a in log.records("/actuator/arrival")]
    assert len(arrivals) == len(set(arrivals))  # one arrival per (k, flow): the second is refused
    rejects = [r for r in log.records("/actuator/reject") if r.flow == 1]
    assert rejects and {r.reason for r in rejects} <= {"duplicate", "decided"}
    checked = sdnloop("check", str(out), "--json")
    verdict = {c["name"]: c for c in json.loads(checked.stdout)["checks"]}
    for rule in ("deadline_rule", "model_consistency", "completeness", "delays"):
        assert verdict[rule]["ok"], verdict[rule]
    dropout = verdict["dropout_rate"]
    assert dropout["ci"] is None and "cannot judge" in dropout["detail"], dropout
    # its re-simulation runs on exactly the live draws, duplicates included, and decides by them
    again = tmp_path / "again.mcap"
    assert sdnloop("resim", str(out), "--out", str(again)).returncode == 0
    for i in (1, 2):
        def key(r):
            return (r["k"], r["duplicate"], r["delay"])
        assert sorted(map(key, _shaped(again, i))) == sorted(map(key, _shaped(out, i)))
    # decided by the draws alone (software lateness, which load moves, left out): applied exactly when
    # some copy was due by its draw
    by_draws = tmp_path / "by-draws.mcap"
    assert sdnloop("resim", str(out), "--arrivals", "draws", "--out", str(by_draws)).returncode == 0
    due = {r["k"] for i in (1, 2) for r in _shaped(out, i) if r["delay"] is not None and r["delay"] <= 2.0}
    resim = read_run(by_draws).records("/actuator/apply")
    assert resim and [a.applied for a in resim] == [a.k in due for a in resim]
