"""The simulator: vectorised Monte Carlo against the exact second moment, and against the cores.

Statistics: fixed seeds; bands are two-sided normal bands on the mean of |x_k|^2 over independent
runs, Bonferroni-corrected over the k they are compared at (family-wise confidence 99 %).
The horizon is kept short on purpose: |x_k|^2 is heavy tailed (for the stable example the fourth
moment grows ~1.57x per step faster than the square of the second), so the CLT band is only
trustworthy for the first few tens of steps at 1e5 runs (see docs/paper-notes.md).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from helpers import PAPER_TOML
from helpers import sdnloop as _cli
from scipy import stats

from controller.design.riccati import solve_dare
from controller.design.second_moment import mean_square
from sdnloop.discretize import discretize
from sdnloop.distributions import parse_delay
from sdnloop.offline.montecarlo import simulate_batch

STEPS = 15
FAMILY = 0.99
PER_K = 1 - (1 - FAMILY) / (STEPS + 1)  # Bonferroni over k = 0..STEPS


def _paper(rate: float):
    A_h, B_h = discretize(0.25, 1.0, 1.0)
    p_design = math.exp(-0.5 * 2 * 2)  # the gain of Fig. 3 is designed for r = 0.5 on both flows
    K = solve_dare(A_h, B_h, np.eye(1), np.eye(1), p_design, 2).K
    dists = [parse_delay(f"exp:rate={rate}")] * 2
    return A_h, B_h, K, p_design, dists, math.exp(-rate * 2 * 2)


def _contains(lo, exact, hi):
    tol = 1e-9 * np.abs(exact)  # steps k <= d are deterministic: zero-width bands, rounding only
    return (lo - tol <= exact) & (exact <= hi + tol)


@pytest.mark.parametrize("rate", [0.5, 0.2])
def test_monte_carlo_band_contains_exact_second_moment(rate):
    A_h, B_h, K, p_design, dists, p = _paper(rate)
    res = simulate_batch(A_h, B_h, K, p_design, 2, 1.0, dists, [2.0], STEPS, 100_000,
                         np.random.default_rng(20260), confidence=PER_K)
    exact = mean_square(A_h, B_h, K, p, 2, [2.0], STEPS, p_model=p_design)
    inside = _contains(res.ms_lo, exact, res.ms_hi)
    assert inside.all(), f"exact outside the band at k={np.nonzero(~inside)[0].tolist()}"
    # dropout rate inside its 99.9 % Clopper-Pearson interval around the theory
    lo, hi = stats.beta.ppf([0.0005, 0.9995], [res.dropouts, res.dropouts + 1],
                            [res.decisions - res.dropouts + 1, res.decisions - res.dropouts])
    assert lo <= p <= hi


def test_band_detects_a_wrong_dropout_model():
    """The same comparison with the predictor's p mistaken for the actual one must fail (r = 0.2)."""
    A_h, B_h, K, p_design, dists, _ = _paper(0.2)
    res = simulate_batch(A_h, B_h, K, p_design, 2, 1.0, dists, [2.0], STEPS, 100_000,
                         np.random.default_rng(20260), confidence=PER_K)
    wrong = mean_square(A_h, B_h, K, p_design, 2, [2.0], STEPS)  # pretends p = e^-2
    assert not _contains(res.ms_lo, wrong, res.ms_hi).all()


def test_seed_makes_runs_identical_and_noise_matches_exact():
    A_h, B_h, K, p_design, dists, _ = _paper(0.5)
    a = simulate_batch(A_h, B_h, K, p_design, 2, 1.0, dists, [2.0], 10, 500, np.random.default_rng(7),
                       noise_std=0.3)
    b = simulate_batch(A_h, B_h, K, p_design, 2, 1.0, dists, [2.0], 10, 500, np.random.default_rng(7),
                       noise_std=0.3)
    np.testing.assert_array_equal(a.ms, b.ms)
    res = simulate_batch(A_h, B_h, K, p_design, 2, 1.0, dists, [2.0], STEPS, 100_000,
                         np.random.default_rng(11), noise_std=0.3, confidence=PER_K)
    exact = mean_square(A_h, B_h, K, p_design, 2, [2.0], STEPS, noise_std=0.3)
    assert _contains(res.ms_lo, exact, res.ms_hi).all()
    json.dumps(res.ms.tolist())


