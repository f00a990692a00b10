"""The live loop's own timing: what software alone costs the deadline rule (Section III-A).

With zero-delay shapers (``const:value=0``) every copy of ``u_k`` should reach the actuator long
before its deadline ``kh + dh``; the copies that still miss it do so through software alone
(Zenoh hops, Python, the scheduler). This benchmark runs the whole five-process loop
(``sdnloop demo``) at shrinking wall periods and reports, per period:

- the share of copies that missed their deadline (goal: at most 0.1 % at h = 2 ms wall with m = 4),
  and the smallest period that keeps it so;
- the apply-time error ``|t_applied - t_deadline|`` median and p99 (goal 50 us / 300 us);
- CPU share and resident memory of every service (from getrusage and /proc);

then one run with random delays for the shaper's release error against the drawn delay (goal p99
300 us), and, in the same run of the benchmark, the bare one-way Zenoh latency between two Python
processes (half the round trip of a ping-pong), the baseline the figures above compare with.

    python -m bench.bench_live [--periods-ms 5,2,1,0.5] [--steps 1500] [--m 4]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
GOAL_LATE = 0.001

SCENARIO = """\
A = [[0.25]]
B = [[1.0]]
h = 1.0
d = {d}
x0 = [2.0]
{flows}
[run]
steps = {steps}
time_scale = {scale}
seed = 5
"""

PING = textwrap.dedent("""\
    import json, os, sys, threading, time, zenoh
    role, port, n = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"'); c.insert_json5("scouting/multicast/enabled", "false")
    ep = json.dumps([f"tcp/127.0.0.1:{port}"])
    c.insert_json5("listen/endpoints" if role == "echo" else "connect/endpoints", ep)
    s = zenoh.open(c)
    kw = dict(congestion_control=zenoh.CongestionControl.BLOCK, express=True)
    if role == "echo":
        pub = s.declare_publisher("bench/pong", **kw)
        sub = s.declare_subscriber("bench/ping", lambda smp: pub.put(smp.payload))
        sys.stdout.write("ready\\n"); sys.stdout.flush(); sys.stdin.read()
        s.close(); os._exit(0)
    got = threading.Event(); t_rx = [0.0]
    def cb(smp):
        t_rx[0] = time.perf_counter(); got.set()
    sub = s.declare_subscriber("bench/pong", cb)
    pub = s.declare_publisher("bench/ping", **kw)
    end = time.monotonic() + 10
    while not pub.matching_status.matching and time.monotonic() < end: time.sleep(0.01)
    time.sleep(0.3)
    rtt = []
    payload = b"x" * 120  # about the size of a command copy
    end = time.monotonic() + 30  # bounded, whatever happens
    for _ in range(n):
        if time.monotonic() > end: break
        got.clear(); t = time.perf_counter(); pub.put(payload)
        if got.wait(0.5): rtt.append(t_rx[0] - t)
        time.sleep(0.002)
    print(json.dumps(rtt), flush=True)
    s.close(); os._exit(0)
