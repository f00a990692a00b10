"""Duplication, reordering by a second delay, a rate-limited link and trace-driven flows, each
against an independent computation (fixed seeds; confidence stated where a test is statistical)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pathsim.draws import KeyedDelays
from pathsim.netem import NetemFlows, NetemUnsupported, netem_plan_for
from pathsim.shaper import Shaper
from sdnloop.check import clopper_pearson, dropout_interval
from sdnloop.distributions import dropout_probability, parse_delay
from sdnloop.errors import InputError
from sdnloop.impairments import MIN_TRACE_FOR_DEPENDENCE, FlowProcess, dependence_time
from sdnloop.scenario import scenario_from_dict
from sdnloop.traces import load_trace

PLANT = {"A": [[0.25]], "B": [[1.0]], "h": 1.0, "d": 2, "x0": [2.0]}
N = 20_000  # copies per statistical test
CONFIDENCE = 0.999  # Clopper-Pearson level of each statistical test: a false alarm 1 in 1000 runs


def _scenario(*flows: dict, **extra):
    return scenario_from_dict({**PLANT, "flows": list(flows), **extra})


def _first_arrivals(process, seed: int, flow: int = 1, n: int = N) -> np.ndarray:
    """When each k's first copy arrives after kh, through the real shaper and the keyed draws."""
    shaper = Shaper(flow, KeyedDelays(process, seed, flow), transmit=process.transmit)
    first = np.full(n, np.inf)
    for k in range(n):
        for dec in shaper.admit_copies(k, float(k)):
            if dec.delay is not None:
                first[k] = min(first[k], dec.delay)
    return first


def _within(hits: int, n: int, exact: float) -> None:
    lo, hi = clopper_pearson(hits, n, CONFIDENCE)
    assert lo <= exact <= hi, (hits / n, exact, lo, hi)


def test_duplication_gives_a_second_chance_and_the_exact_marginal():
    # exp(0.5) copies lost w.p. 0.1, duplicated w.p. 0.4: on time by dh = 2 w.p. 1 - (1-q)(1-Pq)
    sc = _scenario({"delay": "exp:rate=0.5,loss=0.1", "duplicate": 0.4})
    q = 0.9 * (1 - math.exp(-1.0))
    exact = 1 - (1 - q) * (1 - 0.4 * q)
    assert sc.distributions()[0].cdf(2.0) == pytest.approx(exact, rel=1e-12)
    assert dropout_probability(sc.distributions(), 2.0) == pytest.approx(1 - exact, rel=1e-12)
    first = _first_arrivals(sc.processes()[0], seed=3)
    _within(int(np.sum(first <= 2.0)), N, exact)
    # a copy lost outright can still arrive through its duplicate: no copy at all w.p. l (1 - P (1 - l))
    _within(int(np.sum(np.isinf(first))), N, 0.1 * (1 - 0.4 * 0.9))


def test_a_duplicate_is_the_same_whoever_asks_and_an_iid_flow_keeps_its_draws():
    sc = _scenario({"delay": "exp:rate=0.5", "duplicate": 0.3}, {"delay": "exp:rate=0.5"})
    a, b = KeyedDelays(sc.processes()[0], 5, 1), KeyedDelays(sc.processes()[0], 5, 1)
    ks = [700, 3, 255, 256, 3]
    assert [a.duplicate(k) for k in ks] == [b.duplicate(k) for k in reversed(ks)][::-1]
    # the copy's own delays are those of the same flow without duplication (the duplicates draw apart)
    plain = _scenario({"delay": "exp:rate=0.5"})
    assert np.array_equal(KeyedDelays(sc.processes()[0], 5, 1).first(600),
                          KeyedDelays(plain.processes()[0], 5, 1).first(600))
    assert sc.processes()[0].iid and not KeyedDelays(sc.processes()[1], 5, 2).duplicates


def test_reordering_by_a_second_delay_is_the_mixture_and_copies_overtake():
    sc = _scenario({"delay": "const:value=2.5", "reorder": 0.3, "reorder_delay": "uniform:low=0,high=1"})
    assert sc.distributions()[0].cdf(2.0) == pytest.approx(0.3)  # only the second law is on time
    assert sc.distributions()[0].cdf(0.5) == pytest.approx(0.15)
    delays = KeyedDelays(sc.processes()[0], 11, 1).first(N)
    _within(int(np.sum(delays <= 2.0)), N, 0.3)
    _within(int(np.sum(delays <= 0.5)), N, 0.15)
    arrive = np.arange(N) + delays  # sent every h = 1: a reordered copy overtakes the one before it
    assert np.sum(np.diff(arrive) < 0) > 0
    assert sc.processes()[0].iid


