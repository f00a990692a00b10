"""Correlated delays and bursty loss (sdnloop.impairments), each held against an independent
computation: the Gilbert-Elliott chain's closed forms, the 4-state chain's stationary law from an
eigenvector, the Gaussian copula's rank correlation, and the dropout interval's coverage."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from pathsim.draws import KeyedDelays
from sdnloop.check import clopper_pearson, dropout_interval
from sdnloop.distributions import dropout_probability, parse_delay
from sdnloop.errors import InputError
from sdnloop.impairments import dependence_time, flow_process, parse_loss_model
from sdnloop.scenario import scenario_from_dict

EXP = parse_delay("exp:rate=0.5")


def _bursts(lost: np.ndarray) -> np.ndarray:
    """Lengths of the runs of consecutive losses."""
    edges = np.diff(np.r_[0, lost.astype(int), 0])
    return np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)


def test_gilbert_elliott_loss_rate_and_burst_length_match_the_closed_forms():
    """Simple Gilbert (bad = 1, good = 0): loss rate p / (p + r), mean burst 1 / r (geometric)."""
    p, r = 0.05, 0.25
    model = parse_loss_model(f"gemodel:p={p},r={r}")
    assert model.loss_rate == pytest.approx(p / (p + r), rel=1e-12)
    lost = model.sample_lost(np.random.default_rng(11), (2000, 200))  # 200 chains of 2000 copies
    # the loss indicator is a two-state chain with lag-1 correlation 1 - p - r: variance inflation
    tau = (1 + (1 - p - r)) / (1 - (1 - p - r))
    se = math.sqrt(model.loss_rate * (1 - model.loss_rate) * tau / lost.size)
    assert abs(lost.mean() - p / (p + r)) < 4 * se
    bursts = np.concatenate([_bursts(lost[1:-1, c]) for c in range(lost.shape[1])])
    assert abs(bursts.mean() - 1 / r) < 4 * math.sqrt((1 - r) / r**2 / bursts.size)


def test_gilbert_elliott_with_partial_loss_in_each_state():
    p, r, bad, good = 0.1, 0.3, 0.6, 0.02
    model = parse_loss_model(f"gemodel:p={p},r={r},bad={bad},good={good}")
    pi_bad = p / (p + r)
    assert model.loss_rate == pytest.approx(pi_bad * bad + (1 - pi_bad) * good, rel=1e-12)
    lost = model.sample_lost(np.random.default_rng(5), (1500, 200))
    assert abs(lost.mean() - model.loss_rate) < 0.01


def test_four_state_loss_rate_is_the_stationary_mass_of_the_loss_states():
    """netem's 4-state model: a copy is lost when the chain enters 3 (burst) or 4 (isolated)."""
    p13, p31, p32, p23, p14 = 0.02, 0.2, 0.3, 0.3, 0.01
    model = parse_loss_model(f"state:p13={p13},p31={p31},p32={p32},p23={p23},p14={p14}")
    P = np.array([[1 - p13 - p14, 0, p13, p14], [0, 1 - p23, p23, 0],
                  [p31, p32, 1 - p31 - p32, 0], [1, 0, 0, 0]])
    w, v = np.linalg.eig(P.T)  # the stationary law: the left eigenvector of eigenvalue 1
    pi = np.real(v[:, np.argmin(np.abs(w - 1))])
    pi /= pi.sum()
    assert model.loss_rate == pytest.approx(pi[2] + pi[3], rel=1e-9)
    lost = model.sample_lost(np.random.default_rng(3), (1500, 200))
    assert abs(lost.mean() - (pi[2] + pi[3])) < 0.005
    # isolated losses (state 4) last one copy: with p32 = p23 = 0 and p31 = 1 every burst has length 1
    isolated = parse_loss_model("state:p13=0.0,p31=1.0,p14=0.05")
    single = isolated.sample_lost(np.random.default_rng(4), (500, 100))
    assert set(np.concatenate([_bursts(single[:, c]) for c in range(100)])) == {1}


@pytest.mark.parametrize("rho", [0.3, 0.8])
def test_correlated_delays_keep_their_law_and_have_the_copulas_rank_correlation(rho):
    """Gaussian copula AR(1): each delay ~ G exactly; Spearman's rho of neighbours is
    (6 / pi) arcsin(rho / 2)."""
    process = flow_process(EXP, rho)
    d = process.sample(np.random.default_rng(8), (1000, 200))  # 200 runs of 1000 copies
    assert np.all(np.isfinite(d)) and np.all(d >= 0)
    thinned = d[:: process.lag()].ravel()  # as good as independent, as the KS test assumes
    assert stats.kstest(thinned, "expon", args=(0, 2.0)).pvalue > 1e-3
    spearman = stats.spearmanr(d[:-1].ravel(), d[1:].ravel()).statistic
    assert spearman == pytest.approx(6 / math.pi * math.asin(rho / 2), abs=0.01)
    # lag 2: the copula's correlation is rho^2
    assert stats.spearmanr(d[:-2].ravel(), d[2:].ravel()).statistic == pytest.approx(
        6 / math.pi * math.asin(rho**2 / 2), abs=0.01)


