"""CPU per command copy of the whole live loop, hop by hop, against a bare Python relay: paired rounds.

The loop's CPU per copy is a target set against a bare relay's CPU per message measured in the same
sitting (``bench_realtime``). This benchmark is built so that its rounds agree with each other:

- **paired rounds**: each round runs the relay and the loop back to back, the loop ``--runs`` times
  between ``--runs + 1`` runs of the relay (relay, loop, relay, loop, relay), each side's runs
  together ``--steps`` long, and its figure is the ratio of the two sides' pooled runs;
  ``--rounds`` rounds, the median and each round's distance from it. On this kind of VM every hop
  of a run costs 10-30 % more or less than in the run before, all together, as the host's other
  tenants and the machine's other work come and go, and the relay moves with them (and more:
  43 to 67 us per message from one run to the next in one sitting): only a relay measured next to
  the loop is its baseline, and several shorter runs a side, interleaved, pair them more closely
  than one long run each;
- **the run window only**: each service counts its CPU from its ``started`` to the end of its run
  (:mod:`sdnloop.service.usage`), and the relay from its first message to its last, so start-up,
  imports, the recorder's closing of the file and the launcher's summary of the log after the run
  (together more than the run's own CPU at a few thousand steps, and varying) are in neither, and
  no long-minus-short differences are needed;
- **the spin apart**: the actuator's and the shaper's pre-deadline busy-wait is CPU too, but how
  long each wait spins depends on the race between a sleep's wake-up and its deadline; each
  service reports the CPU of its spin phases (:class:`sdnloop.clock.SpinMeter`) and the figures
  are *work* (total - spin) and *spin*, per copy, per hop and in total, so a cheaper loop cannot
  hide behind a luckier race, nor the reverse;
- **no idle cores** (``--keep-warm``, on by default): one ``SCHED_IDLE`` busy loop per core while
  the sides run, which runs only when nothing else wants the core; so whether the machine is
  otherwise idle or busy, every wake-up of the loop and of the relay preempts a running task on
  a running virtual CPU rather than waking a halted one. (Without it a quiet spell made the relay
  cheaper than a busy one, 53-55 against 62-76 us per message in one sitting, and the loop not.)
- **the same priorities on both sides**: the relay's three processes run under ``SCHED_FIFO`` as
  the loop's four services do, and both sides start at a niceness (``--nice``, default -5) that
  the non-real-time processes (the recorder, the launcher) inherit;
- **a warm-up pair** (``--warmup-steps``, not counted) before the first round;
- **the load**, per run: the machine's busy cores, the run's own (its processes' CPU, start-up
  included), the keep-warm loops', the rest (``others_cores``: whatever else ran meanwhile) and
  the VM's steal time, from ``/proc/stat``; and the load average at the start and end.

Per round: the relay's CPU per message; the loop's per copy in total, as work and as spin; each
hop's (plant, controller, pathsim, actuator, recorder) the same and by thread; the ratios
total / relay and work / relay. Medians over the rounds, and the largest distance of a round's
ratio from their median as a share of it (``spread``; the target is at most 25 %), and each hop
against its budget (:data:`WORK_BUDGET_RELAYS`, :func:`spin_budget_us`).

    python -m bench.bench_cpu [--rounds 5] [--steps 3000] [--runs 2] [--quick] [--out FILE.json]

``--quick`` (3 rounds of one 600-step loop run between two relay runs, about 50 s) is for
development; its figures are not the benchmark's. The relay and the loop carry the same traffic
shape: bursts of ``m = 4`` copies every 5 ms (the loop: ``m = 4`` zero-delay flows, ``d = 1``,
``h = 5 ms`` wall, authenticated as it ships; ``--delay`` holds the copies in the shaper instead).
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
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bench.bench_live import SCENARIO, flows_toml
from sdnloop.clock import SPIN_S

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "RUST_LOG": "error"}
HOPS = ("plant", "controller", "pathsim", "actuator", "record")
M, PERIOD_S = 4, 0.005
TARGET_SPREAD = 0.25
ZERO_DELAY = "const:value=0"
#: Each hop's budget of work per copy, in relays (the bare relay's CPU per message in the same
#: sitting): with the spin's budget, together the target of at most 5x the relay, shared out
#: roughly as the bare chain's floor spends it (:mod:`bench.chain_floor`). A change is judged hop
#: by hop against it.
WORK_BUDGET_RELAYS = {"plant": 1.0, "controller": 0.9, "pathsim": 1.2, "actuator": 1.0, "record": 0.4}


def spin_budget_us(hop: str, delay: str, m: int = M) -> float:
    """The most a hop's spin may take per copy by design: ``run.spin`` once per deadline at the
    actuator (one per ``m`` copies), once per held copy at the shaper (none when every copy is
    forwarded on arrival), none elsewhere."""
    if hop == "actuator":
        return SPIN_S * 1e6 / m
    if hop == "pathsim" and delay != ZERO_DELAY:
        return SPIN_S * 1e6
    return 0.0


#: The bare relay: publisher -> relay -> sink, three processes on loopback in peer mode, the same
#: Zenoh settings as the loop's packets; the relay reports its CPU from its first message to its
#: last (``getrusage``, the whole process), and its wall window.
RELAY = textwrap.dedent("""\
    import json, os, resource, sys, threading, time, zenoh
    role, port, bursts, m = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))
    except PermissionError:
        pass
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"'); c.insert_json5("scouting/multicast/enabled", "false")
    if role == "relay":
        c.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    else:
        c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    s = zenoh.open(c)
    kw = dict(congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.REAL_TIME)
    done = threading.Event(); count = [0]; expected = bursts * m
    def cpu():
        ru = resource.getrusage(resource.RUSAGE_SELF)
        return ru.ru_utime + ru.ru_stime, ru.ru_nvcsw
    window = {}
    if role == "relay":
        pubs = [s.declare_publisher(f"bench/rx/{i}", **kw) for i in range(m)]
        def relay(smp):
            if not count[0]:
                window["t0"], window["cpu0"] = time.monotonic(), cpu()
            pubs[int(str(smp.key_expr).rsplit("/", 1)[1])].put(smp.payload.to_bytes())
            count[0] += 1
            if count[0] == expected:
                window["t1"], window["cpu1"] = time.monotonic(), cpu()
        sub = s.declare_subscriber("bench/tx/*", relay)
        print("ready", flush=True); sys.stdin.read()
        if "cpu1" not in window and count[0]:  # not all came: the window ends now
            window["t1"], window["cpu1"] = time.monotonic(), cpu()
    elif role == "sink":
        def sink(smp):
            count[0] += 1
            if count[0] >= expected: done.set()
        sub = s.declare_subscriber("bench/rx/*", sink)
        print("ready", flush=True); done.wait(30 + bursts * 0.01)
    else:
        pubs = [s.declare_publisher(f"bench/tx/{i}", **kw) for i in range(m)]
        end = time.monotonic() + 10
        while not all(p.matching_status.matching for p in pubs) and time.monotonic() < end:
            time.sleep(0.01)
        time.sleep(0.5)
        payload = b"x" * 130  # about a command copy
        t = time.perf_counter()
        for b in range(bursts):
            t += 0.005
            time.sleep(max(0.0, t - time.perf_counter()))
            for p in pubs:
                p.put(payload)
        time.sleep(0.3)
    out = {"role": role, "messages": count[0]}
    if window:
        out.update(window_cpu_s=window["cpu1"][0] - window["cpu0"][0], window_s=window["t1"] - window["t0"],
                   window_wakeups=window["cpu1"][1] - window["cpu0"][1])
    print(json.dumps(out), flush=True)
    s.close(); os._exit(0)