""")

def flows_toml(spec: str, m: int) -> str:
    """``m`` ``[[flows]]`` tables of delay ``spec`` for a scenario file."""
    return "".join(f'[[flows]]\ndelay = "{spec}"\n' for _ in range(m))


def run_loop(tmp: Path, name: str, *, m: int, period_s: float, steps: int, delay: str, d: int) -> dict:
    """One demo run; figures from its log and the services' summaries."""
    from sdnloop.log.reader import read_run

    sc = tmp / f"{name}.toml"
    sc.write_text(SCENARIO.format(d=d, flows=flows_toml(delay, m), steps=steps, scale=period_s))
    out = tmp / f"{name}.mcap"
    env = {**os.environ, "RUST_LOG": "error"}
    r = subprocess.run([sys.executable, "-m", "sdnloop", "demo", "--json", "--no-plot", "--scenario",
                        str(sc), "--out", str(out)], capture_output=True, cwd=ROOT, env=env, timeout=300)
    if r.returncode != 0:
        return {"error": r.stderr.decode().strip()[-300:]}
    summary = json.loads(r.stdout)
    run = read_run(out)
    deadline = {a.k: a.t_deadline for a in run.records("/actuator/apply")}
    shaped = [s for tl in run.flows().values() for s in tl.records if s.k in deadline]
    copies = len(shaped)  # zero delay, no loss: every copy should make its deadline
    late_in = sum(1 for s in shaped if s.t_out is None or s.t_out > deadline[s.k])
    on_time = sum(1 for a in run.records("/actuator/arrival") if a.on_time)
    err = np.array([a.t_applied - a.t_deadline for a in run.records("/actuator/apply")]) * period_s
    hops = hop_latencies(run, period_s)
    services = {n: {k: s.get(k) for k in ("cpu_share", "rss_mib", "max_rss_mib")}
                for n, s in summary["services"].items()}
    ps = summary["services"].get("pathsim", {})
    return {
        "period_ms": period_s * 1e3, "m": m, "d": d, "steps": len(deadline),
        "copies": copies, "copies_late_by_software": copies - on_time,
        "late_before_the_shaper": late_in,  # the sample or the command itself came too late
        "late_fraction": (copies - on_time) / copies if copies else None,
        "apply_error_median_us": float(np.median(np.abs(err)) * 1e6) if err.size else None,
        "apply_error_p99_us": float(np.percentile(np.abs(err), 99) * 1e6) if err.size else None,
        "apply_error_max_us": float(np.max(np.abs(err)) * 1e6) if err.size else None,
        "release_error_median_us": ps.get("release_error_median_us"),  # copies held by the shaper
        "release_error_p99_us": ps.get("release_error_p99_us"),
        "release_error_count": ps.get("release_error_count"),
        "due_on_arrival_median_us": ps.get("due_on_arrival_error_median_us"),  # trip to pathsim
        "due_on_arrival_p99_us": ps.get("due_on_arrival_error_p99_us"),
        "hops_us": hops,
        "services": services,
    }


def hop_latencies(run, period_s: float) -> dict:
    """Median and p99 (us) of each hop of a copy, from the log's own time stamps.

    Each record's log time is the wall clock of its event in its own process (the plant logs a
    sample once it is published, the controller a command once its m copies are put, pathsim a
    copy of zero delay once it is forwarded), and ``t_send`` / ``t_arrive`` are stamped on receipt,
    so the difference of consecutive stamps is one hop: where the time of a late copy went.
    """
    t0 = run.meta.t0

    def wall(t):
        return t0 + np.asarray(t, dtype=float) * period_s

    def stats(x) -> dict:
        x = np.asarray(x, dtype=float)
        if x.size == 0:
            return {"median": None, "p99": None}
        return {"median": round(float(np.median(x)) * 1e6, 1),
                "p99": round(float(np.percentile(x, 99)) * 1e6, 1)}

    st, cmd, arr = run.topic("/plant/state"), run.topic("/controller/command"), run.topic("/actuator/arrival")
    if not len(st) or not len(cmd):
        return {}
    plant_put = dict(zip(st.column("k").tolist(), (st.log_time_ns / 1e9).tolist(), strict=True))
    t_send = dict(zip(cmd.column("k").tolist(), wall(cmd.column("t_send")).tolist(), strict=True))
    hops = {"sample_to_published": stats(st.log_time_ns / 1e9 - wall(st.column("t"))),
            "published_to_controller": stats([t_send[k] - plant_put[k] for k in t_send if k in plant_put]),
            "controller_send_to_all_put": stats(cmd.log_time_ns / 1e9 - wall(cmd.column("t_send")))}
    released: dict[tuple[int, int], float] = {}
    for flow, tl in sorted(run.flows().items()):
        ks, lt = tl.column("k").tolist(), (tl.log_time_ns / 1e9).tolist()
        hops[f"send_to_pathsim_out_flow{flow}"] = stats([t - t_send[k] for k, t in zip(ks, lt, strict=True)
                                                         if k in t_send])
        released.update({(k, flow): t for k, t in zip(ks, lt, strict=True)})
    if len(arr):
        t_arr = wall(arr.column("t_arrive")).tolist()
        keys = list(zip(arr.column("k").tolist(), arr.column("flow").tolist(), strict=True))
        hops["pathsim_out_to_actuator"] = stats([t - released[kf] for kf, t in zip(keys, t_arr, strict=True)
                                                 if kf in released])
        hops["send_to_actuator"] = stats([t - t_send[k] for (k, _), t in zip(keys, t_arr, strict=True)
                                          if k in t_send])
    return hops