def test_long_runs_of_an_unstable_plant_follow_the_exact_curve_without_drift():
    """No dropouts (one flow with a constant delay inside dh): the loop is deterministic, so every
    run's |x_k|^2 must equal the exact curve to rounding, here over 300 steps of an open-loop
    unstable 2-state plant while the closed loop decays over a hundred orders of magnitude. (The
    predictor's sum once ran as S_{k+1} = A S_k + B u_k - A^d B u_{k-d}, whose rounding error grows
    at |A_h| per step: at k = 200 the paper's example read 4e11 for an exact 8e-27.)"""
    from controller.design.loop_design import design_loop
    from sdnloop.scenario import scenario_from_dict

    raw = {"A": [[0.3, 1.0], [0.0, 0.2]], "B": [[0.0], [1.0]], "h": 0.5, "d": 3, "x0": [1.0, -1.0],
           "flows": [{"delay": "const:value=0.4"}]}
    setup = design_loop(scenario_from_dict(raw))
    assert setup.p == 0.0
    steps = 300
    res = simulate_batch(setup.A_h, setup.B_h, setup.require_gain(), setup.p_model, setup.d, setup.h,
                         setup.dists, setup.x0, steps, 3, np.random.default_rng(1))
    exact = mean_square(setup.A_h, setup.B_h, setup.require_gain(), setup.p, setup.d, setup.x0, steps)
    assert exact[-1] < 1e-100 * exact[0]
    np.testing.assert_allclose(res.ms, exact, rtol=1e-6, atol=0)


def test_cores_engine_agrees_with_vectorised_engine():
    """Same scenario, both engines: per-k Welch z on the mean of |x_k|^2, and the dropout rates."""
    from controller.design.loop_design import design_loop
    from sdnloop.offline.simulate import simulate_cores
    from sdnloop.scenario import scenario_from_dict

    raw = {"A": 0.25, "B": 1.0, "h": 1.0, "d": 2, "x0": [2.0],
           "flows": [{"delay": "exp:rate=0.35"}, {"delay": "gamma:shape=2,rate=1.5"}]}
    setup = design_loop(scenario_from_dict(raw))
    K = setup.require_gain()
    cores = simulate_cores(setup, STEPS, 3000, 100, confidence=0.99)
    vec = simulate_batch(setup.A_h, setup.B_h, K, setup.p_model, setup.d, setup.h, setup.dists, setup.x0,
                         STEPS, 100_000, np.random.default_rng(5), confidence=0.99)
    # standard errors back from the 99 % half widths
    z99 = stats.norm.ppf(0.995)
    se_c = (cores.ms_hi - cores.ms) / z99
    se_v = (vec.ms_hi - vec.ms) / z99
    se = np.sqrt(se_c**2 + se_v**2)
    det = se == 0  # k <= d: both deterministic, must agree exactly
    np.testing.assert_allclose(cores.ms[det], vec.ms[det], rtol=1e-12)
    z = np.abs(cores.ms[~det] - vec.ms[~det]) / se[~det]
    assert z.max() < stats.norm.ppf(1 - (1 - FAMILY) / 2 / z.size), z.round(2).tolist()
    # dropouts: two-proportion z test at 99.9 %
    p1, n1 = cores.dropout_rate, cores.decisions
    p2, n2 = vec.dropout_rate, vec.decisions
    pool = (cores.dropouts + vec.dropouts) / (n1 + n2)
    zd = abs(p1 - p2) / math.sqrt(pool * (1 - pool) * (1 / n1 + 1 / n2))
    assert zd < stats.norm.ppf(0.9995)
    assert abs(p2 - setup.p) < 4 * math.sqrt(setup.p * (1 - setup.p) / n2)


# The paper's example (Section IV), from the one file that holds it.
SCENARIO = PAPER_TOML.read_text()


def test_cli_json_keys_and_cores_log_passes_check(tmp_path):
    scen = tmp_path / "paper.toml"
    scen.write_text(SCENARIO)
    args = ("simulate", "--scenario", str(scen), "--steps", "20", "--runs", "2000", "--seed", "3", "--json")
    out = _cli(*args)
    assert out.returncode == 0, out.stderr
    payload = json.loads(out.stdout)
    assert payload["runs"] == 2000 and payload["steps"] == 20
    for key in ("ms", "ms_lo", "ms_hi", "ms_exact"):
        assert len(payload[key]) == 21
    assert payload["ms_exact"][0] == pytest.approx(4.0) and 0.05 < payload["dropout_rate"] < 0.25
    # the band: its method named, and per k whether it can be trusted and why (the first k are
    # deterministic: a point band, trusted)
    assert payload["band"]["method"].startswith("studentized bootstrap")
    assert len(payload["band_trusted"]) == len(payload["band_why"]) == 21
    assert payload["band_trusted"][0] and payload["ms_lo"][0] == payload["ms_hi"][0] == pytest.approx(4.0)
    assert "loop_radius" in payload and "ms_radius" not in payload
    again = _cli(*args)
    assert json.loads(again.stdout)["ms"] == payload["ms"]  # deterministic by seed
    log = tmp_path / "run.mcap"
    cores = _cli("simulate", "--scenario", str(scen), "--steps", "300", "--runs", "1", "--cores",
                 "--out", str(log))
    assert cores.returncode == 0, cores.stderr
    assert "cores Monte Carlo" in cores.stdout
    check = _cli("check", str(log))
    assert check.returncode == 0, check.stdout