""")


# --- the machine's load while a run ran ---------------------------------------------------------------

def _proc_stat() -> tuple[float, float, float]:
    """(busy, steal, total) jiffies of all CPUs since boot (``/proc/stat``'s first line)."""
    with open("/proc/stat", encoding="ascii") as fh:
        f = [float(v) for v in fh.readline().split()[1:]]
    user, nice, system, idle, iowait, irq, softirq, steal = (f + [0.0] * 8)[:8]
    busy = user + nice + system + irq + softirq
    return busy, steal, busy + idle + iowait + steal


def _children_cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


@dataclass
class Load:
    """What the machine did over one run: busy share of all cores, the run's own share of it
    (its processes' CPU, start-up included), the busy loops that kept the cores warm, the rest
    (whatever else ran), and the VM's steal, in cores."""

    busy_cores: float
    own_cores: float
    warm_cores: float
    others_cores: float
    steal_cores: float
    wall_s: float
    loadavg_start: float
    loadavg_end: float


@contextlib.contextmanager
def measured_load(out: list[Load], warm: KeepWarm | None) -> Iterator[None]:
    """Append the :class:`Load` of the block to ``out`` (the block's own processes must be children
    of this one, reaped in it)."""
    hz = os.sysconf("SC_CLK_TCK")
    la0, cpu0, (busy0, steal0, _) = os.getloadavg()[0], _children_cpu(), _proc_stat()
    warm0 = warm.cpu_s() if warm else 0.0
    t0 = time.monotonic()
    yield
    wall = max(time.monotonic() - t0, 1e-9)
    busy1, steal1, _ = _proc_stat()
    busy, own = (busy1 - busy0) / hz / wall, (_children_cpu() - cpu0) / wall
    warm_share = ((warm.cpu_s() if warm else 0.0) - warm0) / wall
    others = max(0.0, busy - own - warm_share)
    out.append(Load(round(busy, 3), round(own, 3), round(warm_share, 3), round(others, 3),
                    round((steal1 - steal0) / hz / wall, 3), round(wall, 2), round(la0, 2),
                    round(os.getloadavg()[0], 2)))


class KeepWarm:
    """One busy loop per core under ``SCHED_IDLE`` (it runs only when nothing else wants the core),
    so that no core of the VM goes idle while a side runs: a wake-up then preempts a running loop
    instead of waking a halted virtual CPU, whichever else runs on the machine. Their CPU is
    read from ``/proc`` so that the load figures can leave it out."""

    def __init__(self, n: int) -> None:
        self.procs = [subprocess.Popen(["sh", "-c", "while :; do :; done"], start_new_session=True)
                      for _ in range(n)]
        for p in self.procs:
            with contextlib.suppress(PermissionError, AttributeError, ProcessLookupError):
                os.sched_setscheduler(p.pid, os.SCHED_IDLE, os.sched_param(0))

    def cpu_s(self) -> float:
        hz, total = os.sysconf("SC_CLK_TCK"), 0.0
        for p in self.procs:
            with contextlib.suppress(OSError, ValueError, IndexError):
                with open(f"/proc/{p.pid}/stat", encoding="ascii") as fh:
                    fields = fh.read().rsplit(")", 1)[1].split()
                total += (float(fields[11]) + float(fields[12])) / hz  # utime, stime
        return total

    def close(self) -> None:
        for p in self.procs:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait()


@contextlib.contextmanager
def keep_warm(on: bool) -> Iterator[KeepWarm | None]:
    warm = KeepWarm(os.cpu_count() or 1) if on else None
    try:
        yield warm
    finally:
        if warm is not None:
            warm.close()


@contextlib.contextmanager
def niceness(n: int) -> Iterator[None]:
    """Run the block (and the children it starts, which inherit it) at niceness ``n``; unchanged
    where it is not permitted."""
    before = os.getpriority(os.PRIO_PROCESS, 0)
    with contextlib.suppress(PermissionError):
        os.setpriority(os.PRIO_PROCESS, 0, n)
    try:
        yield
    finally:
        with contextlib.suppress(PermissionError):
            os.setpriority(os.PRIO_PROCESS, 0, before)


# --- the two sides -------------------------------------------------------------------------------------

def relay(bursts: int, m: int = M) -> dict:
    """One publisher -> relay -> sink run: the relay's CPU per message over its window."""
    from sdnloop.session import free_port

    port, procs = free_port(), {}
    try:
        for role in ("relay", "sink"):
            cmd = [sys.executable, "-c", RELAY, role, str(port), str(bursts), str(m)]
            procs[role] = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                           env=ENV)
            procs[role].stdout.readline()
        subprocess.run([sys.executable, "-c", RELAY, "pub", str(port), str(bursts), str(m)],
                       capture_output=True, text=True, timeout=60 + bursts * 0.02, env=ENV)
        sink = json.loads(procs["sink"].stdout.readline())
        procs["relay"].stdin.close()
        out = json.loads(procs["relay"].stdout.readline())
    finally:
        for p in procs.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=10)
            if p.poll() is None:
                p.kill()
                p.wait()
    n = out["messages"]
    return {"messages": n, "sink_received": sink["messages"], "window_s": round(out.get("window_s", 0.0), 3),
            "us_per_message": round(out["window_cpu_s"] / max(1, n - 1) * 1e6, 2) if n > 1 else None,
            "wakeups_per_burst": round(out.get("window_wakeups", 0) / max(1, n - 1) * m, 2)}


