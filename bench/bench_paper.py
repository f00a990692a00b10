"""``sdnloop paper`` end to end, as a user runs it: a fresh process each time (start-up, imports,
the worked example's DARE, Tables I and II with the exact h_star). Target: under 2 s.

    python -m bench.bench_paper [--repeats N]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

SDNLOOP = Path(sys.executable).with_name("sdnloop")
TARGET_S = 2.0


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_paper")
    parser.add_argument("--repeats", type=int, default=7, help="fresh processes to time")
    args = parser.parse_args(argv)
    cmd = [str(SDNLOOP), "paper", "--json"]
    times = []
    items = disagree = None
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, check=True, timeout=120)
        times.append(time.perf_counter() - t0)
        out = json.loads(proc.stdout)
        items, disagree = len(out["items"]), len(out["summary"]["disagree"])
    # the same with single-threaded BLAS: small-matrix linear algebra can be far slower with threads
    single = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    times_1 = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        subprocess.run(cmd, capture_output=True, text=True, check=True, timeout=120, env=single)
        times_1.append(time.perf_counter() - t0)
    figures = {
        "repeats": args.repeats, "items": items, "disagreements": disagree,
        "wall_s_min": min(times), "wall_s_median": statistics.median(times), "wall_s_max": max(times),
        "wall_s_median_single_thread_blas": statistics.median(times_1),
        "target_s": TARGET_S, "meets_target": statistics.median(times) < TARGET_S,
    }
    print(json.dumps(figures, indent=2))
    return figures


if __name__ == "__main__":
    main()
