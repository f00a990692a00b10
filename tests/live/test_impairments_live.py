"""A bursty flow end to end: the live shaper draws the correlated delays and the Gilbert-Elliott
losses, the log records them, and ``check`` judges the run with the burst-aware interval."""

from __future__ import annotations

import itertools
import json

from helpers import demo, sdnloop

BURSTY = """\
A = [[0.25]]
B = [[1.0]]
h = 1.0
d = 2
x0 = [2.0]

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
