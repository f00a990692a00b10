"""Does simulate's band of E|x_k|^2 hold? Coverage across seeds against the exact second moment.

For each scenario, ``--reps`` independent Monte Carlo samples of ``--runs`` runs (sample ``r`` is
``simulate --seed`` of ``SEED + r``, the batches and streams simulate uses) each give, at every k,
the normal band (mean +- z s / sqrt(n), what simulate showed before) and the studentized bootstrap
band with its trust verdict (:mod:`sdnloop.offline.ms_band`), at the stated confidence, compared
with the exact ``E|x_k|^2`` (:func:`controller.design.second_moment.mean_square`). Reported per k:
the coverage of each band, the share of samples the verdict trusts, and the bootstrap band's
coverage among those. A coverage is **held** when the one-sided binomial test of ``coverage >=
nominal`` does not reject at level 0.05 (as in ``bench/cost_coverage.py``).

    python -m bench.band_coverage [--reps 30] [--runs 20000] [--confidence 0.99]
                                  [--only paper,paper-noise] [--out bench/results-band-coverage.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from bench.cost_coverage import SCENARIOS, held
from controller.design.cost import square_norm_spread
from controller.design.second_moment import mean_square
from sdnloop.offline.backend import SerialBackend
from sdnloop.offline.montecarlo import BATCH_RUNS
from sdnloop.offline.ms_band import square_band
from sdnloop.offline.simulate import loop_spec, simulate_vectorized

SEED = 1  # samples use seeds 1..reps, as the 30 seeds did
NAMES = ("paper", "paper-noise", "paper-fast")
REPORT_K = (5, 10, 20, 30, 40, 60)


def run_case(name: str, runs: int, reps: int, confidence: float, steps: int) -> dict[str, Any]:
    setup = SCENARIOS[name][1]()
    K = setup.require_gain()
    exact = mean_square(setup.A_h, setup.B_h, K, setup.p, setup.d, setup.x0, steps, setup.noise_std,
                        p_model=setup.p_model)
    exact_sd = square_norm_spread(setup.A_h, setup.B_h, K, setup.p, setup.d, setup.x0, steps,
                                  setup.noise_std, p_model=setup.p_model)
    tol = 1e-9 * np.abs(exact)  # k <= d: deterministic, zero-width bands
    z = stats.norm.ppf(0.5 + confidence / 2)
    normal = np.zeros(steps + 1, dtype=int)
    boot = np.zeros(steps + 1, dtype=int)
    trusted = np.zeros(steps + 1, dtype=int)
    trusted_hits = np.zeros(steps + 1, dtype=int)
    t0 = time.monotonic()
    spec = loop_spec(setup, K, steps)
    for r in range(reps):
        seed = SEED + r
        res = simulate_vectorized(spec, runs, seed, confidence, SerialBackend(), BATCH_RUNS)
        assert res.sq is not None
        sd = res.sq.std(axis=0, ddof=1)
        half = z * sd / np.sqrt(runs)
        normal += (res.ms - half - tol <= exact) & (exact <= res.ms + half + tol)
        band = square_band(res.sq, confidence, seed, exact_sd, estimate=res.ms)  # as simulate calls it
        hit = (band.lo - tol <= exact) & (exact <= band.hi + tol)
        ok = np.array(band.trusted)
        boot += hit
        trusted += ok
        trusted_hits += hit & ok
    per_k = {}
    for k in (k for k in REPORT_K if k <= steps):
        per_k[str(k)] = {
            "normal_coverage": normal[k] / reps, "normal_held": held(int(normal[k]), reps, confidence),
            "bootstrap_coverage": boot[k] / reps, "bootstrap_held": held(int(boot[k]), reps, confidence),
            "trusted": int(trusted[k]), "trusted_hits": int(trusted_hits[k]),
            "trusted_coverage": trusted_hits[k] / trusted[k] if trusted[k] else None,
            "trusted_held": held(int(trusted_hits[k]), int(trusted[k]), confidence)}
    return {"scenario": name, "runs": runs, "reps": reps, "steps": steps, "confidence": confidence,
            "seconds": round(time.monotonic() - t0, 1), "by_k": per_k,
            # over every k: samples x steps the verdict trusted, and how many of those the band held
            "all_k": {"trusted": int(trusted.sum()), "trusted_hits": int(trusted_hits.sum()),
                      "trusted_held": held(int(trusted_hits.sum()), int(trusted.sum()), confidence),
                      "normal_hits": int(normal.sum()), "bootstrap_hits": int(boot.sum()),
                      "total": reps * (steps + 1)}}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--runs", type=int, default=20000)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--confidence", type=float, default=0.99)
    ap.add_argument("--only", default=",".join(NAMES))
    ap.add_argument("--out", default=None, metavar="FILE.json")
    args = ap.parse_args(argv)
    cases = []
    for name in (s for s in args.only.split(",") if s):
        if name not in SCENARIOS:
            raise SystemExit(f"--only: unknown scenario {name!r} (one of {', '.join(SCENARIOS)})")
        case = run_case(name, args.runs, args.reps, args.confidence, args.steps)
        cases.append(case)
        for k, c in case["by_k"].items():
            tc = "n/a" if c["trusted_coverage"] is None else f"{c['trusted_coverage']:.3f}"
            print(f"{name:12s} k={k:>3}: normal {c['normal_coverage']:.3f}, bootstrap-t "
                  f"{c['bootstrap_coverage']:.3f}, trusted {c['trusted']}/{args.reps} covering {tc} "
                  f"(held {c['trusted_held']})", flush=True)
        a = case["all_k"]
        print(f"{name:12s} all k: trusted {a['trusted']}/{a['total']}, covering {a['trusted_hits']} "
              f"(held {a['trusted_held']}) [{case['seconds']} s]", flush=True)
    result = {"seed": SEED, "reps": args.reps, "runs": args.runs, "confidence": args.confidence,
              "scenarios": {c["scenario"]: SCENARIOS[c["scenario"]][0] for c in cases}, "cases": cases}
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")
    return result


if __name__ == "__main__":
    main()
