"""``sdnloop demo --scenario SHARED.toml``: several loops live over shared links, one log.

Every loop of the shared scenario runs as ``sdnloop demo`` runs one (its recorder, controller,
shaper, actuator and plant, each its own process with its own Zenoh session, its own loop id, keys
and key space), and one more process holds the shared links (``sdnloop links``,
:mod:`pathsim.link_service`): each loop's shaper asks it, for every copy of a flow that crosses
links, how long the copy spends there, so the copies of every loop queue in the same queues. All
loops share one ``t0`` (given to every service), so their copies of ``u_k`` reach a link at the same
``kh``, as ``simulate`` of the shared scenario has them. Each loop's recorder writes its own run log
(it admits its own loop's signed batches only), and at the end the logs become one file
(:func:`sdnloop.log.loops.merge_loops`), which ``sdnloop check`` judges loop by loop.

The summary gives each loop's dropouts beside the simulated 99 % range of one run's rate
(:func:`sdnloop.offline.shared_simulate.simulate_shared`, ``--sim-runs`` runs).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from controller.design.loop_design import design_loop
from sdnloop.app.forkserver import ForkServer
from sdnloop.app.launcher import READY_TIMEOUT_S, SERVICE_PRELOAD, Launcher, last_line, summary_of
from sdnloop.errors import InputError, SdnloopError
from sdnloop.result import Result
from sdnloop.scenario import scenario_toml
from sdnloop.service.ready import wait_started
from sdnloop.session import SessionOptions, free_port, open_session
from sdnloop.shared_scenario import SharedScenario, load_shared_scenario

#: Wall seconds each loop is given to start its five services before the shared t0. Each is forked
#: from one warm parent, so a loop costs its forks and sessions, not an interpreter's imports: 0.73
#: to 0.82 s a loop, measured once on the 2-core machine at a load average of 15.
START_PER_LOOP_S = 3.0
#: The demo's flags a shared scenario does not take (each loop's own scenario says them).
NOT_SHARED = {"K": "--K", "design_p": "--design-p", "strategy": "--strategy", "ros2": "--ros2",
              "foxglove": "--foxglove", "keys": "--keys"}


def run_shared_demo(args: argparse.Namespace, path: Path) -> Result:
    for attr, flag in NOT_SHARED.items():
        if getattr(args, attr, None) not in (None, False):
            raise InputError(f"{flag}: not for a shared scenario (set it in each loop's scenario)")
    from sdnloop.offline.shared_simulate import check_shared_flows

    overrides = {"steps": args.steps, "time_scale": args.time_scale, "seed": args.seed}
    shared = load_shared_scenario(path, overrides)
    check_shared_flows(shared)
    for i, sc in enumerate(shared.scenarios):
        if design_loop(sc).K is None:
            raise InputError(f"shared scenario: loops.{i}: no stabilizing gain for its flows")
    if not args.start_delay > 0:
        raise InputError(f"--start-delay: expected seconds > 0, got {args.start_delay!r}")
    out = Path(args.out) if args.out else Path("logs") / f"shared-{time.strftime('%Y%m%d-%H%M%S')}.mcap"
    out.parent.mkdir(parents=True, exist_ok=True)
    # every loop's services' warm parent, forked from here before any thread or temporary folder
    env = dict(os.environ)
    env.setdefault("RUST_LOG", "error")
    forks = ForkServer(SERVICE_PRELOAD, env=env, here=True)
    with tempfile.TemporaryDirectory(prefix="sdnloop-shared-") as tmp:
        logs, summaries, links_summary, interrupted = _run_loops(args, shared, path.resolve(), Path(tmp),
                                                                 forks)
        from sdnloop.log.loops import merge_loops

        merge_loops(logs, out)
    payload = {**_summary(shared, out, summaries, links_summary, args.sim_runs), "interrupted": interrupted}
    return Result(payload=payload, text=shared_demo_text(payload), code=130 if interrupted else 0)


def _run_loops(args: argparse.Namespace, shared: SharedScenario, path: Path, tmp: Path, forks: ForkServer
               ) -> tuple[list[tuple[str, str | os.PathLike[str]]], dict[str, dict], dict, bool]:
    """Start the links, then every loop's services with one t0; wait for the run; stop them all."""
    links_port = free_port()
    links_err = tmp / "links.err"
    with links_err.open("wb") as err:
        links = subprocess.Popen([sys.executable, "-m", "sdnloop", "links", "--json", "--scenario", str(path),
                                  "--seed", str(shared.seed), "--listen", f"tcp/127.0.0.1:{links_port}"],
                                 stdout=subprocess.PIPE, stderr=err, start_new_session=True)
    launchers: list[Launcher] = []
    interrupted = [False]
    started_s: dict[str, float] = {}  # wall seconds each loop's services took to be ready
    logs: list[tuple[str, str | os.PathLike[str]]] = []
    watch = None
    # Ctrl-C from here on is ours (a launcher's own wait takes it while it waits): the run stops
    # cleanly whenever it comes, and a run that had begun still writes its log. Set explicitly,
    # since a process started with SIGINT ignored would otherwise ignore it until then.
    got_sigint = [False]
    previous = signal.signal(signal.SIGINT, lambda *_: got_sigint.__setitem__(0, True))
    try:
        watch = open_session(SessionOptions(connect=[f"tcp/127.0.0.1:{links_port}"]))
        if wait_started(watch, "links", links, ["links"], READY_TIMEOUT_S):
            raise SdnloopError(f"demo: the links service did not start: {last_line(links_err)}")
        # one warm parent for every loop's services, warm before t0 is fixed: each loop then costs
        # its forks and sessions, not an interpreter's imports
        forks.spawn(["--version"], stdout=subprocess.DEVNULL).wait()
        t0 = time.time() + args.start_delay + START_PER_LOOP_S * shared.n_loops
        for sc in shared.scenarios:
            loop = sc.run.loop
            toml = tmp / f"{loop}.toml"
            toml.write_text(scenario_toml(sc), encoding="utf-8")
            log = tmp / f"{loop}.mcap"
            logs.append((loop, log))
            common = ["--scenario", str(toml), "--steps", str(sc.run.steps), "--time-scale",
                      repr(sc.run.time_scale), "--seed", str(sc.run.seed), "--t0", repr(t0)]
            priority = args.rt_priority if args.rt_priority is not None else sc.run.rt_priority
            rt = ["--rt-priority", str(priority)]
            extra = {"record": ["--out", str(log), "--sources", "plant,controller,pathsim,actuator"],
                     "controller": rt, "plant": rt, "actuator": rt,
                     "pathsim": [*rt, "--shared", str(path), "--connect", f"tcp/127.0.0.1:{links_port}"]}
            launcher = Launcher(common, extra, loop=loop, m=sc.m, forks=forks)
            launchers.append(launcher)
            began = time.monotonic()
            launcher.start_all()
            started_s[loop] = time.monotonic() - began
        if time.time() > t0 - 0.5:
            raise SdnloopError(f"demo: the loops took too long to start (past t0 - 0.5 s; "
                               f"{START_PER_LOOP_S:g} s a loop)")
        print(f"sdnloop demo: {len(launchers)} loops and their links started; the run begins in "
              f"{max(0.0, t0 - time.time()):.1f} s", file=sys.stderr, flush=True)
        while (time.time() < t0 and not got_sigint[0]
               and all(p.poll() is None for la in launchers for p in la.procs.values())):
            time.sleep(min(0.05, max(0.0, t0 - time.time())))  # a pace: the line below says when it ran
        if got_sigint[0]:
            raise KeyboardInterrupt  # before the run began: nothing to log (the children stop below)
        print("sdnloop demo: running", file=sys.stderr, flush=True)
        sc0 = shared.scenarios[0]
        run_s = max((sc.run.steps + sc.d + 2) * sc.h for sc in shared.scenarios) * sc0.run.time_scale
        end = t0 + run_s * 1.5 + 30.0
        for launcher in launchers:
            if got_sigint[0] or launcher.wait_all(timeout_s=max(1.0, end - time.time()),
                                                  interrupted_by=lambda: got_sigint[0]):
                interrupted[0] = True  # Ctrl-C: every loop stops (shutdown), and the logs are kept
                break
    finally:
        signal.signal(signal.SIGINT, previous)
        for launcher in launchers:
            launcher.shutdown()
        if watch is not None:
            watch.close()
        links_summary = _stop(links)
        forks.close(wait_s=5.0)
    for launcher in launchers:
        failed = launcher.failed()
        if failed and not interrupted[0]:
            names = ", ".join(f"{n} (exit {c})" for n, c in failed)
            raise SdnloopError(f"demo: loop {launcher.loop}: {names} failed: "
                               f"{launcher.last_words(failed[0][0])}")
    services = {la.loop: {**la.summaries, "ready_after_s": started_s.get(la.loop)} for la in launchers}
    return logs, services, links_summary, interrupted[0]


