"""The real-time live loop against its targets, each read against what the machine itself does.

Section III-A's deadline rule is only as good as the software that carries the copies: a copy whose
drawn delay ``d_k^i`` (counted from ``kh``) is at most ``dh`` must reach the actuator by
``kh + dh``; one that does not is *late through software* (``sdnloop check`` attributes each to the
hop that made it late). This benchmark measures, in one sitting:

- ``floor``: a bare ``SCHED_FIFO`` thread's wake-up lateness from ``time.sleep`` at each period
  used below, on a quiet machine and with the busy loops running: what the host itself does;
- ``relay``: the CPU a bare Python Zenoh relay spends per message, bursts of ``m = 4`` every
  5 ms in peer mode on loopback (publisher -> relay -> sink, three processes), from its first
  message to its last (:func:`bench.bench_cpu.relay`); the baseline of
- ``cpu_per_copy``: the CPU of the whole loop (its five services, each over its run window, from
  its ``started`` to its end) per copy, split into work and the pre-deadline spin, ``m = 4``
  zero-delay flows at ``h = 5 ms``; the target is at most 5x the relay's. Beside it, the floor of
  this architecture (:mod:`bench.chain_floor`, each role over its run window): the same five
  processes and the same traffic with the rules taken out, with and without the log records, and
  with the loop's authentication work alone (``floor_signed``: every channel authenticated as the
  product's, nothing else of the rules), so the loop's figure splits into what the process layout
  costs, what authentication adds and what the rules add. Each is measured ``--pairs`` times,
  interleaved, and the medians are reported; :mod:`bench.bench_cpu` runs the loop and the relay
  alone in paired rounds, the figure whose rounds agree, hop by hop;
- ``fast``: ``m = 8`` zero-delay flows, ``d = 1``, ``h = 3 ms`` wall, 6000 samples on the quiet
  machine (targets: at most 0.5 % of copies late through software, apply error p99 <= 500 us);
  beside it ``fast_floor``, the same traffic through the bare chain, whose late copies are what
  the architecture itself misses at that period, ``fast_floor_signed``, the bare chain doing the
  loop's signature work, and the loop with authentication off; each with every copy's latency
  from ``kh`` to the actuator, ``--fast-rounds`` interleaved rounds, medians reported;
- ``where_the_time_goes``: each process's CPU per copy split by thread (the service's clock thread,
  its Zenoh callback threads, Zenoh's receive and transmit threads, the log worker), for the loop
  and for the floor, and their wake-ups per sample (:mod:`sdnloop.service.usage`);
- ``demo_under_load``: the paper's example at 10 ms per step, 600 samples, with three busy loops
  competing for the two cores (targets: at most 0.5 % of the copies due by their draw late through
  software, at most 3 software dropouts, apply error p99 <= 300 us and median <= 50 us, shaper
  release error p99 <= 500 us), ``--repeat`` times.

    python -m bench.bench_realtime [--repeat 3] [--pairs 3] [--fast-rounds 3]
        [--only floor,relay,cpu_per_copy,fast,demo_under_load] [--out FILE.json]

Every figure comes from the run's MCAP log through ``sdnloop check --json`` (the same attribution the
product reports), except CPU, which is the operating system's account of the finished processes.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np

from bench import bench_cpu
from bench.bench_live import SCENARIO, flows_toml
from bench.chain_floor import spread_us

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "RUST_LOG": "error"}
BUSY_LOOPS = 3
#: cpu_per_copy's runs (m = 4, h = 5 ms), each counted over its run window
CPU_STEPS = 3000
#: the fast case, for the loop and for the bare chain alike
FAST_M, FAST_PERIOD_S, FAST_STEPS = 8, 0.003, 6000

FLOOR = textwrap.dedent("""\
    import ctypes, json, os, sys, time
    period, n = float(sys.argv[1]), int(sys.argv[2])
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20)); rt = True
    except PermissionError:
        rt = False
    ctypes.CDLL(None).prctl(29, 1, 0, 0, 0)  # 1 ns timer slack, as the services have
    late, start = [], time.perf_counter() + 0.05
    for i in range(n):
        target = start + i * period
        time.sleep(max(0.0, target - time.perf_counter()))
        late.append(time.perf_counter() - target)
    print(json.dumps({"rt": rt, "late": late}))