def test_the_rate_limited_link_serialises_copies_as_computed_by_hand():
    # T = 0.3: copies handed to the link at 0, 0.1 and 1.0 leave it at 0.3, 0.6 and 1.3, then wait d
    shaper = Shaper(1, lambda k: [1.0, 0.5, 0.2][k], transmit=0.3)
    out = [shaper.admit(k, t) for k, t in enumerate([0.0, 0.1, 1.0])]
    assert [d.t_out for d in out] == pytest.approx([1.3, 1.1, 1.5])
    assert [d.delay for d in out] == pytest.approx([1.3, 1.0, 0.5])  # t_out - t_in, the link included
    assert [d.k for d in shaper.pop_due(10.0)] == [1, 0, 2]


def test_a_rate_limit_the_period_can_carry_shifts_the_law_by_the_transmission_time():
    sc = _scenario({"delay": "exp:rate=0.5", "link_rate": 100.0, "packet_bytes": 40, "duplicate": 0.5})
    pr = sc.processes()[0]
    assert pr.transmit == pytest.approx(0.4)
    q1, q2 = 1 - math.exp(-0.5 * 1.6), 1 - math.exp(-0.5 * 1.2)  # copy after T, duplicate after 2T
    assert sc.distributions()[0].cdf(2.0) == pytest.approx(1 - (1 - q1) * (1 - 0.5 * q2), rel=1e-12)
    _within(int(np.sum(_first_arrivals(pr, seed=2) <= 2.0)), N, 1 - (1 - q1) * (1 - 0.5 * q2))
    assert pr.copy_law.cdf(2.0) == pytest.approx(q1)  # what a copy's shaped record shows


def test_a_copy_the_path_loses_still_took_the_link_so_its_duplicate_is_sent_second():
    """With loss, the duplicate of a lost copy still waits behind it on the link (2T), as the
    design's first-arrival law has it; were a lost copy to take no link time, its duplicate would
    arrive T earlier and the shaper would beat the design's p (0.368 against 0.357 here)."""
    sc = _scenario({"delay": "exp:rate=0.5,loss=0.5", "link_rate": 100.0, "packet_bytes": 40,
                    "duplicate": 0.5})
    pr = sc.processes()[0]
    _within(int(np.sum(_first_arrivals(pr, seed=5) <= 2.0)), N, float(sc.distributions()[0].cdf(2.0)))
    shaper = Shaper(1, lambda k: [math.inf, 0.0][k], transmit=0.4)
    assert shaper.admit(0, 0.0).lost  # on the link all the same, until 0.4
    assert shaper.admit(1, 0.1).t_out == pytest.approx(0.8)  # so the next copy waits behind it


def test_a_trace_is_replayed_exactly_looped_or_lost_past_its_end(tmp_path):
    f = tmp_path / "trace.csv"
    f.write_text("delay\n0.5\nlost\n2.5\n1.0\n", encoding="utf-8")
    sc = _scenario({"trace": str(f)})
    assert KeyedDelays(sc.processes()[0], 0, 1).first(6).tolist() == [0.5, math.inf, 2.5, 1.0, 0.5, math.inf]
    once = _scenario({"trace": str(f), "trace_loop": False})
    assert KeyedDelays(once.processes()[0], 0, 1).first(6).tolist() == [0.5, math.inf, 2.5, 1.0,
                                                                        math.inf, math.inf]
    # the design's p is the trace's empirical fraction not on time by dh = 2: 2 of 4
    assert dropout_probability(sc.distributions(), 2.0) == pytest.approx(0.5)
    assert not sc.processes()[0].iid
    # a k column: ks not in the file are lost
    g = tmp_path / "k.csv"
    g.write_text("# k, delay\n0,0.1\n3,0.2\n", encoding="utf-8")
    assert load_trace(g).delays.tolist() == [0.1, math.inf, math.inf, 0.2]


