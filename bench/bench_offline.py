"""Offline tools: ``check`` throughput, vectorised simulator speed, Table I grid sweep wall time.

- ``check_records_per_s``: records of a large simulated run log read and checked per second
  (read + every check), and the check alone on the read log;
- ``simulate_plant_steps_per_s``: plant steps per second of the vectorised Monte Carlo (paper's
  example, runs x steps);
- ``table1_sweep_s``: wall time of a simulated sweep over Table I's grid: A = 0.6..1.2 at rbar = 1,
  and rbar = 0.1..0.7 at A = 0.4, each against 20 sampling periods, best d per point.

    python -m bench.bench_offline [--steps 20000] [--runs 20000]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

PAPER = {"A": 0.25, "B": 1.0, "h": 1.0, "d": 2, "x0": [2.0],
         "flows": [{"delay": "exp:rate=0.5"}, {"delay": "exp:rate=0.5"}], "run": {"process_noise": 0.1}}
PAPER_TOML = """A = 0.25
B = 1.0
h = 1.0
d = 2
x0 = [2.0]
[[flows]]
delay = "exp:rate=0.5"
[[flows]]
delay = "exp:rate=0.5"
"""


def bench_check(steps: int, workdir: Path) -> dict:
    from sdnloop.log.reader import read_run
    from sdnloop.offline.check import check_run
    from sdnloop.offline.simulate import simulate_log

    log = workdir / "big.mcap"
    t = time.perf_counter()
    # seed 2: seed 1's second flow stream happens to fail KS at 20000 draws (p = 9e-5, raw numpy alike)
    simulate_log(log, PAPER, steps, 2)
    write_s = time.perf_counter() - t
    t = time.perf_counter()
    run = read_run(log)
    read_s = time.perf_counter() - t
    records = sum(len(tl) for tl in run.topics.values())
    t = time.perf_counter()
    checks = check_run(run)
    check_s = time.perf_counter() - t
    return {"check_log_records": records, "check_log_write_s": write_s, "check_read_s": read_s,
            "check_only_s": check_s, "check_records_per_s": records / (read_s + check_s),
            "check_only_records_per_s": records / check_s, "check_all_pass": all(c.ok for c in checks)}


def bench_simulate(runs: int, steps: int) -> dict:
    from controller.discretize import discretize
    from controller.riccati import solve_dare
    from pathsim.distributions import parse_delay
    from sdnloop.offline.montecarlo import simulate_batch

    A_h, B_h = discretize(0.25, 1.0, 1.0)
    p = float(np.exp(-2.0))
    K = solve_dare(A_h, B_h, np.eye(1), np.eye(1), p, 2).K
    dists = [parse_delay("exp:rate=0.5")] * 2
    simulate_batch(A_h, B_h, K, p, 2, 1.0, dists, [2.0], 20, 1000, np.random.default_rng(0))  # warm up
    t = time.perf_counter()
    simulate_batch(A_h, B_h, K, p, 2, 1.0, dists, [2.0], steps, runs, np.random.default_rng(1))
    dt = time.perf_counter() - t
    return {"simulate_runs": runs, "simulate_steps": steps, "simulate_s": dt,
            "simulate_plant_steps_per_s": runs * steps / dt}


def bench_sweep(workdir: Path) -> dict:
    from sdnloop.offline.sweep import run_sweep

    scen = workdir / "paper.toml"
    scen.write_text(PAPER_TOML, encoding="utf-8")
    grids = {"A_sweep": ["A=0.6:1.2:7", "rbar=1", "h=0.01:0.5:20", "d=auto"],
             "rbar_sweep": ["A=0.4", "rbar=0.1:0.7:7", "h=0.02:0.8:20", "d=auto"]}
    out: dict = {}
    total = 0.0
    points = agree = judged = 0
    for name, params in grids.items():
        args = argparse.Namespace(scenario=str(scen), param=params, steps=100, runs=2000, seed=1,
                                  gain="design", live=False, time_scale=0.01, out=str(workdir / name),
                                  quiet=True, json=True)
        t = time.perf_counter()
        res = run_sweep(args)
        dt = time.perf_counter() - t
        total += dt
        points += res.payload["points"]
        agree += res.payload["agree"]
        judged += res.payload["judged"]
        out[f"table1_{name}_s"] = dt
    out.update(table1_sweep_s=total, table1_points=points, table1_agree=agree, table1_judged=judged)
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="bench_offline")
    parser.add_argument("--steps", type=int, default=20000, help="steps of the large log for check")
    parser.add_argument("--runs", type=int, default=20000, help="runs of the simulator benchmark")
    args = parser.parse_args(argv or [])
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        figures = {**bench_check(args.steps, work), **bench_simulate(args.runs, 200), **bench_sweep(work)}
    print(figures)
    return figures


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
