"""Design for a 50-state plant with d = 10: exact sampling, Lemma 1's DARE (corrected Q-sum, checked
residual and mean-square radius), and the certified p_max (both ends of its bracket proven).
Target: the whole ``controller.design.loop_design.design`` under 1 s.

    python -m bench.bench_design [--repeats N]

The plant (fixed seed): A = U diag(lambda) U' with U random orthogonal and lambda uniform in
[-2, 0.5] (9 unstable modes), B 50 x 5 Gaussian, h = 0.1, d = 10, p = 0.2 (one exponential flow
with rate ln 5, so p = e^{-rate d h} = 0.2). Timed: the DARE and p_max at its default accuracy 1e-6
separately, and ``design`` end to end (sampling, p, p_max at the 1e-5 it uses, DARE). Run with
``OPENBLAS_NUM_THREADS=1`` for figures that do not depend on how many cores BLAS finds free.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time

import numpy as np

TARGET_S = 1.0


def plant(n: int = 50, q: int = 5, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    u, _ = np.linalg.qr(rng.standard_normal((n, n)))
    return u @ np.diag(rng.uniform(-2.0, 0.5, n)) @ u.T, rng.standard_normal((n, q))


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_design")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    from controller.design.loop_design import design
    from controller.design.pmax import p_max
    from controller.design.riccati import solve_dare
    from sdnloop.discretize import discretize
    from sdnloop.distributions import parse_delay

    a, b = plant()
    h, d, p = 0.1, 10, 0.2
    flows = [parse_delay(f"exp:rate={math.log(5.0) / (d * h)!r}")]
    dare_t, pmax_t, total_t, design_t = [], [], [], []
    sol = res = des = None
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        des = design(a, b, h, d, flows)
        design_t.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        a_h, b_h = discretize(a, b, h)
        t1 = time.perf_counter()
        sol = solve_dare(a_h, b_h, None, None, p, d)
        t2 = time.perf_counter()
        res = p_max(a_h, b_h, d)
        t3 = time.perf_counter()
        dare_t.append(t2 - t1)
        pmax_t.append(t3 - t2)
        total_t.append(t3 - t0)
    figures = {
        "n": 50, "q": 5, "d": d, "p": p, "repeats": args.repeats,
        "dare_s_median": statistics.median(dare_t), "dare_s_max": max(dare_t),
        "pmax_s_median": statistics.median(pmax_t),
        "dare_plus_pmax_s_median": statistics.median(total_t),
        "design_s_median": statistics.median(design_t), "design_s_max": max(design_t),
        "design_p": des.p, "design_p_max": des.p_max, "design_stabilizable": des.dare is not None,
        "design_pmax_method": des.limit.method, "design_pmax_accuracy": des.limit.accuracy,
        "dare_residual": sol.residual, "ms_radius": sol.ms_radius, "dare_method": sol.method,
        "newton_steps": sol.newton_steps, "p_max": res.p_max, "p_max_accuracy": res.accuracy,
        "p_max_method": res.method, "p_max_bracket": [res.lower, res.upper],
        "p_max_lower_radius": res.certificate_radius, "p_max_upper_certified": res.upper_certified,
        "unstable_modes": res.unstable_modes,
        "target_s": TARGET_S, "meets_target": statistics.median(design_t) < TARGET_S,
    }
    print(json.dumps(figures, indent=2))
    return figures


if __name__ == "__main__":
    main()