def test_a_short_trace_cannot_be_judged_and_a_long_ones_dependence_is_its_own(tmp_path):
    f = tmp_path / "short.csv"
    f.write_text("\n".join(["0.5", "3"] * 20), encoding="utf-8")
    short = _scenario({"trace": str(f)})
    tau = dependence_time(short.processes(), 2.0)
    assert math.isinf(tau) and dropout_interval(10, 40, 0.95, tau) is None
    rng = np.random.default_rng(1)
    n = 4000
    # i.i.d. states held for blocks of 8 copies: corr at lag j is 1 - j/8,
    # so tau = 1 + 2 sum_{j<8} (1 - j/8) = 8
    bursts = np.repeat(rng.random(n // 8) < 0.3, 8)
    g = tmp_path / "long.csv"
    g.write_text("\n".join("3" if b else "0.5" for b in bursts), encoding="utf-8")
    assert len(bursts) >= MIN_TRACE_FOR_DEPENDENCE
    tau_long = dependence_time(_scenario({"trace": str(g)}).processes(), 2.0)
    # one trace is one chain: over seeds 0..19 the estimate ran 7.4 to 30.8 (mean 9.3), never below
    # the exact 8 by more than 0.7, so the interval it gives is wide rather than narrow; seed 1: 7.96
    assert tau_long == pytest.approx(8.0, abs=1.0)


def test_a_trace_from_an_earlier_runs_log_replays_its_flow(tmp_path):
    from controller.design.loop_design import design_loop
    from sdnloop.offline.simulate import write_virtual_log

    sc = _scenario({"delay": "exp:rate=0.5", "duplicate": 0.5}, {"delay": "exp:rate=0.5,loss=0.2"})
    log = tmp_path / "run.mcap"
    run = write_virtual_log(log, design_loop(sc), 300, seed=9)
    for flow in (1, 2):
        trace = load_trace(log, flow=flow)
        assert np.array_equal(trace.delays, run.delays[:, flow - 1])  # the copy's own, not the duplicate's
    replayed = _scenario({"trace": str(log), "trace_flow": 2})
    assert np.array_equal(KeyedDelays(replayed.processes()[0], 0, 1).first(300), run.delays[:, 1])


def test_a_simulated_run_with_duplicates_logs_them_and_checks_clean(tmp_path):
    from controller.design.loop_design import design_loop
    from sdnloop.check import check_run
    from sdnloop.log.contract import TOPIC_REJECT
    from sdnloop.log.reader import read_run
    from sdnloop.offline.simulate import write_virtual_log

    sc = _scenario({"delay": "exp:rate=0.5", "duplicate": 0.5, "reorder": 0.2,
                    "reorder_delay": "const:value=0"}, {"delay": "exp:rate=0.5"})
    log = tmp_path / "dup.mcap"
    write_virtual_log(log, design_loop(sc), 2000, seed=4)
    run = read_run(log)
    shaped = [r for r in run.flows()[1].records]
    dups = [r for r in shaped if r.duplicate]
    assert 800 < len(dups) < 1200  # w.p. 0.5 over 2000 copies
    rejects = run.records(TOPIC_REJECT)
    # the actuator takes the first arrival of (k, flow) and refuses the second as a repeat
    assert rejects and {r.reason for r in rejects} == {"duplicate"}
    assert len(rejects) == len(dups)
    verdict = {c.name: c for c in check_run(run)}
    for name in ("deadline_rule", "model_consistency", "completeness", "delays", "dropout_rate"):
        assert verdict[name].ok, (name, verdict[name])


@pytest.mark.parametrize(("flow", "needle"), [
    ({"delay": "exp:rate=0.5", "reorder": 0.2}, "reorder: expected reorder = P together with reorder_delay"),
    ({"delay": "exp:rate=0.5", "link_rate": 10.0}, "link_rate: expected link_rate = R"),
    ({"delay": "exp:rate=0.5", "link_rate": 10.0, "packet_bytes": 20}, "flows.0: link_rate: sending a copy"),
    ({"delay": "exp:rate=0.5", "duplicate": 1.0}, "duplicate"),
    ({"delay": "exp:rate=0.5", "reorder": 0.1, "reorder_delay": "const:value=0,loss=0.1"}, "reorder_delay"),
    ({}, "delay: required field is missing"),
    ({"delay": "exp:rate=0.5", "trace_flow": 1}, "trace_flow"),
])
def test_bad_new_fields_name_the_field(flow, needle):
    with pytest.raises(InputError) as err:
        _scenario(flow)
    assert needle in str(err.value) and "\n" not in str(err.value)


def test_bad_traces_name_the_file_and_row(tmp_path):
    f = tmp_path / "bad.csv"
    f.write_text("0.5\n-1\n", encoding="utf-8")
    with pytest.raises(InputError, match=r"row 2: expected a delay in seconds >= 0 or 'lost'"):
        _scenario({"trace": str(f)})
    with pytest.raises(InputError, match="a trace flow replays its recorded delays; remove delay"):
        f.write_text("0.5\n", encoding="utf-8")
        _scenario({"trace": str(f), "delay": "exp:rate=1"})
    with pytest.raises(InputError, match="no such file"):
        _scenario({"trace": str(tmp_path / "none.csv")})
    with pytest.raises(InputError, match="trace_flow = I"):
        (tmp_path / "x.mcap").write_bytes(b"not a log")
        _scenario({"trace": str(tmp_path / "x.mcap")})


def test_netem_words_for_duplicate_reorder_and_rate_and_none_for_a_trace(tmp_path):
    sc = _scenario({"delay": "uniform:low=0.1,high=0.3", "duplicate": 0.05, "reorder": 0.1,
                    "reorder_delay": "const:value=0", "link_rate": 1000.0, "packet_bytes": 100})
    args = netem_plan_for(sc.processes()[0], 1, time_scale=0.01).args
    # 0.1..0.3 model s at 10 ms of wall time per model second: 2 ms +- 1 ms on the wire
    assert args[:3] == ["delay", "2000.000us", "1000.000us"]
    assert args[args.index("duplicate") + 1] == "5%"
    assert args[args.index("reorder"):args.index("reorder") + 4] == ["reorder", "10%", "gap", "1"]
    # 100 bytes in 0.1 model s = 0.001 wall s: 800 000 bit/s
    assert args[args.index("rate") + 1] == "800000bit"
    other = _scenario({"delay": "uniform:low=0.1,high=0.3", "reorder": 0.1,
                       "reorder_delay": "const:value=0.05"})
    with pytest.raises(NetemUnsupported, match="netem's reorder sends at once"):
        netem_plan_for(other.processes()[0])

    # the backend plans every flow before it creates anything: the words reach its qdisc
    planned = NetemFlows(sc.processes(), time_scale=0.01).plans[0].args
    assert planned == args and planned[-2:] == ["limit", "10000"]
    f = tmp_path / "t.csv"
    f.write_text("0.5\n", encoding="utf-8")
    with pytest.raises(NetemUnsupported, match="no trace replay"):
        netem_plan_for(_scenario({"trace": str(f)}).processes()[0])


def test_check_holds_a_trace_flow_to_its_trace_entry_by_entry(tmp_path):
    from sdnloop.check import LogView, check_delays

    f = tmp_path / "trace.csv"
    f.write_text("0.5\nlost\n2.5\n", encoding="utf-8")
    sc = _scenario({"trace": str(f)})
    trace = sc.processes()[0].trace

    def view(delays):
        recs = {k: {"seq": k, "k": k, "flow": 1, "t_in": float(k), "delay": d,
                    "t_out": None if d is None else k + d}
                for k, d in enumerate(delays)}
        return LogView({}, {}, {1: recs}, {}, {}, [], [])

    replayed = [None if math.isinf(trace.at(k)) else trace.at(k) for k in range(7)]
    assert check_delays(view(replayed), sc.distributions(), processes=sc.processes()).ok
    tampered = view([*replayed[:4], 0.7, *replayed[5:]])
    off = check_delays(tampered, sc.distributions(), processes=sc.processes())
    assert not off.ok and off.extra["flows"][0]["mismatches"] == 1 and [r["k"] for r in off.records] == [4]


def test_netem_scales_a_bare_law_to_wall_time_as_it_does_a_flow_process():
    law = parse_delay("const:value=2")
    bare = NetemFlows([law], time_scale=0.01).plans[0]
    process = NetemFlows([FlowProcess(law)], time_scale=0.01).plans[0]
    assert bare.latency_s == process.latency_s == pytest.approx(0.02)