""")

@contextlib.contextmanager
def busy_loops(n: int, bound_s: float):
    """``n`` shell busy loops competing for the CPU, each ended by ``timeout`` at the latest."""
    # each in its own process group, so the loop itself dies with the timeout that bounds it
    procs = [subprocess.Popen(["timeout", str(int(bound_s)), "sh", "-c", "while :; do :; done"],
                              start_new_session=True) for _ in range(n)]
    try:
        time.sleep(0.3)
        yield
    finally:
        for p in procs:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def floor(period_s: float, n: int) -> dict:
    r = subprocess.run([sys.executable, "-c", FLOOR, repr(period_s), str(n)], capture_output=True, text=True,
                       timeout=60 + n * period_s)
    out = json.loads(r.stdout)
    return {"period_ms": period_s * 1e3, "fifo": out["rt"], "wakeup_late_us": spread_us(out["late"])}


def chain_cpu(tmp: Path, steps: int, m: int = 4, period_s: float = 0.005, log: bool = True,
              auth: bool = False) -> dict:
    """One run of :mod:`bench.chain_floor` (the loop's five processes and traffic, no rules; with or
    without the log records; with ``auth`` the loop's signature work and nothing else of its
    rules): the CPU seconds of all five, the copies the actuator received, those that came after
    their deadline and their latency from ``kh``."""
    from sdnloop.session import free_port

    t0 = time.time() + 3.0  # time for the five to start and connect
    ports: list[int] = []
    procs: dict[str, subprocess.Popen] = {}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    try:
        for role in ("record", "controller", "pathsim", "actuator", "plant"):
            port = free_port()
            cmd = [sys.executable, "-m", "bench.chain_floor", role, str(port), repr(t0), str(steps), str(m),
                   repr(period_s), str(tmp / "chain.mcap"), "1" if log else "0", "1" if auth else "0",
                   *(str(p) for p in ports)]
            procs[role] = subprocess.Popen(cmd, stdout=subprocess.PIPE, cwd=ROOT, env=ENV, text=True)
            ports.append(port)
        timeout = 60 + 3 * steps * period_s
        outs = {role: json.loads(p.communicate(timeout=timeout)[0]) for role, p in procs.items()}
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return {"cpu_s": round((after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime), 3),
            "service_cpu_s": {r: round(o["cpu_s"], 3) for r, o in outs.items()},
            "copies": outs["actuator"]["in"], "records": outs["record"]["in"],
            "late_copies": outs["actuator"]["late"], "latency_us": outs["actuator"].get("latency_us"),
            "run_cpu_by_thread_s": {r: o.get("run_cpu_by_thread_s") for r, o in outs.items()},
            "run_wakeups_by_thread": {r: o.get("run_wakeups_by_thread") for r, o in outs.items()}}


def run_demo(tmp: Path, name: str, *, m: int, scale: float, steps: int, delay: str, d: int,
             scenario: Path | None = None, auth: bool = True) -> dict:
    """One ``sdnloop demo``; its summary, ``sdnloop check``'s timing and dropout figures, and the CPU
    seconds of the demo and all its children (the whole loop). ``auth=False``: the same loop with
    signing turned off (``[security] auth = false``), to weigh what the signatures cost."""
    if scenario is None:
        scenario = tmp / f"{name}.toml"
        scenario.write_text(SCENARIO.format(d=d, flows=flows_toml(delay, m), steps=steps, scale=scale)
                            + ("" if auth else "\n[security]\nauth = false\n"))
    out = tmp / f"{name}.mcap"
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    r = subprocess.run([sys.executable, "-m", "sdnloop", "demo", "--json", "--no-plot", "--scenario",
                        str(scenario), "--steps", str(steps), "--time-scale", repr(scale), "--out", str(out)],
                       capture_output=True, cwd=ROOT, env=ENV, timeout=120 + 3 * steps * scale * (d + 1))
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    if r.returncode != 0:
        return {"error": r.stderr.decode().strip()[-300:]}
    summary = json.loads(r.stdout)
    chk = subprocess.run([sys.executable, "-m", "sdnloop", "check", "--json", str(out)],
                         capture_output=True, cwd=ROOT, env=ENV, timeout=300)
    checks = {c["name"]: c for c in json.loads(chk.stdout)["checks"]}
    timing, drop = checks["timing"], checks["dropout_rate"]
    copies = summary["steps"] * m
    return {
        "wall_period_ms": scale * 1e3, "m": m, "d": d, "steps": summary["steps"], "copies": copies,
        "cpu_s": round(cpu, 3),
        "service_cpu_s": {n: v.get("cpu_s") for n, v in summary["services"].items()},
        "run_cpu_by_thread_s": {n: v.get("run_cpu_by_thread_s") for n, v in summary["services"].items()},
        "run_wakeups_by_thread": {n: v.get("run_wakeups_by_thread") for n, v in summary["services"].items()},
        "due_by_draw": timing["due_by_draw"], "software_late": timing["software_late"],
        "software_late_fraction": timing["software_late_fraction"],
        "software_late_by_stage": timing["software_late_by_stage"],
        "software_early": timing["software_early"],
        "dropouts": drop["dropouts"], "network_dropouts": drop["network_dropouts"],
        "software_dropouts": drop["dropouts_late_through_software"],
        "network_dropout_rate_consistent_with_p": drop["ok"], "p": drop["p"],
        "apply_error_median_us": timing.get("apply_error_wall_us_median"),
        "apply_error_p99_us": timing.get("apply_error_wall_us_p99"),
        "release_error_median_us": timing.get("release_error_wall_us_median"),
        "release_error_p99_us": timing.get("release_error_wall_us_p99"),
        "send_lag_median_us": timing.get("send_lag_wall_us_median"),
        "send_lag_p99_us": timing.get("send_lag_wall_us_p99"),
        "realtime": {n: s.get("realtime", {}).get("policy") for n, s in summary["services"].items()},
        "timing_check": timing["ok"],
    }


def _zero_delay(tmp: Path, name: str, *, m: int, scale: float, steps: int, auth: bool = True) -> dict:
    """:func:`run_demo` of ``m`` zero-delay flows at ``d = 1``: the shape of the CPU and fast cases,
    with each copy's latency from ``kh`` to its arrival at the actuator (the whole path, which for
    a zero delay is software alone), read from the run's log."""
    run = run_demo(tmp, name, m=m, scale=scale, steps=steps, delay="const:value=0", d=1, auth=auth)
    if "error" not in run:
        from sdnloop.log.reader import read_run

        arrivals = read_run(tmp / f"{name}.mcap").topic("/actuator/arrival")
        wall_s = (arrivals.column("t_arrive") - arrivals.column("k")) * scale  # h = 1 model second
        run["latency_us"] = spread_us(wall_s)
    return run