def loop(tmp: Path, steps: int, m: int = M, auth: bool = True, delay: str = ZERO_DELAY) -> dict:
    """One ``sdnloop demo`` of ``m`` flows of delay ``delay`` (default zero: each copy forwarded on
    arrival) at ``d = 1``: each service's CPU over its run window, split into work and spin, per
    copy."""
    scenario = tmp / "cpu.toml"
    flows = flows_toml(delay, m)
    scenario.write_text(SCENARIO.format(d=1, flows=flows, steps=steps, scale=PERIOD_S)
                        + ("" if auth else "\n[security]\nauth = false\n"))
    r = subprocess.run([sys.executable, "-m", "sdnloop", "demo", "--json", "--no-plot", "--scenario",
                        str(scenario), "--out", str(tmp / "cpu.mcap")],
                       capture_output=True, cwd=ROOT, env=ENV, timeout=120 + 3 * steps * PERIOD_S)
    if r.returncode != 0:
        raise RuntimeError(f"demo failed: {r.stderr.decode().strip()[-400:]}")
    summary = json.loads(r.stdout)
    copies = summary["steps"] * m
    return {"steps": summary["steps"], "copies": copies,
            **per_copy(summary["services"], copies, summary["steps"])}


def per_copy(services: dict[str, dict], copies: int, steps: int) -> dict:
    """Each hop's CPU per copy over its run window (total, work, spin, by thread; us) and its
    wake-ups per step, and the loop's totals (the sum of the hops)."""
    hops: dict[str, dict] = {}
    for name in HOPS:
        s = services.get(name, {})
        threads = s.get("run_cpu_by_thread_s") or {}
        wakes = s.get("run_wakeups_by_thread") or {}
        total, spin = sum(threads.values()), s.get("run_spin_cpu_s", 0.0)
        hops[name] = {"total_us": _us(total, copies), "work_us": _us(total - spin, copies),
                      "spin_us": _us(spin, copies),
                      "spin_wall_us": _us(s.get("run_spin_wall_s", 0.0), copies),
                      "by_thread_us": {c: _us(v, copies) for c, v in sorted(threads.items())},
                      "spin_by_thread_us": {c: _us(v, copies) for c, v in
                                            sorted((s.get("run_spin_cpu_by_thread_s") or {}).items())},
                      "wakeups_per_step": round(sum(wakes.values()) / max(1, steps), 2),
                      "wakeups_by_thread_per_step": {c: round(v / max(1, steps), 2)
                                                     for c, v in sorted(wakes.items())},
                      "run_s": s.get("run_s")}
    totals = {k: round(sum(h[k] for h in hops.values()), 2) for k in ("total_us", "work_us", "spin_us")}
    return {**totals, "hops": hops}