def finite_or_none(obj):
    """``obj`` with every NaN or infinity replaced by None, so the figures are valid JSON."""
    if isinstance(obj, dict):
        return {k: finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite_or_none(v) for v in obj]
    if isinstance(obj, float | np.floating):
        return float(obj) if np.isfinite(obj) else None
    return obj


def zenoh_one_way(n: int = 500) -> dict:
    """Half the round trip of a put -> echo -> put between two Python processes on loopback."""
    from sdnloop.session import free_port

    port = free_port()
    echo = subprocess.Popen([sys.executable, "-c", PING, "echo", str(port), "0"], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        echo.stdout.readline()
        r = subprocess.run([sys.executable, "-c", PING, "ping", str(port), str(n)], capture_output=True,
                           text=True, timeout=90)
    finally:
        echo.stdin.close()
        try:
            echo.wait(timeout=10)
        except subprocess.TimeoutExpired:
            echo.kill()
            echo.wait()
    lines = r.stdout.strip().splitlines()
    if not lines:
        return {"error": r.stderr.strip()[-300:] or "no output"}
    rtt = np.array(json.loads(lines[-1]))
    if rtt.size == 0:
        return {"error": "no pong came back", "lost": n}
    one_way = rtt / 2 * 1e6
    return {"samples": int(one_way.size), "median_us": float(np.median(one_way)),
            "p99_us": float(np.percentile(one_way, 99)), "lost": n - int(one_way.size)}


def bare_sleep_until(n: int = 1000, period_s: float = 0.002) -> dict:
    """Wake-up error of :meth:`sdnloop.clock.WallClock.sleep_until` alone, ``n`` periods in a row:
    the precision the apply-time error is compared with (never early is a unit test; this is the
    figure)."""
    from sdnloop.clock import WallClock

    clock = WallClock(time.time(), time_scale=1.0)
    start = clock.now() + 0.01
    err = []
    for i in range(n):
        target = start + i * period_s
        clock.sleep_until(target)
        err.append(clock.now() - target)
    e = np.array(err) * 1e6
    return {"samples": n, "period_ms": period_s * 1e3, "early": int((e < 0).sum()),
            "median_us": float(np.median(e)), "p99_us": float(np.percentile(e, 99)), "max_us": float(e.max())}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="bench_live", description=__doc__.splitlines()[0])
    ap.add_argument("--periods-ms", default="5,2,1,0.5", help="wall periods h to try, largest first")
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--m", type=int, default=4)
    args = ap.parse_args(argv)
    periods = sorted((float(p) / 1e3 for p in args.periods_ms.split(",")), reverse=True)
    t_start = time.monotonic()
    figures: dict = {"goal_late_fraction": GOAL_LATE}
    with tempfile.TemporaryDirectory(prefix="bench-live-") as tmpdir:
        tmp = Path(tmpdir)
        figures["zenoh_one_way_us"] = zenoh_one_way()
        figures["bare_sleep_until_error"] = bare_sleep_until()
        sweep = []
        for h in periods:
            sweep.append(run_loop(tmp, f"zero-{h * 1e3:g}ms", m=args.m, period_s=h, steps=args.steps,
                                  delay="const:value=0", d=1))
        figures["zero_delay_sweep"] = sweep
        ok = [s["period_ms"] for s in sweep if s.get("late_fraction") is not None
              and s["late_fraction"] <= GOAL_LATE]
        figures["smallest_period_ms_meeting_goal"] = min(ok) if ok else None
        at2 = next((s for s in sweep if abs(s.get("period_ms", 0) - 2.0) < 1e-9), None)
        if at2:
            figures["at_2ms"] = {k: at2.get(k) for k in ("late_fraction", "apply_error_median_us",
                                                         "apply_error_p99_us", "services")}
        # random delays up to 2 periods: the shaper's release error against each drawn delay
        figures["shaper_release"] = run_loop(tmp, "uniform-10ms", m=args.m, period_s=0.01, steps=500,
                                             delay="uniform:low=0,high=2", d=2)
    figures["bench_wall_s"] = round(time.monotonic() - t_start, 1)
    figures["load_average"] = list(os.getloadavg())  # 1, 5, 15 min: the bench needs a quiet machine
    figures = finite_or_none(figures)
    print(json.dumps(figures, indent=2, allow_nan=False))
    return figures


if __name__ == "__main__":
    main()