def window_us_per_copy(run: dict) -> dict[str, float]:
    """A bare chain's CPU per copy over each role's run window (from ``t0`` to its end), by role
    and in total (``all``): start-up and shutdown are in neither (:mod:`bench.bench_cpu`)."""
    copies = max(1, run["copies"])
    out = {n: round(sum(threads.values()) / copies * 1e6, 1)
           for n, threads in run["run_cpu_by_thread_s"].items() if threads}
    return {**out, "all": round(sum(out.values()), 1)}


def by_thread_per_copy(run: dict) -> dict[str, dict[str, float]]:
    """Each process's CPU per copy by thread class over the run alone (the services and the floor
    report it from ``started`` to their end, so start-up is not in it): where the time goes."""
    copies = max(1, run["copies"])
    return {n: {c: round(v / copies * 1e6, 1) for c, v in sorted(threads.items())}
            for n, threads in run["run_cpu_by_thread_s"].items() if threads}


def wakeups_per_step(run: dict, steps: int) -> dict[str, dict[str, float]]:
    """Each process's voluntary wake-ups per sample by thread class, over the run."""
    return {n: {c: round(v / steps, 2) for c, v in sorted(threads.items())}
            for n, threads in run["run_wakeups_by_thread"].items() if threads}


def _median_table(tables: list[dict[str, dict[str, float]]]) -> dict[str, dict[str, float]]:
    """Entry-wise median of per-process, per-class tables (entries missing from a round are skipped)."""
    out: dict[str, dict[str, float]] = {}
    for proc in sorted({p for t in tables for p in t}):
        classes = sorted({c for t in tables for c in t.get(proc, {})})
        out[proc] = {c: round(float(np.median([t[proc][c] for t in tables if c in t.get(proc, {})])), 1)
                     for c in classes}
    return out