def _us(seconds: float, copies: int) -> float:
    return round(seconds / max(1, copies) * 1e6, 2)


# --- rounds --------------------------------------------------------------------------------------------

def spread(values: list[float]) -> dict[str, float | bool | None]:
    """The median of ``values`` and the largest distance of one from it, as a share of the median."""
    if not values:
        return {"median": None, "spread": None, "within_target": None}
    med = float(np.median(values))
    dist = max(abs(v - med) for v in values) / med if med else float("inf")
    return {"median": round(med, 3), "spread": round(dist, 3), "within_target": bool(dist <= TARGET_SPREAD)}


def weighted_mean(runs: list[dict], weights: list[float]) -> dict:
    """Several runs of one side as one: each number the mean of the runs' weighted by ``weights``
    (their messages or copies: the same as pooling their CPU), nested tables entry by entry (an
    entry missing from a run counts as 0), anything else the first run's."""
    total = sum(weights) or 1.0
    out: dict = {}
    for key in dict.fromkeys(k for r in runs for k in r):
        values = [r.get(key) for r in runs]
        if all(isinstance(v, dict) for v in values):
            out[key] = weighted_mean(values, weights)  # type: ignore[arg-type]
        elif all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
            out[key] = round(sum(v * w for v, w in zip(values, weights, strict=True)) / total, 2)
        elif all(v is None or isinstance(v, int | float) for v in values):
            present = [(v, w) for v, w in zip(values, weights, strict=True) if v is not None]
            out[key] = round(sum(v * w for v, w in present) / (sum(w for _, w in present) or 1.0), 2)
        else:
            out[key] = values[0]
    return out


