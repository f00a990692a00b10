"""End to end: ``sdnloop demo`` over real Zenoh processes, judged from its MCAP log alone.

The log must show the paper's rules (Section III-A): the dropout rate inside a 99.9 % binomial
interval of ``p = prod_i (1 - F_i(dh))``, the deadline rule and the first-arrival rule for every
``k``, and the plant trace ``x_{k+1} = A_h x_k + gamma B_h u``. Every check here is recomputed from
the raw records, independently of the demo's own summary and of ``sdnloop check``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import PAPER_TOML, ROOT, SERVICE_ENV, demo, wait_for
from scipy.linalg import expm
from scipy.stats import binom

from sdnloop.distributions import dropout_probability
from sdnloop.log.reader import read_run
from sdnloop.scenario import load_scenario


def binomial_interval(n: int, p: float, confidence: float) -> tuple[int, int]:
    """Acceptance region for the dropout count: central ``confidence`` mass of Binomial(n, p)."""
    a = (1 - confidence) / 2
    return int(binom.ppf(a, n, p)), int(binom.ppf(1 - a, n, p))


def test_demo_run_is_complete_and_quick(demo_log):
    out, summary, elapsed = demo_log
    assert elapsed < 60
    run = read_run(out)
    assert run.complete
    assert not any(v["missing"] or v["duplicates"] for v in run.seq_gaps().values())
    assert len(run.records("/actuator/apply")) == 400
    assert len(run.records("/plant/state")) == 400 + 2 + 1
    assert Path(summary["png"]).stat().st_size > 10_000
    events = [e.kind for e in run.records("/run/event")]
    assert events.count("started") == 4 and events.count("stopped") == 4
    assert summary["ms_stable"] and summary["stabilizable"]


def test_the_loop_services_run_real_time_where_permitted(demo_log):
    """As root (CI, this project's machines) every service of the loop ran under SCHED_FIFO at the
    default priority; elsewhere each says why not. The recorder is never real-time."""
    from sdnloop.realtime import DEFAULT_PRIORITY

    out, summary, _ = demo_log
    started = {e.detail.split(": ", 1)[0]: json.loads(e.detail.split(": ", 1)[1])
               for e in read_run(out).records("/run/event") if e.kind == "started"}
    assert set(started) == {"plant", "controller", "pathsim", "actuator"}
    for name, detail in started.items():
        rt = detail["realtime"]
        assert rt == summary["services"][name]["realtime"], name
        if os.geteuid() == 0:
            assert (rt["policy"], rt["priority"], rt["memory_locked"]) == ("fifo", DEFAULT_PRIORITY, True)
        else:
            assert rt["policy"] == "other" and rt["why_not"], name
    assert "realtime" not in summary["services"]["record"]
    # the actuator's watchdog is on by default (run.watchdog), with zero as its safe input
    assert started["actuator"]["watchdog"] == 10


def test_dropout_rate_of_the_emulated_network_matches_theory(demo_log):
    """The network's dropouts (no copy whose drawn delay, counted from kh, is <= dh) are Binomial(n, p)
    whatever the machine's load; software's own dropouts are counted apart, and they add up."""
    out, summary, _ = demo_log
    run = read_run(out)
    sc = load_scenario(PAPER_TOML)
    p = dropout_probability(sc.distributions(), sc.d * sc.h)
    assert p == pytest.approx(np.exp(-2.0))  # two exp(0.5) flows, dh = 2: e^{-(r1+r2) d h}
    applies = run.records("/actuator/apply")
    shaped = {(s.k, s.flow): s for tl in run.flows().values() for s in tl.records}
    due = {a.k: [f for f in (1, 2) if shaped[(a.k, f)].delay is not None
                 and shaped[(a.k, f)].delay <= sc.d * sc.h] for a in applies}
    network = sum(not due[a.k] for a in applies)
    lo, hi = binomial_interval(len(applies), p, 0.999)
    assert lo <= network <= hi, (network, lo, hi)
    drops = sum(not a.applied for a in applies)
    by_software = sum(not a.applied and bool(due[a.k]) for a in applies)
    saved = sum(a.applied and not due[a.k] for a in applies)
    assert drops == network - saved + by_software
    assert summary["dropouts"] == drops and summary["network_dropouts"] == network
    assert summary["software_dropouts"] == by_software and summary["software_saves"] == saved


def test_every_shaped_delay_is_the_keyed_draw_of_its_seed_flow_and_k(demo_log):
    """The live shaper's delay for copy (k, i) is D(seed, i, k), what `simulate` draws with the same
    seed: nothing else that reached the shaper took a draw from it."""
    from pathsim.draws import KeyedDelays

    out, _, _ = demo_log
    run = read_run(out)
    sc = load_scenario(PAPER_TOML)
    assert run.meta.seed == 7
    checked = 0
    for flow, tl in run.flows().items():
        draws = KeyedDelays(sc.flows[flow - 1].distribution, 7, flow)
        for s in tl.records:
            expected = draws(s.k)
            assert (s.delay is None) == np.isinf(expected), (flow, s.k)
            if s.delay is not None:
                assert s.delay == expected, (flow, s.k)
            checked += 1
    assert checked == 2 * 400


def test_deadline_and_first_arrival_rules_hold_for_every_k(demo_log):
    out, summary, _ = demo_log
    run = read_run(out)
    sc = load_scenario(PAPER_TOML)
    d, h = sc.d, sc.h
    commands = {c.k: c for c in run.records("/controller/command")}
    arrivals: dict[int, list] = {}
    for a in run.records("/actuator/arrival"):
        arrivals.setdefault(a.k, []).append(a)
    shaped = {(s.k, s.flow): s for tl in run.flows().values() for s in tl.records}
    assert len(shaped) == 2 * 400
    lead = sc.run.hop_allowance / sc.run.time_scale  # released that early, for the hop's own latency
    for a in run.records("/actuator/arrival"):
        s = shaped[(a.k, a.flow)]
        assert s.t_out is not None, "a lost copy was forwarded"
        assert s.t_out == pytest.approx(a.k * h + s.delay, abs=1e-9), "the delay counts from kh"
        assert s.t_release is not None and s.t_release >= s.t_out - lead - 1e-9, "released too early"
        assert s.t_release >= s.t_recv, "released before it came"
        assert a.t_arrive >= s.t_release, "a copy arrived before the shaper released it"
        assert a.on_time == (a.t_arrive <= (a.k + d) * h)
    lost = {key for key, s in shaped.items() if s.t_out is None}
    assert not lost & {(a.k, a.flow) for a in run.records("/actuator/arrival")}
    software_late = on_time_by_shaper = 0
    for ap in run.records("/actuator/apply"):
        k = ap.k
        assert ap.t_deadline == pytest.approx((k + d) * h, abs=1e-9)
        assert ap.t_applied >= ap.t_deadline
        on_time = sorted((a for a in arrivals.get(k, []) if a.t_arrive <= ap.t_deadline),
                         key=lambda a: a.t_arrive)
        # decided after the plant's next sample (an actuator a busy host held up): a dropout
        # whatever arrived, since the plant has integrated zero already (actuator/deadline.py)
        expired = ap.t_applied > ap.t_deadline + h
        if on_time and not expired:
            assert ap.applied and ap.flow == on_time[0].flow
            assert ap.u == commands[k].u
        else:
            assert not ap.applied and ap.flow is None and ap.u == [0.0]
        for f in (1, 2):
            s = shaped[(k, f)]
            if s.delay is not None and s.delay <= d * h:
                on_time_by_shaper += 1
                if not any(a.flow == f and a.t_arrive <= ap.t_deadline for a in arrivals.get(k, [])):
                    software_late += 1
    # every copy due by its draw that software made late is counted as such (how many there are
    # depends on the machine's load: bench/bench_live.py measures that, no test asserts it)
    assert (summary["software_late"], summary["due_by_draw"]) == (software_late, on_time_by_shaper)


def test_plant_trace_obeys_the_sampled_model(demo_log):
    out, _, _ = demo_log
    run = read_run(out)
    sc = load_scenario(PAPER_TOML)
    a, b, h, d = sc.A[0][0], sc.B[0][0], sc.h, sc.d
    # ZOH by the matrix exponential of [[A, B], [0, 0]] (independent of sdnloop.discretize)
    E = expm(np.array([[a, b], [0.0, 0.0]]) * h)
    A_h, B_h = E[0, 0], E[0, 1]
    x = {s.k: s.x[0] for s in run.records("/plant/state")}
    # an apply that reached the plant after its next sample is a recorded fault: the plant held zero
    missing = {json.loads(e.detail.split(": ", 1)[1])["k"] for e in run.records("/run/event")
               if e.kind == "apply_missing"}
    # how many there are is the host's load (a stalled actuator), not a rule: each names a decision
    applies = run.records("/actuator/apply")
    assert missing <= {ap.k for ap in applies}, missing - {ap.k for ap in applies}
    v = {ap.k + d: 0.0 if ap.k in missing else ap.u[0] for ap in applies}
    assert x[0] == 2.0
    for j in range(max(x)):
        expected = A_h * x[j] + B_h * v.get(j, 0.0)
        assert x[j + 1] == pytest.approx(expected, rel=1e-9, abs=1e-12), j
    assert abs(x[max(x)]) < 1e-3  # stable loop, 400 steps: the state has gone to zero


def test_bad_scenario_stops_before_anything_starts(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(PAPER_TOML.read_text().replace('delay = "exp:rate=0.5"', 'delay = "exp:rate=-1"', 1))
    t = time.monotonic()
    r = demo("--scenario", str(bad), "--out", str(tmp_path / "x.mcap"), timeout=60)
    assert r.returncode == 2
    err = r.stderr.decode().strip()
    assert len(err.splitlines()) == 1 and "flows.0.delay" in err and "rate" in err
    assert not (tmp_path / "x.mcap").exists()
    assert time.monotonic() - t < 30


SERVICES = ("record", "controller", "pathsim", "actuator", "plant")


def _children(pid: int) -> dict[str, int]:
    """The demo's services, by name: the processes under it (from /proc) that carry a service's
    name (the launcher forks them from a warm parent of its own, which names each)."""
    found = {}
    todo = [pid]
    while todo:
        for task in Path(f"/proc/{todo.pop()}/task").iterdir():
            try:
                children = (task / "children").read_text().split()
            except OSError:
                continue
            for child in children:
                todo.append(int(child))
                try:
                    name = Path(f"/proc/{child}/comm").read_text().strip()
                except OSError:
                    continue
                if name in SERVICES:
                    found[name] = int(child)
    return found


def _gone(pid: int) -> bool:
    """The process has exited (and was reaped, or is a zombie)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z"
    except OSError:
        return True


def _start_long_demo(out: Path) -> tuple[subprocess.Popen, dict[str, int]]:
    proc = subprocess.Popen([sys.executable, "-m", "sdnloop", "demo", "--json", "--steps", "100000",
                             "--time-scale", "0.01", "--out", str(out), "--no-plot"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT, env=SERVICE_ENV)
    kids: dict[str, int] = {}

    def all_started() -> bool:
        nonlocal kids
        assert proc.poll() is None, proc.stderr.read().decode()
        kids = _children(proc.pid)
        return len(kids) >= 5

    wait_for(all_started, timeout=60, interval=0.2)  # the /proc table sends no event: a poll
    assert len(kids) == 5, kids
    # the loop is running once the recorder has flushed decisions to the log (it does every second):
    # a file another process writes, which sends no event either
    wait_for(lambda: _logged(out, "/actuator/apply") >= 20, timeout=60, interval=0.2)
    return proc, kids


def _logged(path: Path, topic: str) -> int:
    """How many records of ``topic`` the log being written at ``path`` holds so far."""
    from sdnloop.errors import LogError
    from sdnloop.log.scan import scan_file

    try:
        scan = scan_file(str(path), strict=False)
    except LogError:  # not there yet, or not a log yet
        return 0
    return sum(len(scan.messages[i].data) for i, ch in scan.channels.items()
               if ch.topic == topic and i in scan.messages)


def test_ctrl_c_stops_every_child_and_finalises_the_log(tmp_path):
    out = tmp_path / "int.mcap"
    proc, kids = _start_long_demo(out)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr.decode()
    for name, pid in kids.items():
        assert _gone(pid), name
    summary = json.loads(stdout)
    assert summary["interrupted"] and summary["steps"] > 10
    run = read_run(out)  # complete: footer and summary written
    assert run.complete
    assert not any(v["missing"] for v in run.seq_gaps().values())


def test_a_child_that_dies_fails_the_demo_naming_it(tmp_path):
    out = tmp_path / "die.mcap"
    proc, kids = _start_long_demo(out)
    os.kill(kids["pathsim"], signal.SIGKILL)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 1
    err = stderr.decode().strip()
    assert "pathsim" in err and len(err.splitlines()) == 1
    for name, pid in kids.items():
        assert _gone(pid), name


def test_a_child_that_cannot_start_fails_the_demo_with_its_last_words(tmp_path):
    """The launcher waits for each child's ready token; one that exits first (here the recorder, whose
    live view's port is taken) is named with the last line it printed, and the others are stopped."""
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        r = demo("--steps", "5", "--no-plot", "--out", str(tmp_path / "x.mcap"),
                 "--foxglove", f"127.0.0.1:{port}")
    err = r.stderr.decode().strip()
    assert r.returncode == 1 and len(err.splitlines()) == 1, err
    assert "record exited with 2 while starting" in err and "--foxglove: cannot serve" in err, err


def test_summary_text_of_the_stable_run_names_every_figure(demo_log):
    from sdnloop.app.demo_report import summary_text

    _, summary, _ = demo_log
    text = summary_text(summary)
    for needle in ("dropouts", "theory p = 0.1353", "99.9% interval", "p_max = 0.3619", "stabilizable",
                   "mean-square stable", "final state   x_402", "apply error   median"):
        assert needle in text, (needle, text)


def test_the_summary_sets_the_runs_cost_beside_its_expectation(demo_log):
    """The live run's J_N from its log (/plant/state and what the plant held), as check computes it,
    beside the exact E J_N of the loop; information, not a verdict."""
    from controller.design.loop_design import design_of_run
    from sdnloop.app.demo_report import summary_text
    from sdnloop.log.contract import event_detail

    log, summary, _ = demo_log
    cost = summary["cost"]
    run = read_run(log)
    states = {s.k: np.asarray(s.x, dtype=float) for s in run.records("/plant/state")}
    applies = {a.k: np.asarray(a.u, dtype=float) for a in run.records("/actuator/apply")}
    # a decision that reached the plant after its next sample was held as zero (an apply_missing event)
    late = {event_detail(e)[1].get("k") for e in run.records("/run/event") if e.kind == "apply_missing"}
    setup = design_of_run(run)
    n = cost["horizon"]
    assert n == max(states) and cost["information"] is True
    by_hand = sum(float(states[k] @ setup.Q @ states[k]) for k in range(n))
    by_hand += sum(float(applies[k - setup.d] @ setup.R @ applies[k - setup.d]) for k in range(setup.d, n)
                   if k - setup.d not in late)
    assert cost["J"] == pytest.approx(by_hand, rel=1e-12)
    assert cost["J_exact"] == pytest.approx(setup.cost(n).total, rel=1e-12)
    assert f"this run's J_{n} = " in summary_text(summary)