def cpu_per_copy(tmp: Path, pairs: int, loop: bool = True, steps: int = CPU_STEPS) -> dict:
    """``pairs`` rounds, each: the bare relay, the architecture's floors (:mod:`bench.chain_floor`)
    and the whole loop with and without authentication, one run of each, each counted over its run
    window and the loop's CPU split into work and the pre-deadline spin (the method of
    :mod:`bench.bench_cpu`, whose paired rounds are the stability figure); per round the ratios,
    then their medians. Interleaving keeps a slow spell of the host from landing on one only."""
    rounds = []
    with bench_cpu.niceness(-5), bench_cpu.keep_warm(True):
        for _ in range(pairs):
            r: dict = {"relay_us_per_message": bench_cpu.relay(steps)["us_per_message"]}
            if loop:
                run = chain_cpu(tmp, steps)
                by_role = window_us_per_copy(run)
                r["floor_us_per_copy"] = by_role.pop("all")
                r["floor_by_process_us_per_copy"] = by_role
                r["floor_by_thread_us_per_copy"] = by_thread_per_copy(run)
                r["floor_wakeups_per_step"] = wakeups_per_step(run, steps)
                bare = chain_cpu(tmp, steps, log=False)
                r["floor_without_log_us_per_copy"] = window_us_per_copy(bare)["all"]
                run = chain_cpu(tmp, steps, auth=True)
                r["floor_signed_us_per_copy"] = window_us_per_copy(run)["all"]
                r["floor_signed_by_thread_us_per_copy"] = by_thread_per_copy(run)
                for name, auth in (("loop", True), ("loop_without_auth", False)):
                    lp = bench_cpu.loop(tmp, steps, auth=auth)
                    r[f"{name}_us_per_copy"] = lp["total_us"]
                    r[f"{name}_work_us_per_copy"] = lp["work_us"]
                    r[f"{name}_spin_us_per_copy"] = lp["spin_us"]
                    hops = lp["hops"]
                    r[f"{name}_by_service_us_per_copy"] = {h: v["total_us"] for h, v in hops.items()}
                    r[f"{name}_spin_by_service_us_per_copy"] = {h: v["spin_us"] for h, v in hops.items()}
                    if auth:
                        r["loop_by_thread_us_per_copy"] = {h: v["by_thread_us"] for h, v in hops.items()}
                        r["loop_wakeups_per_step"] = {h: v["wakeups_by_thread_per_step"]
                                                      for h, v in hops.items()}
                rel = r["relay_us_per_message"]
                for key in ("loop", "loop_work", "floor", "floor_without_log", "floor_signed",
                            "loop_without_auth", "loop_without_auth_work"):
                    r[f"ratio_{key}_to_relay"] = round(r[f"{key}_us_per_copy"] / rel, 2)
                r["ratio_loop_to_floor"] = round(r["loop_us_per_copy"] / r["floor_us_per_copy"], 2)
                signed = r["floor_signed_us_per_copy"]
                r["ratio_loop_to_floor_signed"] = round(r["loop_us_per_copy"] / signed, 2)
            rounds.append(r)
    scalars = [k for k, v in rounds[0].items() if not isinstance(v, dict)]
    medians = {k: float(np.median([r[k] for r in rounds])) for k in scalars}
    tables = {k: _median_table([r[k] for r in rounds]) for k in rounds[0]
              if k.endswith(("_by_thread_us_per_copy", "_wakeups_per_step"))}
    return {"rounds": rounds, "median": medians, "where_the_time_goes": tables,
            "target_ratio_loop_to_relay": 5.0,
            "shape": f"m = 4 zero-delay flows, h = 5 ms; {steps} samples ({steps * 4} copies) a run, "
                     "each counted over its run window; the cores kept warm, niceness -5"}


def _chain_late(run: dict) -> dict:
    """A bare chain's run as the fast case reports it: its late copies and their latency from kh."""
    return {"copies": run["copies"], "late_copies": run["late_copies"],
            "late_fraction": round(run["late_copies"] / max(1, run["copies"]), 5),
            "latency_us": run["latency_us"], "by_thread_us_per_copy": by_thread_per_copy(run)}


