"""``sdnloop demo``: the paper's example (Section IV, Fig. 3) as a live loop of five processes.

It starts the recorder, the decision-maker, the flows, the actuator and the plant, each its own OS
process with its own Zenoh peer session on loopback (no router, no multicast), runs ``--steps``
periods at ``--time-scale`` wall seconds per model second, and then reads the run's MCAP log back to
summarise it: the dropouts against ``p = prod_i (1 - F_i(dh))`` (model eq. (3) and the proof of
Theorem 1) with a 99.9 % Clopper-Pearson interval, the verdict of theory (``p < p_max``, and the
mean-square radius of the gain used), and the final state. It writes a PNG of ``|x_k|^2`` with the
exact ``E|x_k|^2`` (:func:`sdnloop.offline.plot.plot_state`), the paper's Fig. 3.

The children are started by :mod:`sdnloop.app.launcher`, the summary is :mod:`sdnloop.app.demo_report`;
a child that fails makes the demo exit non-zero, naming it.
"""

from __future__ import annotations

import argparse
import contextlib
import shutil
import sys
import tempfile
import time
from collections.abc import Iterator
from importlib import resources
from pathlib import Path

from sdnloop.app.demo_report import CONFIDENCE, summarize_run, summary_text
from sdnloop.app.forkserver import ForkServer
from sdnloop.app.launcher import SERVICE_PRELOAD, Launcher
from sdnloop.errors import InputError, SdnloopError
from sdnloop.live.live_flag import add_live_argument, check_live_flags, parse_endpoint, url_of
from sdnloop.result import Result
from sdnloop.scenario import load_scenario
from sdnloop.shared_scenario import is_shared_scenario
from sdnloop.strategy import add_strategy_flag, flag_strategy
from sdnloop.wire import load_keys

#: The paper's example (Section IV): A = 0.25, B = 1, h = 1, d = 2, m = 2 flows exp(r = 0.5), x0 = 2;
#: shipped with the package (``examples/paper-stable.toml`` is the same file).
DEFAULT_SCENARIO = "paper-stable.toml"
#: Where rmw_zenoh's router listens by default (`ros2 run rmw_zenoh_cpp rmw_zenohd`).
ROS2_ROUTER = "tcp/127.0.0.1:7447"


HELP = """\
Run the paper's example as a live loop: five processes (record, controller, pathsim, actuator,
plant), each with its own Zenoh peer session on 127.0.0.1, no router. Prints a summary (dropouts
against the theoretical p with a 99.9 % interval, the stability verdict of theory, the final
state) and writes the MCAP log and a PNG of |x_k|^2 with the exact E|x_k|^2 (the paper's Fig. 3).
examples/paper-unstable.toml (r = 0.2) shows the other curve of Fig. 3. Ctrl-C stops every child
and still finalises the log.
"""