def test_cli_unstabilizable_needs_a_gain_and_fig3_gain_diverges(tmp_path):
    scen = tmp_path / "slow.toml"
    scen.write_text(SCENARIO.replace("rate=0.5", "rate=0.2"))
    out = _cli("simulate", "--scenario", str(scen), "--steps", "10", "--runs", "10")
    assert out.returncode == 2 and "--design-p" in out.stderr and "Traceback" not in out.stderr
    fig3 = _cli("simulate", "--scenario", str(scen), "--steps", "40", "--runs", "1000",
                "--design-p", repr(math.exp(-2.0)), "--json")
    payload = json.loads(fig3.stdout)
    assert payload["stabilizable"] is False and payload["mean_square_stable"] is False
    assert payload["ms_exact"][-1] > 100 * payload["ms_exact"][0]
    bad = _cli("simulate", "--scenario", str(scen), "--runs", "0")
    assert bad.returncode == 2


def test_cli_reports_the_exact_cost_beside_the_measured_one_with_its_interval(tmp_path):
    """simulate --json: the exact E J_N of the scenario's loop over the run's steps and the runs' mean
    with its 99 % studentized-bootstrap interval (its coverage measured by bench/cost_coverage.py),
    the method named, the verdict on whether to trust it; fixed by the seed."""
    from controller.design.loop_design import design_loop
    from sdnloop.scenario import load_scenario

    scen = tmp_path / "paper.toml"
    scen.write_text(SCENARIO)
    args = ("simulate", "--scenario", str(scen), "--steps", "40", "--runs", "1000", "--seed", "1", "--json")
    out = _cli(*args)
    assert out.returncode == 0, out.stderr
    cost = json.loads(out.stdout)["cost"]
    exact = design_loop(load_scenario(scen)).cost(40, spread=True)
    assert cost["horizon"] == 40 and cost["exact"]["J"] == pytest.approx(exact.total, rel=1e-12)
    assert cost["exact"]["J_per_step"] == pytest.approx(exact.total / 40, rel=1e-12)
    assert cost["exact"]["J_sd"] == pytest.approx(exact.sd, rel=1e-12)
    m = cost["measured"]
    assert m["runs"] == 1000 and m["confidence"] == 0.99 and m["method"].startswith("studentized bootstrap")
    assert m["trusted"] is True, m["why"]
    lo, hi = m["ci"]
    assert lo <= exact.total <= hi
    assert m["ci_per_step"] == [pytest.approx(lo / 40), pytest.approx(hi / 40)]
    assert json.loads(_cli(*args).stdout)["cost"] == cost  # the runs and the bootstrap: by the seed
    text = _cli(*args[:-1])
    assert "exact     E J_40 = " in text.stdout and "interval  trusted" in text.stdout


def test_cli_cost_of_a_diverging_loop_is_reported_and_a_bad_weight_is_one_line(tmp_path):
    scen = tmp_path / "slow.toml"
    scen.write_text(SCENARIO.replace("rate=0.5", "rate=0.2"))
    out = _cli("simulate", "--scenario", str(scen), "--steps", "30", "--runs", "200",
               "--design-p", repr(math.exp(-2.0)), "--json")
    cost = json.loads(out.stdout)["cost"]
    assert cost["exact"]["J_infinite"] is None and cost["exact"]["loop_radius"] > 1  # infinite in JSON: null
    assert cost["exact"]["J"] > 0 and "trusted" in cost["measured"]
    bad = tmp_path / "bad.toml"
    bad.write_text(SCENARIO.replace("Q = [[1.0]]", "Q = [[1.0, 0.0], [0.0, 1.0]]"))
    proc = _cli("simulate", "--scenario", str(bad), "--json")
    assert proc.returncode == 2 and proc.stdout == ""
    assert len(proc.stderr.strip().splitlines()) == 1 and "Q" in proc.stderr
    assert "Traceback" not in proc.stderr
