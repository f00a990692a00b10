"""Does the measured cost's confidence interval hold? Coverage across seeds against the exact E J_N.

For each scenario and run count ``n``, ``--reps`` independent Monte Carlo samples of ``n`` runs
(the vectorised engine ``sdnloop simulate`` uses; sample ``r`` seeded by ``(SEED, scenario, n, r)``)
each give an interval for ``E J_N`` at 95 % and 99 %, compared with the exact ``E J_N`` of
:func:`controller.design.cost.loop_cost`. Reported per case: the coverage of the normal interval
(mean +- z s / sqrt(n), for comparison), of the studentized bootstrap that ships
(:mod:`sdnloop.offline.cost_interval`), the share of samples the trust rule accepts and the
bootstrap's coverage among them. A coverage is **held** when a one-sided binomial test does not
reject "coverage >= nominal" at level 0.05 (``P(X <= hits | nominal) >= 0.05``).

    python -m bench.cost_coverage [--reps 1000] [--runs 100,1000,10000] [--only paper,vector]
                                  [--out bench/results-cost-coverage.json]
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from controller.design.loop_design import LoopDesign, design_loop
from sdnloop.offline.cost_interval import RESAMPLES, bootstrap_t_bounds, judge, studentized_resamples
from sdnloop.offline.montecarlo import simulate_batch
from sdnloop.scenario import load_scenario

SEED = 2027
CONFIDENCES = (0.95, 0.99)
EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _paper(**overrides) -> LoopDesign:
    return design_loop(load_scenario(EXAMPLES / "paper-stable.toml", overrides))


#: name -> (what it is, the loop). Each runs over its scenario's run.steps.
SCENARIOS: dict[str, tuple[str, Any]] = {
    "paper": ("the paper's example (p = e^-2): P(J > t) ~ t^-2..3", _paper),
    "paper-noise": ("the same with process noise 0.5", lambda: _paper(**{"run.process_noise": 0.5})),
    "paper-fast": ("flows of rate 1 (p = e^-4): lighter tail",
                   lambda: _paper(flows=[{"delay": "exp:rate=1.0"}] * 2)),
    "paper-edge": ("flows of rate 0.35 (p = 0.247, radius 0.88): E|x|^4 diverges",
                   lambda: _paper(flows=[{"delay": "exp:rate=0.35"}] * 2)),
    "fig3": ("Fig. 3's blue curve: the r = 0.5 gain on the r = 0.2 network (not mean-square stable)",
             lambda: design_loop(load_scenario(EXAMPLES / "paper-unstable.toml"), design_p=math.exp(-2.0))),
    "vector": ("examples/vector-mixed.toml: rare dropouts (p = 0.0013) in a short transient",
               lambda: design_loop(load_scenario(EXAMPLES / "vector-mixed.toml"))),
    "pareto-noise": ("examples/lab-pareto-loss.toml: noise-driven, p = 0.0012",
                     lambda: design_loop(load_scenario(EXAMPLES / "lab-pareto-loss.toml"))),
    "paper-40": ("the paper's example over 40 steps (the cores-engine test's case)",
                 lambda: _paper(**{"run.steps": 40})),
}


def held(hits: int, total: int, nominal: float) -> bool | None:
    """Not rejected by the one-sided binomial test of coverage >= nominal at level 0.05."""
    if total == 0:
        return None
    return bool(stats.binom.cdf(hits, total, nominal) >= 0.05)


def run_case(name: str, index: int, n: int, reps: int) -> dict[str, Any]:
    setup = SCENARIOS[name][1]()
    horizon = setup.require_scenario().run.steps
    exact = setup.cost(horizon, spread=True)
    t0 = time.monotonic()
    tally = {c: {"normal": 0, "boot": 0, "boot_low": 0, "boot_high": 0, "trusted": 0, "trusted_hits": 0}
             for c in CONFIDENCES}
    # per sample: the runs' sd over the exact one, and where the bootstrap interval left the exact value
    # (0 inside, -1 below it, +1 above it), so that any trust threshold can be judged afterwards
    spread: list[float] = []
    side: dict[float, list[int]] = {c: [] for c in CONFIDENCES}
    for r in range(reps):
        res = simulate_batch(setup.A_h, setup.B_h, setup.require_gain(), setup.p_model, setup.d, setup.h,
                             setup.dists, setup.x0, horizon, n, np.random.default_rng([SEED, index, n, r]),
                             setup.noise_std, Q=setup.Q, R=setup.R)
        J = res.cost
        assert J is not None
        mean, sd = float(J.mean()), float(J.std(ddof=1))
        se = sd / math.sqrt(n)
        t = studentized_resamples(J, np.random.default_rng([SEED, index, n, r, 1]), RESAMPLES)
        spread.append(sd / exact.sd if exact.sd else math.nan)
        for conf in CONFIDENCES:
            z = stats.norm.ppf(0.5 + conf / 2)
            row = tally[conf]
            row["normal"] += mean - z * se <= exact.total <= mean + z * se
            lo, hi = bootstrap_t_bounds(t, mean, se, conf)
            trusted = judge(lo, hi, mean, sd, exact.sd).trusted  # the rule simulate and sweep apply
            hit = lo <= exact.total <= hi
            row["boot"] += hit
            row["boot_low"] += exact.total < lo
            row["boot_high"] += exact.total > hi
            side[conf].append(-1 if exact.total < lo else 1 if exact.total > hi else 0)
            row["trusted"] += trusted
            row["trusted_hits"] += trusted and hit
    out: dict[str, Any] = {"scenario": name, "runs": n, "reps": reps, "horizon": horizon,
                           "J_exact": exact.total, "J_sd_exact": exact.sd, "loop_radius": exact.loop_radius,
                           "seconds": round(time.monotonic() - t0, 1), "by_confidence": {},
                           "sd_over_exact": [round(v, 5) for v in spread],
                           "exact_outside": {str(c): v for c, v in side.items()}}
    for conf, row in tally.items():
        out["by_confidence"][str(conf)] = {
            "normal_coverage": row["normal"] / reps, "normal_held": held(row["normal"], reps, conf),
            "bootstrap_coverage": row["boot"] / reps, "bootstrap_held": held(row["boot"], reps, conf),
            "exact_below_interval": row["boot_low"], "exact_above_interval": row["boot_high"],
            "trusted_share": row["trusted"] / reps, "trusted": row["trusted"],
            "trusted_hits": row["trusted_hits"],
            "trusted_coverage": row["trusted_hits"] / row["trusted"] if row["trusted"] else None,
            "trusted_held": held(row["trusted_hits"], row["trusted"], conf)}
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=1000)
    ap.add_argument("--runs", default="100,1000,10000")
    ap.add_argument("--only", default=",".join(SCENARIOS))
    ap.add_argument("--out", default=None, metavar="FILE.json")
    args = ap.parse_args(argv)
    cases = []
    names = [s for s in args.only.split(",") if s]
    for name in names:
        if name not in SCENARIOS:
            raise SystemExit(f"--only: unknown scenario {name!r} (one of {', '.join(SCENARIOS)})")
    for name in names:
        for n in (int(v) for v in args.runs.split(",")):
            case = run_case(name, list(SCENARIOS).index(name), n, args.reps)
            cases.append(case)
            for conf, c in case["by_confidence"].items():
                tc = "n/a" if c["trusted_coverage"] is None else f"{c['trusted_coverage']:.3f}"
                print(f"{name:13s} n={n:<6d} {float(conf):.0%}: normal {c['normal_coverage']:.3f}, "
                      f"bootstrap-t {c['bootstrap_coverage']:.3f} (held {c['bootstrap_held']}), "
                      f"trusted {c['trusted']}/{args.reps} covering {tc} (held {c['trusted_held']}) "
                      f"[{case['seconds']} s]", flush=True)
    result = {"seed": SEED, "reps": args.reps, "resamples": RESAMPLES,
              "scenarios": {k: v[0] for k, v in SCENARIOS.items() if k in names}, "cases": cases}
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")
    return result


if __name__ == "__main__":
    main()
