"""``sdnloop resim`` of a live demo's log, nothing changed: the live run's decisions, record for record.

The live loop's cores re-run on an in-memory bus and a virtual clock, each copy reaching the
actuator when the log says it did (software lateness included): every command, every actuator
decision and applied value equal, every plant state to 1e-12. For the paper's example and for a
2-state plant over 3 flows with bursty loss and duplicates.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import demo
from helpers import sdnloop as _cli

from sdnloop.check import check_run
from sdnloop.log.contract import TOPIC_APPLY, TOPIC_ARRIVAL, TOPIC_COMMAND, TOPIC_REJECT, TOPIC_STATE
from sdnloop.log.reader import read_run

#: A 2-state unstable plant (examples/vector-mixed.toml's) over 3 flows: Gilbert-Elliott bursts
#: with correlated delays, a duplicating flow, a lossy lognormal one; d h near the delays' bulk,
#: so that copies are late, some through software, and decisions differ from k to k.
VECTOR_BURSTY = """\
A = [[0.0, 1.0], [2.0, -0.5]]
B = [[0.0], [1.0]]
h = 0.1
d = 1
x0 = [0.5, 0.0]

[[flows]]
delay = "shifted_exp:shift=0.02,rate=12"
correlation = 0.5
loss_model = "gemodel:p=0.1,r=0.3"

[[flows]]
delay = "gamma:shape=3,rate=25"
duplicate = 0.3

[[flows]]
delay = "lognormal:mu=-2.5,sigma=0.6,loss=0.05"

[run]
steps = 150
time_scale = 0.05
seed = 4
process_noise = 0.01
"""


def _rows(run, topic: str, fields: tuple[str, ...]) -> list[tuple]:
    return [tuple(getattr(r, f) for f in fields) for r in run.records(topic)]


def assert_same_decisions(live_log, resim_log) -> None:
    live, again = read_run(live_log), read_run(resim_log)
    for topic, fields in ((TOPIC_COMMAND, ("k", "u", "x_hat")),
                          (TOPIC_APPLY, ("k", "t_deadline", "t_applied", "applied", "flow", "u")),
                          (TOPIC_ARRIVAL, ("k", "flow", "t_arrive", "on_time"))):
        want, got = _rows(live, topic, fields), _rows(again, topic, fields)
        assert len(got) == len(want) > 0, (topic, len(got), len(want))
        if topic == TOPIC_ARRIVAL:  # the order copies of one instant are logged in may differ
            want, got = sorted(want), sorted(got)
        diff = [(w, g) for w, g in zip(want, got, strict=True) if w != g]
        assert not diff, (topic, len(diff), diff[:2])
    dup = ("reason", "k", "flow", "t")
    assert sorted(r for r in _rows(again, TOPIC_REJECT, dup) if r[0] == "duplicate") == \
        sorted(r for r in _rows(live, TOPIC_REJECT, dup) if r[0] == "duplicate")
    x_live = np.array([r.x for r in live.records(TOPIC_STATE)])
    x_again = np.array([r.x for r in again.records(TOPIC_STATE)])
    assert x_again.shape == x_live.shape  # x_0..x_{steps+d}, as the live plant
    np.testing.assert_allclose(x_again, x_live, rtol=1e-12, atol=1e-12)


def test_the_papers_demo_is_reproduced_record_for_record(demo_log, tmp_path):
    log, _, _ = demo_log
    out = tmp_path / "again.mcap"
    res = _cli("resim", str(log), "--out", str(out), "--json")
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["arrivals"] == "recorded"
    assert_same_decisions(log, out)
    # and check judges it as it judges the live run: a decision the live run took too late
    # through software (a busy machine) is as late in the new log, and fails timing there too
    verdict = {c.name: c.ok for c in check_run(read_run(out))}
    assert verdict == {c.name: c.ok for c in check_run(read_run(log))}, verdict


#: The tests of the module's bursty demo: one worker of the suite runs it once.
BURSTY_DEMO = pytest.mark.xdist_group("resim-bursty-demo")


@pytest.fixture(scope="module")
def bursty_log(tmp_path_factory):
    where = tmp_path_factory.mktemp("bursty")
    scenario = where / "vector-bursty.toml"
    scenario.write_text(VECTOR_BURSTY)
    log = where / "run.mcap"
    r = demo("--scenario", str(scenario), "--out", str(log))
    assert r.returncode == 0, r.stderr.decode()
    return log


def _longest_loss_burst(run, flow: int) -> int:
    """The most consecutive periods in which ``flow`` lost its copy."""
    lost = sorted((r.k, r.t_out is None) for r in run.flows()[flow].records if not r.duplicate)
    longest = current = 0
    for _, gone in lost:
        current = current + 1 if gone else 0
        longest = max(longest, current)
    return longest


@BURSTY_DEMO
def test_a_vector_plant_over_bursty_duplicating_flows_is_reproduced(bursty_log, tmp_path):
    run = read_run(bursty_log)
    assert any(r.reason == "duplicate" for r in run.records(TOPIC_REJECT))  # the run had duplicates
    assert not all(r.applied for r in run.records(TOPIC_APPLY))  # and dropouts
    assert not all(r.on_time for r in run.records(TOPIC_ARRIVAL))  # and copies past their deadline
    # and a burst: flow 1 losing 8 periods in a row (a loss of the same rate, 1 in 4, drawn for each
    # period on its own would do so in 0.16 % of runs of 150 periods)
    assert _longest_loss_burst(run, 1) >= 8
    out = tmp_path / "again.mcap"
    res = _cli("resim", str(bursty_log), "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert_same_decisions(bursty_log, out)


@BURSTY_DEMO
def test_replaying_only_the_draws_says_so_and_drops_software_lateness(bursty_log, tmp_path):
    out = tmp_path / "draws.mcap"
    res = _cli("resim", str(bursty_log), "--arrivals", "draws", "--out", str(out), "--json")
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["arrivals"] == "draws"
    again = read_run(out)
    # each copy arrives exactly when its flow released it, t_in + d_k^i: no time through software
    released = sorted(r.t_out for _, tl in again.flows().items() for r in tl.records
                      if r.t_release is not None)
    arrived = sorted([r.t_arrive for r in again.records(TOPIC_ARRIVAL)]
                     + [r.t for r in again.records(TOPIC_REJECT) if r.reason == "duplicate"])
    assert arrived == released and len(arrived) > 300
    assert all(r.t_applied == r.t_deadline for r in again.records(TOPIC_APPLY))
    text = _cli("resim", str(bursty_log), "--arrivals", "draws", "--out", str(tmp_path / "d2.mcap"))
    assert "the network's draws only" in text.stdout