def test_a_plain_flow_draws_exactly_what_it_drew_before():
    """No impairment: the process is the delay law itself, draw for draw (old seeds keep their runs)."""
    sc = scenario_from_dict({"A": [[0.25]], "B": [[1.0]], "h": 1.0, "d": 2, "x0": [1.0],
                             "flows": [{"delay": "exp:rate=0.5,loss=0.1"}]})
    new = KeyedDelays(sc.flows[0].process, 7, 1).first(600)
    old = KeyedDelays(parse_delay("exp:rate=0.5,loss=0.1"), 7, 1).first(600)
    assert np.array_equal(new, old)


def test_the_design_sees_the_marginal_law():
    """p = prod_i (1 - F_i(dh)) with F_i = (1 - pi_loss) G: the stationary loss of the chain."""
    sc = scenario_from_dict({"A": [[0.25]], "B": [[1.0]], "h": 1.0, "d": 2, "x0": [1.0],
                             "flows": [{"delay": "exp:rate=0.5", "correlation": 0.6,
                                        "loss_model": "gemodel:p=0.05,r=0.25"},
                                       {"delay": "exp:rate=0.5"}]})
    p = float(dropout_probability(sc.distributions(), 2.0))
    by_hand = (1 - (1 - 0.05 / 0.3) * (1 - math.exp(-1.0))) * math.exp(-1.0)
    assert p == pytest.approx(by_hand, rel=1e-12)
    # and a long run of the flows' own draws drops out at that rate
    rng = np.random.default_rng(9)
    drop = np.ones((2000, 200), bool)
    for process in sc.processes():
        drop &= ~(process.sample(rng, (2000, 200)) <= 2.0)
    tau = dependence_time(sc.processes(), 2.0)
    assert abs(drop.mean() - p) < 4 * math.sqrt(p * (1 - p) * tau / drop.size)


def test_the_dependence_time_is_one_for_iid_flows_and_grows_with_burstiness():
    iid = [flow_process(EXP), flow_process(EXP)]
    assert dependence_time(iid, 2.0) == 1.0
    mild = dependence_time([flow_process(EXP, 0.3, "gemodel:p=0.05,r=0.5"), flow_process(EXP)], 2.0)
    bursty = dependence_time([flow_process(EXP, 0.9, "gemodel:p=0.02,r=0.1"), flow_process(EXP)], 2.0)
    assert 1.0 < mild < bursty


@pytest.mark.slow  # a coverage experiment of 1000 repetitions: make test, not make test-fast
def test_the_dropout_interval_holds_its_confidence_on_bursty_flows_where_a_bernoulli_one_does_not():
    """Coverage experiment (seed 7, 1000 runs of 600 decisions each, 95 % intervals): the interval
    on effective counts covers the true marginal p about 95 % of the time; Clopper-Pearson, which
    assumes independent decisions, far less."""
    processes = [flow_process(EXP, 0.9, "gemodel:p=0.02,r=0.1"), flow_process(EXP)]
    p = float(dropout_probability([pr.marginal for pr in processes], 2.0))
    tau = dependence_time(processes, 2.0)
    n, reps = 600, 1000
    rng = np.random.default_rng(7)
    drop = np.ones((n, reps), bool)
    for pr in processes:
        drop &= ~(pr.sample(rng, (n, reps)) <= 2.0)
    ours = naive = 0
    for k in drop.sum(axis=0):
        interval = dropout_interval(int(k), n, 0.95, tau)
        assert interval is not None
        ours += interval[0] <= p <= interval[1]
        lo, hi = clopper_pearson(int(k), n, 0.95)
        naive += lo <= p <= hi
    # 95 % of 1000: 950, binomial sd 6.9; a 93 % floor is 3 sd below
    assert ours >= 930, ours
    assert naive < 800, naive  # measured 69 % here: the Bernoulli interval is far too narrow
    # too few independent decisions: no verdict
    assert dropout_interval(30, 100, 0.95, tau) is None


@pytest.mark.parametrize(("flow", "needle"), [
    ({"delay": "exp:rate=0.5,loss=0.1", "loss_model": "gemodel:p=0.1,r=0.5"}, "either in the delay spec"),
    ({"delay": "exp:rate=0.5", "loss_model": "gemodel:p=0.1"}, "missing r"),
    ({"delay": "exp:rate=0.5", "loss_model": "gemodel:p=1.5,r=0.5"}, "probability in [0, 1]"),
    ({"delay": "exp:rate=0.5", "loss_model": "markov:p=0.1"}, "unknown loss model"),
    ({"delay": "exp:rate=0.5", "loss_model": "state:p13=0.8,p31=0.5,p14=0.5"}, "add up to more than 1"),
    ({"delay": "exp:rate=0.5", "correlation": 1.0}, "correlation"),
])
def test_bad_impairments_name_the_field(flow, needle):
    with pytest.raises(InputError) as err:
        scenario_from_dict({"A": [[0.25]], "B": [[1.0]], "h": 1.0, "d": 2, "x0": [1.0], "flows": [flow]})
    assert needle in str(err.value) and "\n" not in str(err.value)