def one_round(tmp: Path, steps: int, runs: int, loads: dict[str, list[Load]], auth: bool,
              warm: KeepWarm | None, delay: str = ZERO_DELAY) -> dict:
    """The loop ``runs`` times, each ``steps / runs`` long, between ``runs + 1`` runs of the relay
    that share ``steps`` bursts (relay, loop, relay, ..., relay); each side's figure pools its
    runs. So neither the state a run happens to start in (where its threads land, how its packets
    batch) nor a drift of the host within the round weighs on one side only: the relay brackets
    every loop run, and it gets the more runs, since a relay run is the shorter to start and its
    figure the one that moves more from one run to the next."""
    sides: dict[str, Callable[[], dict]] = {
        "relay": lambda: relay(max(1, steps // (runs + 1))),
        "loop": lambda: loop(tmp, max(1, steps // runs), auth=auth, delay=delay)}
    done: dict[str, list[dict]] = {"relay": [], "loop": []}
    r: dict = {"order": ["relay", *["loop", "relay"] * runs], "relay_load": [], "loop_load": []}
    for side in r["order"]:
        with measured_load(loads[side], warm):
            done[side].append(sides[side]())
        r[f"{side}_load"].append(loads[side][-1].__dict__)
    r["relay"] = weighted_mean(done["relay"], [x["messages"] for x in done["relay"]])
    r["loop"] = weighted_mean(done["loop"], [x["copies"] for x in done["loop"]])
    r["relay_runs_us_per_message"] = [x["us_per_message"] for x in done["relay"]]
    r["loop_runs_us_per_copy"] = [x["total_us"] for x in done["loop"]]
    rel = r["relay"]["us_per_message"]
    r["ratio_total"] = round(r["loop"]["total_us"] / rel, 3)
    r["ratio_work"] = round(r["loop"]["work_us"] / rel, 3)
    return r


def summarise(rounds: list[dict], delay: str = ZERO_DELAY) -> dict:
    """Medians over the rounds: the ratios with their spread, the relay, the loop and each hop."""
    def med(values: list[float]) -> float:
        return round(float(np.median(values)), 2)

    relay_us = float(np.median([r["relay"]["us_per_message"] for r in rounds]))
    hops = {name: {k: med([r["loop"]["hops"][name][k] for r in rounds])
                   for k in ("total_us", "work_us", "spin_us", "spin_wall_us", "wakeups_per_step")}
            for name in HOPS}
    for name in HOPS:
        classes = sorted({c for r in rounds for c in r["loop"]["hops"][name]["by_thread_us"]})
        hops[name]["by_thread_us"] = {
            c: med([r["loop"]["hops"][name]["by_thread_us"].get(c, 0.0) for r in rounds]) for c in classes}
        work_budget, spin_budget = WORK_BUDGET_RELAYS[name] * relay_us, spin_budget_us(name, delay)
        hops[name]["budget_relays"] = {"work": WORK_BUDGET_RELAYS[name],
                                       "spin": round(spin_budget / relay_us, 2)}
        hops[name]["budget_us"] = {"work": round(work_budget, 1), "spin": round(spin_budget, 1)}
        hops[name]["relays"] = {"work": round(hops[name]["work_us"] / relay_us, 2),
                                "spin": round(hops[name]["spin_us"] / relay_us, 2)}
        hops[name]["within_budget"] = bool(hops[name]["work_us"] <= work_budget
                                           and hops[name]["spin_us"] <= spin_budget)
    budget = sum(h["budget_relays"]["work"] + h["budget_relays"]["spin"] for h in hops.values())
    return {
        "budget_total_relays": round(budget, 2), "target_relays": 5.0,
        "ratio_total": spread([r["ratio_total"] for r in rounds]),
        "ratio_work": spread([r["ratio_work"] for r in rounds]),
        "relay_us_per_message": spread([r["relay"]["us_per_message"] for r in rounds]),
        "loop_total_us_per_copy": spread([r["loop"]["total_us"] for r in rounds]),
        "loop_work_us_per_copy": spread([r["loop"]["work_us"] for r in rounds]),
        "loop_spin_us_per_copy": spread([r["loop"]["spin_us"] for r in rounds]),
        "hops": hops,
    }


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="bench_cpu", description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5, help="paired rounds (default 5)")
    ap.add_argument("--steps", type=int, default=3000,
                    help="samples of the loop per round, and bursts of the relay (default 3000: 12000 "
                         "copies)")
    ap.add_argument("--runs", type=int, default=2,
                    help="runs of the loop a round, each --steps / --runs long, between --runs + 1 runs of "
                         "the relay (default 2)")
    ap.add_argument("--warmup-steps", type=int, default=400,
                    help="a pair not counted, first (default 400; 0: none)")
    ap.add_argument("--nice", type=int, default=-5, help="niceness of both sides' processes (default -5)")
    ap.add_argument("--no-auth", action="store_true", help="the loop with authentication off")
    ap.add_argument("--delay", default=ZERO_DELAY,
                    help="the flows' delay (default zero; e.g. uniform:low=0,high=0.9 holds each copy in "
                         "the shaper, which then spins before each release)")
    ap.add_argument("--keep-warm", action=argparse.BooleanOptionalAction, default=True,
                    help="a SCHED_IDLE busy loop per core while the sides run (default on)")
    ap.add_argument("--quick", action="store_true",
                    help="3 rounds of one 600-step loop run between two relay runs, a 200-step warm-up: "
                         "development")
    ap.add_argument("--out", type=Path, help="also write the figures, with the machine, to this JSON file")
    args = ap.parse_args(argv)
    if args.quick:
        args.rounds, args.steps, args.runs, args.warmup_steps = 3, 600, 1, 200
    h_ms = PERIOD_S * 1e3
    figures: dict = {"shape": f"m = {M} flows of delay {args.delay}, d = 1, h = {h_ms:g} ms wall; relay: "
                              f"bursts of {M} every {h_ms:g} ms; {args.steps} steps or bursts a side a round",
                     "rounds_asked": args.rounds, "steps": args.steps, "runs_per_side": args.runs,
                     "warmup_steps": args.warmup_steps, "delay": args.delay, "nice": args.nice,
                     "keep_warm": args.keep_warm, "auth": not args.no_auth, "quick": args.quick,
                     "target_spread": TARGET_SPREAD}
    t_start = time.monotonic()
    loads: dict[str, list[Load]] = {"relay": [], "loop": []}
    with (niceness(args.nice), keep_warm(args.keep_warm) as warm,
          tempfile.TemporaryDirectory(prefix="bench-cpu-") as tmpdir):
        tmp = Path(tmpdir)
        if args.warmup_steps:
            relay(args.warmup_steps)
            loop(tmp, args.warmup_steps, auth=not args.no_auth, delay=args.delay)
        rounds = []
        for i in range(args.rounds):
            rounds.append(one_round(tmp, args.steps, args.runs, loads, auth=not args.no_auth, warm=warm,
                                    delay=args.delay))
            r = rounds[-1]
            lp = r["loop"]
            print(f"[bench_cpu] round {i + 1}: relay {r['relay']['us_per_message']} us/msg, loop "
                  f"{lp['total_us']} us/copy (work {lp['work_us']}, spin {lp['spin_us']}): "
                  f"{r['ratio_total']}x, work {r['ratio_work']}x; runs {r['relay_runs_us_per_message']} / "
                  f"{r['loop_runs_us_per_copy']}; others' load "
                  f"{[x['others_cores'] for x in r['relay_load']]} / "
                  f"{[x['others_cores'] for x in r['loop_load']]}",
                  file=sys.stderr, flush=True)
    figures["rounds"] = rounds
    figures["median"] = summarise(rounds, args.delay)
    figures["load"] = {side: {k: [getattr(x, k) for x in v] for k in Load.__dataclass_fields__}
                       for side, v in loads.items()}
    figures["bench_wall_s"] = round(time.monotonic() - t_start, 1)
    print(json.dumps(figures, indent=2))
    if args.out:
        from bench.run_all import write_one

        write_one(args.out, "cpu", figures, sys.argv[1:] if argv is None else argv)
    return figures


if __name__ == "__main__":
    main()
