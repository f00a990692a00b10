"""pathsim costs: delay sampling and CDF throughput per law, and the shaper's per-copy overhead.

The shaper's admit + pop_due cost is what the software shaper adds to a copy's release time before
any I/O, so it bounds from below the release error the live loop can reach.

    python -m bench.bench_pathsim [--draws N] [--copies N]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from pathsim.draws import KeyedDelays
from pathsim.shaper import Shaper
from sdnloop.distributions import dropout_probability, parse_delay

SPECS = ["exp:rate=0.5", "gamma:shape=2,rate=3", "lognormal:mu=-3,sigma=0.5",
         "pareto:scale=0.01,shape=2.5,loss=0.01", "normal:mean=0.2,std=0.05"]


def _best_of(fn, repeats: int = 3) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_pathsim")
    parser.add_argument("--draws", type=int, default=1_000_000, help="vectorised draws per law")
    parser.add_argument("--copies", type=int, default=50_000, help="copies through one shaper")
    args = parser.parse_args(argv)

    figures: dict = {"draws": args.draws, "copies": args.copies, "sample_per_s": {}, "cdf_per_s": {}}
    rng = np.random.default_rng(0)
    t = np.linspace(0, 1, args.draws)
    for spec in SPECS:
        dist = parse_delay(spec)
        figures["sample_per_s"][spec] = args.draws / _best_of(lambda d=dist: d.sample(rng, args.draws))
        figures["cdf_per_s"][spec] = args.draws / _best_of(lambda d=dist: d.cdf(t))

    dists = [parse_delay(s) for s in SPECS]
    n_eval = 2000
    figures["dropout_probability_us"] = 1e6 * _best_of(
        lambda: [dropout_probability(dists, 0.1) for _ in range(n_eval)]) / n_eval

    def shape_all() -> None:
        s = Shaper(1, KeyedDelays(parse_delay("exp:rate=100,loss=0.01"), 1, 1))
        for k in range(args.copies):
            s.admit(k, k * 0.001)
            s.pop_due(k * 0.001)
        s.pop_due(float("inf"))

    per_copy = _best_of(shape_all) / args.copies
    figures["shaper_admit_pop_us_per_copy"] = 1e6 * per_copy
    print(json.dumps(figures, indent=2))
    return figures


if __name__ == "__main__":
    main()