def configure_demo(parser: argparse.ArgumentParser) -> None:
    parser.description = HELP
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--scenario", metavar="FILE", help="scenario TOML (default: the paper's example)")
    parser.add_argument("--steps", type=int, metavar="N", help="control periods to run (default 200)")
    parser.add_argument("--time-scale", type=float, metavar="S",
                        help="wall seconds per model second (default 0.01: 10 ms a step at h = 1)")
    parser.add_argument("--seed", type=int, help="seed of the delays and the plant noise (default 1); of a "
                        "shared scenario, its links' cross traffic (each loop's own seed is its scenario's)")
    parser.add_argument("--out", metavar="PATH",
                        help="MCAP log to write (default logs/demo-<time>.mcap); the PNG goes next to it")
    parser.add_argument("--K", metavar="GAIN", help="gain on the predicted state (default: the design)")
    parser.add_argument("--design-p", type=float, metavar="P",
                        help="design the gain for dropout rate P (default: the flows' own p; for a "
                             "scenario that is not stabilizable, p_max / 2)")
    add_strategy_flag(parser, "the scenario's")
    parser.add_argument("--start-delay", type=float, default=1.0, metavar="S",
                        help="wall seconds from the start handshake (every child ready) to t0 (default 1)")
    parser.add_argument("--no-plot", action="store_true", help="do not write the PNG")
    parser.add_argument("--keys", metavar="DIR",
                        help="sign with the keys of DIR ('sdnloop keys new DIR'), so that 'sdnloop check "
                             "--keyring DIR' can verify the log (default: fresh keys, dropped at the end)")
    parser.add_argument("--rt-priority", type=int, metavar="N",
                        help="SCHED_FIFO priority of the four loop services, 0 for normal scheduling "
                             "(default: the scenario's run.rt_priority, 20)")
    parser.add_argument("--ros2", nargs="?", const=ROS2_ROUTER, metavar="ROUTER",
                        help="the four loop services also publish the loop as ROS 2 topics in rmw_zenoh's "
                             f"conventions and connect to ROUTER, a Zenoh router of ROS 2 (default "
                             f"{ROS2_ROUTER}, where `ros2 run rmw_zenoh_cpp rmw_zenohd` listens)")
    parser.add_argument("--sim-runs", type=int, default=200, metavar="N",
                        help="with a shared scenario ([[loops]]): simulated runs the live dropout rates "
                             "are set beside (default 200; 0: none)")
    add_live_argument(parser)


def run_demo(args: argparse.Namespace) -> Result:
    with _scenario_file(args) as (scenario_path, scenario_note):
        return _run_demo(args, scenario_path, scenario_note)


def _run_demo(args: argparse.Namespace, scenario_path: Path, scenario_note: str) -> Result:
    if is_shared_scenario(scenario_path):  # several loops over shared links (its --seed: the cross traffic's)
        from sdnloop.app.shared_demo import run_shared_demo

        return run_shared_demo(args, scenario_path)
    overrides = {"run.steps": args.steps, "run.time_scale": args.time_scale, "run.seed": args.seed,
                 "run.rt_priority": args.rt_priority, "strategy": flag_strategy(args)}
    sc = load_scenario(scenario_path, overrides)  # a bad scenario stops here, before anything starts
    if not args.start_delay > 0:
        raise InputError(f"--start-delay: expected seconds > 0, got {args.start_delay!r}")
    setup, gain_args = _gain(sc, args)
    live, live_url = [], None
    check_live_flags(args)  # the recorder serves the view; a bad value or no extra stops here
    if args.foxglove is not None:
        live_url = url_of(*parse_endpoint(args.foxglove))
        live = ["--foxglove", args.foxglove, *(f"--foxglove-origin={o}" for o in args.foxglove_origin or ())]
    out = Path(args.out) if args.out else Path("logs") / f"demo-{time.strftime('%Y%m%d-%H%M%S')}.mcap"
    out.parent.mkdir(parents=True, exist_ok=True)
    common = ["--scenario", str(scenario_path), "--steps", str(sc.run.steps),
              "--time-scale", repr(sc.run.time_scale), "--seed", str(sc.run.seed), "--strategy", sc.strategy]
    # the four loop services' own: scheduling, and ROS 2 (not the recorder's: it writes what they say)
    rt = ["--rt-priority", str(sc.run.rt_priority),
          *(["--ros2", "--connect", args.ros2] if args.ros2 is not None else [])]
    extra = {
        "record": ["--out", str(out), "--sources", "plant,controller,pathsim,actuator", *live],
        "controller": [*gain_args, *rt],
        "plant": ["--start-delay", repr(args.start_delay), *rt],
        "pathsim": rt, "actuator": rt,
    }
    keys = Path(args.keys).resolve() if args.keys else None
    if keys is not None:
        load_keys(keys, None)  # a missing or broken key directory stops here, before anything starts
    # the services' warm parent, forked from this process, which has imported most of what they
    # need, before it makes any thread or temporary folder (a fresh interpreter would import it all)
    forks = ForkServer(SERVICE_PRELOAD, here=True)
    launcher = Launcher(common, extra, loop=sc.run.loop, m=sc.m, keys=keys, forks=forks)
    interrupted = False
    try:
        launcher.start_all()
        if live_url:
            print(f"sdnloop demo: live view on {live_url} (Foxglove: Open connection, Foxglove WebSocket; "
                  "layout: examples/foxglove-layout.json)", file=sys.stderr, flush=True)
        interrupted = launcher.wait_all(timeout_s=args.start_delay + 30.0
                                        + (sc.run.steps + sc.d + 2) * sc.h * sc.run.time_scale * 1.5)
    finally:
        launcher.shutdown()
        forks.close(wait_s=5.0)  # the children have ended: so does their parent (its CPU is the demo's)
    failed = launcher.failed()
    if failed and not interrupted:
        names = ", ".join(f"{n} (exit {c})" for n, c in failed)
        raise SdnloopError(f"demo: {names} failed: {launcher.last_words(failed[0][0])}")
    from sdnloop.log.reader import read_run
    from sdnloop.offline.plot import plot_state

    run = read_run(out, allow_incomplete=True)
    summary = summarize_run(run, setup, confidence=CONFIDENCE)
    summary.update({"log": str(out), "scenario": scenario_note, "interrupted": interrupted,
                    "services": launcher.summaries})
    if not args.no_plot:
        png = out.with_suffix(".png")
        plot_state(run, setup, png)
        summary["png"] = str(png)
    return Result(payload=summary, text=summary_text(summary), code=130 if interrupted else 0)


@contextlib.contextmanager
def _scenario_file(args: argparse.Namespace) -> Iterator[tuple[Path, str]]:
    """The scenario the services read: the file named, or the built-in one written to a folder of
    its own for the run's length (removed after it)."""
    if args.scenario:
        yield Path(args.scenario).resolve(), args.scenario
        return
    # removed by hand, not by a TemporaryDirectory: the services' parent is forked from this process
    # (ForkServer(here=True)), and a finalizer it inherited would run at each service's exit
    folder = Path(tempfile.mkdtemp(prefix="sdnloop-demo-scenario-"))
    try:
        tmp = folder / DEFAULT_SCENARIO
        tmp.write_text(resources.files("sdnloop.app").joinpath(DEFAULT_SCENARIO).read_text(encoding="utf-8"),
                       encoding="utf-8")
        yield tmp, "the paper's example (built in)"
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _gain(sc, args: argparse.Namespace):
    """The loop setup and the controller flags for the gain, checked before anything starts."""
    from controller.design.loop_design import design_loop

    setup = design_loop(sc, K=args.K, design_p=args.design_p)
    flags: list[str] = []
    if args.K is not None:
        flags = ["--K", args.K]
    elif args.design_p is not None:
        flags = ["--design-p", repr(args.design_p)]
    elif setup.K is None:  # not stabilizable: run a gain designed for a rate it could handle
        design_p = 0.5 * setup.p_max
        setup = design_loop(sc, design_p=design_p)
        flags = ["--design-p", repr(design_p)]
    return setup, flags