def _stop(proc: subprocess.Popen) -> dict:
    """End the links service (SIGINT: it reports its counts) and read its summary."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=10.0)
    return summary_of(proc)


def _summary(shared: SharedScenario, out: Path, services: dict[str, dict], links: dict,
             sim_runs: int) -> dict:
    """Each loop's dropouts from the one log, beside the simulated range of one run's rate."""
    from sdnloop.check.attribution import attribute
    from sdnloop.check.view import arrange
    from sdnloop.log.reader import read_run
    from sdnloop.offline.shared_simulate import simulate_shared

    sim = simulate_shared(shared, sim_runs, shared.run_steps, shared.seed) if sim_runs >= 2 else None
    loops = []
    for i, sc in enumerate(shared.scenarios):
        run = read_run(out, loop=sc.run.loop)
        att = attribute(arrange(run), sc.d, sc.h, sc.m)
        n = att.attributed_decisions
        row = {"loop": sc.run.loop, "decisions": att.decisions, "dropouts": att.dropouts,
               "network_dropouts": att.network_dropouts, "attributed_decisions": n,
               "network_rate": att.network_dropouts / n if n else None,
               "software_late": len(att.software_late)}
        if sim is not None:
            lp = sim["loops"][i]
            rate = row["network_rate"]
            row.update(sim_rate=lp["dropout_rate"], sim_run_lo=lp["run_rate_lo"],
                       sim_run_hi=lp["run_rate_hi"],
                       inside=rate is not None and lp["run_rate_lo"] <= rate <= lp["run_rate_hi"])
        loops.append(row)
    return {"log": str(out), "loops": loops, "links": links.get("links", {}), "sim_runs": sim_runs,
            "services": services}


def shared_demo_text(s: dict) -> str:
    lines = [f"{len(s['loops'])} loops over shared links, one log: {s['log']}", ""]
    head = f"{'loop':<10} {'decisions':>9} {'dropouts':>8} {'by network':>10} {'rate':>7}"
    if s["sim_runs"] >= 2:
        head += f"   simulated ({s['sim_runs']} runs): mean, 99 % of one run's rate"
    lines.append(head)
    for lp in s["loops"]:
        rate = "-" if lp["network_rate"] is None else f"{lp['network_rate']:.4f}"
        line = (f"{lp['loop']:<10} {lp['decisions']:>9} {lp['dropouts']:>8} {lp['network_dropouts']:>10} "
                f"{rate:>7}")
        if "sim_rate" in lp:
            line += (f"   {lp['sim_rate']:.4f}, [{lp['sim_run_lo']:.4f}, {lp['sim_run_hi']:.4f}] "
                     f"{'inside' if lp['inside'] else 'OUTSIDE'}")
        lines.append(line)
    for name, c in s["links"].items():
        lines.append(f"link {name}: {c['taken']} copies taken, {c['dropped']} dropped (full queue); cross "
                     f"traffic {c['cross_taken']} taken, {c['cross_dropped']} dropped")
    lines.append(f"check each loop: sdnloop check {s['log']}")
    return "\n".join(lines)
