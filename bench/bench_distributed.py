"""The Dask backend: throughput of simulate and sweep serial and on local clusters, and its cost per task.

- ``simulate``: plant steps per second (runs x steps / wall) of the vectorised Monte Carlo of the
  paper's example, cut into batches of ``--batch-runs``, serial and on a local cluster of 1 and 2
  worker processes (``--workers 1,2``; one thread each); the cluster's start-up is timed apart;
- ``sweep``: grid points per second of a simulated sweep (``--points`` flow rates of the paper's
  example, ``--sweep-runs`` runs each, a task per point and per batch of runs as ``sweep`` cuts
  them), the same ways;
- ``overhead_per_task_ms``: (wall on the cluster - wall serial) / tasks for ``--tiny`` tasks of one
  run of one step each: what a task costs beyond its work (scheduling, pickling, the round trip).

``--scheduler tcp://HOST:PORT`` measures an existing cluster instead of local ones (its workers
need this package installed at the same version). Numbers are checked equal to serial's.

    python -m bench.bench_distributed [--runs 200000] [--steps 60] [--batch-runs 10000] [--workers 1,2]
                                      [--points 16] [--sweep-runs 4000] [--tiny 200] [--scheduler ADDR]
"""

from __future__ import annotations

import argparse
import json
import time
from argparse import Namespace
from typing import Any

import numpy as np

from controller.design.loop_design import design_loop
from sdnloop.offline.backend import DaskBackend, SerialBackend
from sdnloop.offline.montecarlo import batch_tasks, run_batch
from sdnloop.offline.simulate import loop_spec, simulate_vectorized
from sdnloop.offline.sweep import run_points
from sdnloop.offline.sweep_grid import grid, parse_param
from sdnloop.offline.sweep_point import BaseGain, PointTask
from sdnloop.result import jsonable
from sdnloop.scenario import load_scenario

from .cost_coverage import EXAMPLES


def _sweep_tasks(points: int, runs: int, batch_runs: int) -> list[PointTask]:
    base = load_scenario(EXAMPLES / "paper-stable.toml")
    setup = design_loop(base)
    args = Namespace(steps=60, runs=runs, seed=1, confidence=0.99, gain="design", live=False,
                     time_scale=0.01, out="unused", batch_runs=batch_runs)
    cells = grid([parse_param(f"rate=0.3:0.9:{points}")])
    return [PointTask(base, cell, BaseGain(setup.K, setup.p_model), args, i, False)
            for i, cell in enumerate(cells)]


def _measure(backend, args, spec, sweep, tiny) -> dict[str, Any]:
    t0 = time.perf_counter()
    res = simulate_vectorized(spec, args.runs, 1, 0.99, backend, args.batch_runs)
    sim_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    rows = [r for _, r in sorted(run_points(backend, sweep, sweep[0].args), key=lambda item: item[0])]
    sweep_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in backend.run(run_batch, tiny):
        pass
    tiny_s = time.perf_counter() - t0
    return {"simulate_s": sim_s, "plant_steps_per_s": args.runs * args.steps / sim_s,
            "sweep_s": sweep_s, "points_per_s": len(sweep) / sweep_s, "tiny_s": tiny_s,
            "_ms": res.ms, "_rows": rows}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=200_000)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--batch-runs", type=int, default=10_000)
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--points", type=int, default=16)
    ap.add_argument("--sweep-runs", type=int, default=4000)
    ap.add_argument("--tiny", type=int, default=200)
    ap.add_argument("--scheduler", default=None)
    args = ap.parse_args(argv)
    setup = design_loop(load_scenario(EXAMPLES / "paper-stable.toml"))
    spec = loop_spec(setup, setup.require_gain(), args.steps)
    sweep = _sweep_tasks(args.points, args.sweep_runs, args.batch_runs)
    tiny = batch_tasks(loop_spec(setup, setup.require_gain(), 1), args.tiny, 1, batch_runs=1)
    serial = _measure(SerialBackend(), args, spec, sweep, tiny)
    out: dict[str, Any] = {"runs": args.runs, "steps": args.steps, "batch_runs": args.batch_runs,
                           "sweep_points": args.points, "sweep_runs": args.sweep_runs,
                           "tiny_tasks": args.tiny,
                           "serial": {k: v for k, v in serial.items() if not k.startswith("_")}}
    targets = ([("scheduler", None, args.scheduler)] if args.scheduler else
               [(f"workers_{n}", int(n), None) for n in args.workers.split(",") if n])
    for name, workers, address in targets:
        t0 = time.perf_counter()
        backend = DaskBackend(workers, address)
        started = time.perf_counter() - t0
        with backend:
            _measure(backend, args, spec, sweep[:2], tiny[:10])  # warm the workers' imports
            got = _measure(backend, args, spec, sweep, tiny)
            described = backend.describe()
        same = bool(np.array_equal(got["_ms"], serial["_ms"])) and (
            json.dumps(jsonable(got["_rows"])) == json.dumps(jsonable(serial["_rows"])))
        out[name] = {**{k: v for k, v in got.items() if not k.startswith("_")}, "start_s": started,
                     "workers": described["workers"], "same_numbers_as_serial": same,
                     "overhead_per_task_ms": 1e3 * (got["tiny_s"] - serial["tiny_s"]) / args.tiny}
    for name, fig in out.items():
        if isinstance(fig, dict):
            extra = (f", start {fig['start_s']:.1f} s, overhead {fig['overhead_per_task_ms']:.1f} ms/task, "
                     f"same numbers: {fig['same_numbers_as_serial']}") if "start_s" in fig else ""
            print(f"{name:10s} simulate {fig['plant_steps_per_s']:.3g} plant steps/s, sweep "
                  f"{fig['points_per_s']:.2f} points/s{extra}", flush=True)
    return out


if __name__ == "__main__":
    main()