def fast_periods(tmp: Path, rounds: int) -> dict:
    """The fast case, ``rounds`` times, each round in one go: the loop; the bare chain
    (``fast_floor``: what the five processes themselves miss at 3 ms); the bare chain doing the
    loop's authentication work and nothing else of its rules (``fast_floor_signed``: what any loop
    laid out as these five processes, its channels authenticated as the product's, misses); the
    loop with authentication off. One run of each moves by a factor of two on this VM, hence
    rounds, interleaved, and medians."""
    def loop(name: str, auth: bool) -> dict:
        return _zero_delay(tmp, name, m=FAST_M, scale=FAST_PERIOD_S, steps=FAST_STEPS, auth=auth)

    def chain(auth: bool) -> dict:
        return _chain_late(chain_cpu(tmp, FAST_STEPS, m=FAST_M, period_s=FAST_PERIOD_S, auth=auth))

    runs: dict[str, list[dict]] = {n: [] for n in ("fast", "fast_floor", "fast_floor_signed",
                                                   "fast_without_auth")}
    for i in range(rounds):
        runs["fast"].append(loop(f"fast-{i}", True))
        runs["fast_floor"].append(chain(False))
        runs["fast_floor_signed"].append(chain(True))
        runs["fast_without_auth"].append(loop(f"fast-na-{i}", False))
    out: dict = {}
    for name, rs in runs.items():
        ok = [r for r in rs if "error" not in r]
        late = "late_fraction" if name.startswith("fast_floor") else "software_late_fraction"
        out[name] = {"runs": rs, "median_late_fraction": _median([r[late] for r in ok]),
                     "median_latency_us": {q: _median([r["latency_us"][q] for r in ok])
                                           for q in ok[0]["latency_us"]} if ok else None}
    out["fast"]["targets"] = {"software_late_fraction": 0.005, "apply_error_p99_us": 500}
    out["fast"]["median_apply_error_p99_us"] = _median([r["apply_error_p99_us"] for r in runs["fast"]
                                                        if "error" not in r])
    return out


def _median(values: list[float]) -> float | None:
    return float(np.median(values)) if values else None


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="bench_realtime", description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="runs of the demo under load (default 3)")
    ap.add_argument("--pairs", type=int, default=3,
                    help="interleaved rounds of each CPU measurement (default 3)")
    ap.add_argument("--fast-rounds", type=int, default=3,
                    help="interleaved rounds of the fast case and its floors (default 3)")
    ap.add_argument("--only", default="floor,relay,cpu_per_copy,fast,demo_under_load")
    ap.add_argument("--out", type=Path, help="also write the figures, with the machine, to this JSON file")
    args = ap.parse_args(argv)
    only = set(args.only.split(","))
    figures: dict = {"load_average_at_start": list(os.getloadavg()), "busy_loops": BUSY_LOOPS}
    t_start = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="bench-rt-") as tmpdir:
        tmp = Path(tmpdir)
        if "floor" in only:
            figures["floor"] = {"quiet": [floor(0.01, 1000), floor(0.003, 2000)]}
            with busy_loops(BUSY_LOOPS, 60):
                figures["floor"]["busy"] = [floor(0.01, 1000), floor(0.003, 2000)]
        if "relay" in only or "cpu_per_copy" in only:
            figures["cpu_per_copy"] = cpu_per_copy(tmp, args.pairs, loop="cpu_per_copy" in only)
        if "fast" in only:
            figures.update(fast_periods(tmp, args.fast_rounds))
        if "demo_under_load" in only:
            runs = []
            for i in range(args.repeat):
                with busy_loops(BUSY_LOOPS, 120):
                    runs.append(run_demo(tmp, f"load-{i}", m=2, scale=0.01, steps=600, delay="", d=2,
                                         scenario=ROOT / "examples" / "paper-stable.toml"))
            figures["demo_under_load"] = {"runs": runs, "targets": {
                "software_late_fraction": 0.005, "software_dropouts": 3, "apply_error_p99_us": 300,
                "apply_error_median_us": 50, "release_error_p99_us": 500}}
    figures["bench_wall_s"] = round(time.monotonic() - t_start, 1)
    print(json.dumps(figures, indent=2))
    if args.out:
        from bench.run_all import write_one

        write_one(args.out, "realtime", figures, sys.argv[1:] if argv is None else argv)
    return figures


if __name__ == "__main__":
    main()
