"""The live loop over Zenoh and the simulator agree on the dropout rate and on E|x_k|^2.

One short ``sdnloop demo`` run (five processes on loopback) of the paper's example with process
noise, so that the loop has a stationary second moment: its time average over the run estimates
``lim E|x_k|^2``, which the exact recursion and the vectorised simulator give independently.

- dropout: live rate against the simulator's, two-proportion z test at 99.9 %;
- E|x|^2: batch-means interval (10 batches, Student t, 99.9 %) of the live time average must hold
  the exact stationary value and the simulator's estimate.

Both comparisons assume the live loop kept its deadlines; on an overloaded machine it does not
(copies late through software, decisions reaching the plant late), and the test says so and skips.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import paper_toml, run_sdnloop
from scipy import stats

from controller.design.loop_design import design_loop
from controller.design.second_moment import mean_square
from sdnloop.check import check_run
from sdnloop.log.reader import read_run
from sdnloop.offline.montecarlo import simulate_batch

SCENARIO = paper_toml(process_noise=0.5)  # the paper's example with process noise
STEPS, BURN_IN = 400, 40


@pytest.mark.slow
def test_live_loop_matches_simulator(tmp_path):
    scen = tmp_path / "noisy.toml"
    scen.write_text(SCENARIO)
    log = tmp_path / "live.mcap"
    cmd = ["demo", "--scenario", str(scen), "--steps", str(STEPS),
           "--time-scale", "0.02", "--seed", "11", "--out", str(log), "--no-plot"]
    proc = run_sdnloop(*cmd, capture_output=True, text=True, timeout=240)
    assert log.exists(), proc.stderr[-2000:]
    run = read_run(log)
    checks = {c.name: c for c in check_run(run)}
    timing = checks["timing"]
    if not timing.ok:
        pytest.skip("the live loop missed deadlines through software on this (loaded) machine: "
                    + timing.detail)
    for name in ("deadline_rule", "model_consistency", "delays", "completeness"):
        assert checks[name].ok, checks[name].detail

    setup = design_loop(run.scenario())
    K = setup.require_gain()
    sim = simulate_batch(setup.A_h, setup.B_h, K, setup.p_model, setup.d, setup.h, setup.dists,
                         setup.x0, 120, 4000, np.random.default_rng(2), noise_std=setup.noise_std)

    # dropout: live against simulator
    drop = checks["dropout_rate"].extra
    n1, k1 = drop["decisions"], drop["dropouts"]
    n2, k2 = sim.decisions, sim.dropouts
    pool = (k1 + k2) / (n1 + n2)
    z = abs(k1 / n1 - k2 / n2) / math.sqrt(pool * (1 - pool) * (1 / n1 + 1 / n2))
    assert z < stats.norm.ppf(0.9995), (k1 / n1, k2 / n2)

    # stationary E|x|^2: live time average (batch means) against exact and simulator
    xs = np.array([r.x for r in sorted(run.records("/plant/state"), key=lambda r: r.k)])
    sq = np.einsum("ij,ij->i", xs, xs)[BURN_IN:]
    batches = np.array([b.mean() for b in np.array_split(sq, 10)])
    half = stats.t.ppf(0.9995, df=9) * batches.std(ddof=1) / math.sqrt(10)
    live = sq.mean()
    exact = mean_square(setup.A_h, setup.B_h, K, setup.p, setup.d, setup.x0, 300, setup.noise_std,
                        p_model=setup.p_model)[-1]
    simulated = float(sim.ms[BURN_IN:].mean())
    assert abs(live - exact) < half, (live, half, exact)
    assert abs(live - simulated) < half, (live, half, simulated)
