"""``sdnloop demo``: the paper's example (Section IV, Fig. 3) as a live loop of five processes.

It starts the recorder, the decision-maker, the flows, the actuator and the plant, each its own OS
process with its own Zenoh peer session on loopback (no router, no multicast), runs ``--steps``
periods at ``--time-scale`` wall seconds per model second, and then reads the run's MCAP log back to
summarise it: the dropouts against ``p = prod_i (1 - F_i(dh))`` (model eq. (3) and the proof of
Theorem 1) with a 99.9 % Clopper-Pearson interval, the verdict of theory (``p < p_max``, and the
mean-square radius of the gain used), and the final state. It writes a PNG of ``|x_k|^2`` with the
exact ``E|x_k|^2`` (:func:`controller.design.second_moment.mean_square`), the paper's Fig. 3.

Start-up: each child listens on its own loopback port and connects to the ones started before it;
the plant, started last, picks ``t0 = now + start delay`` and answers the others' requests for it on
the start key (:mod:`sdnloop.service.start`). Ctrl-C stops every child (the recorder last, so the log is
finalised); a child that fails makes the demo exit non-zero, naming it.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from sdnloop.errors import InputError, SdnloopError
from sdnloop.result import Result
from sdnloop.scenario import load_scenario
from sdnloop.wire import KEYS_ENV_VAR, new_keys

#: The paper's example (Section IV): A = 0.25, B = 1, h = 1, d = 2, m = 2 flows exp(r = 0.5), x0 = 2.
DEFAULT_SCENARIO = """\
# The paper's worked example (Section IV): dx/dt = 0.25 x + u, h = 1, d = 2, m = 2 flows with
# exponential delays of rate 0.5 each; p = e^{-2} < p_max, so the loop is mean-square stabilizable.
A = [[0.25]]
B = [[1.0]]
h = 1.0
d = 2
x0 = [2.0]
Q = [[1.0]]
R = [[1.0]]

[[flows]]
delay = "exp:rate=0.5"

[[flows]]
delay = "exp:rate=0.5"

[run]
steps = 200
time_scale = 0.01
seed = 1
"""

#: Start order: the recorder first (nothing is lost), the plant last (it fixes t0).
ORDER = ("record", "controller", "pathsim", "actuator", "plant")
CONFIDENCE = 0.999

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
    parser.add_argument("--seed", type=int, help="seed of the delays and the plant noise (default 1)")
    parser.add_argument("--out", metavar="PATH",
                        help="MCAP log to write (default logs/demo-<time>.mcap); the PNG goes next to it")
    parser.add_argument("--K", metavar="GAIN", help="gain on the predicted state (default: the design)")
    parser.add_argument("--design-p", type=float, metavar="P",
                        help="design the gain for dropout rate P (default: the flows' own p; for a "
                             "scenario that is not stabilizable, p_max / 2)")
    parser.add_argument("--start-delay", type=float, default=2.0, metavar="S",
                        help="wall seconds between the last child's start and t0 (default 2)")
    parser.add_argument("--no-plot", action="store_true", help="do not write the PNG")
    parser.add_argument("--rt-priority", type=int, metavar="N",
                        help="SCHED_FIFO priority of the four loop services, 0 for normal scheduling "
                             "(default: the scenario's run.rt_priority, 20)")


def run_demo(args: argparse.Namespace) -> Result:
    scenario_path, scenario_note = _scenario_file(args)
    overrides = {"run.steps": args.steps, "run.time_scale": args.time_scale, "run.seed": args.seed,
                 "run.rt_priority": args.rt_priority}
    sc = load_scenario(scenario_path, overrides)  # a bad scenario stops here, before anything starts
    if not args.start_delay > 0:
        raise InputError(f"--start-delay: expected seconds > 0, got {args.start_delay!r}")
    setup, gain_args = _gain(sc, args)
    out = Path(args.out) if args.out else Path("logs") / f"demo-{time.strftime('%Y%m%d-%H%M%S')}.mcap"
    out.parent.mkdir(parents=True, exist_ok=True)
    common = ["--scenario", str(scenario_path), "--steps", str(sc.run.steps),
              "--time-scale", repr(sc.run.time_scale), "--seed", str(sc.run.seed)]
    rt = ["--rt-priority", str(sc.run.rt_priority)]
    extra = {
        "record": ["--out", str(out), "--sources", "plant,controller,pathsim,actuator"],
        "controller": [*gain_args, *rt],
        "plant": ["--start-delay", repr(args.start_delay), *rt],
        "pathsim": rt, "actuator": rt,
    }
    launcher = Launcher(common, extra)
    interrupted = False
    try:
        launcher.start_all()
        interrupted = launcher.wait_all(timeout_s=args.start_delay + 30.0
                                        + (sc.run.steps + sc.d + 2) * sc.h * sc.run.time_scale * 1.5)
    finally:
        launcher.shutdown()
    failed = launcher.failed()
    if failed and not interrupted:
        names = ", ".join(f"{n} (exit {c})" for n, c in failed)
        raise SdnloopError(f"demo: {names} failed: {launcher.last_words(failed[0][0])}")
    from sdnloop.log.reader import read_run

    run = read_run(out, allow_incomplete=True)
    summary = summarize_run(run, setup, confidence=CONFIDENCE)
    summary.update({"log": str(out), "scenario": scenario_note, "interrupted": interrupted,
                    "services": launcher.summaries})
    if not args.no_plot:
        png = out.with_suffix(".png")
        plot_state_response(run, setup, png)
        summary["png"] = str(png)
    return Result(payload=summary, text=summary_text(summary), code=130 if interrupted else 0)


# -- the children ---------------------------------------------------------------------------------
class Launcher:
    """Start the five services in :data:`ORDER`, each listening on a fresh loopback port."""

    def __init__(self, common: list[str], extra: dict[str, list[str]]) -> None:
        self.common = common
        self.extra = extra
        self.ports: dict[str, int] = {}
        self.procs: dict[str, subprocess.Popen] = {}
        self.errfiles: dict[str, Path] = {}
        self.summaries: dict[str, dict] = {}
        self._tmp = tempfile.TemporaryDirectory(prefix="sdnloop-demo-")
        self.env = dict(os.environ)
        keys = Path(self._tmp.name) / "keys"  # a fresh key per role and run, never logged
        new_keys(keys)
        self.env[KEYS_ENV_VAR] = str(keys)
        self.env.setdefault("RUST_LOG", "error")

    def start_all(self) -> None:
        for name in ORDER:
            port = free_port()
            cmd = [sys.executable, "-m", "sdnloop", name, "--json", *self.common, *self.extra[name],
                   "--listen", f"tcp/127.0.0.1:{port}"]
            for earlier in self.ports.values():
                cmd += ["--connect", f"tcp/127.0.0.1:{earlier}"]
            err = Path(self._tmp.name) / f"{name}.err"
            self.errfiles[name] = err
            self.procs[name] = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err.open("wb"),
                                                env=self.env, start_new_session=True)
            self.ports[name] = port
            self._wait_listening(name, port, timeout_s=60.0)

    def _wait_listening(self, name: str, port: int, timeout_s: float) -> None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self.procs[name].poll() is not None:
                raise SdnloopError(f"demo: {name} exited with {self.procs[name].returncode} while starting: "
                                   f"{self.last_words(name)}")
            with socket.socket() as s:
                s.settimeout(0.2)
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    return
            time.sleep(0.05)
        raise SdnloopError(f"demo: {name} did not listen on port {port} within {timeout_s:g} s")

    def wait_all(self, timeout_s: float) -> bool:
        """Wait for every child to end by itself; True if Ctrl-C cut the run short."""
        interrupted = False
        previous = signal.signal(signal.SIGINT, lambda *_: None)
        got_sigint = [False]

        def on_sigint(*_):
            got_sigint[0] = True

        signal.signal(signal.SIGINT, on_sigint)
        try:
            end = time.monotonic() + timeout_s
            while time.monotonic() < end:
                if got_sigint[0] and not interrupted:
                    interrupted = True
                    self.stop_loop_services()
                    end = time.monotonic() + 15.0
                codes = {n: p.poll() for n, p in self.procs.items()}
                if any(c not in (None, 0) for c in codes.values()) and not interrupted:
                    return False  # a child died: shutdown() stops the rest
                if all(c is not None for c in codes.values()):
                    return interrupted
                time.sleep(0.05)
            return interrupted
        finally:
            signal.signal(signal.SIGINT, previous)

    def stop_loop_services(self) -> None:
        for name in ORDER[::-1]:
            if name != "record" and self.procs[name].poll() is None:
                self.procs[name].send_signal(signal.SIGINT)

    def shutdown(self) -> None:
        """Stop whatever still runs: the loop services, then the recorder (it finalises the log)."""
        self.stop_loop_services()
        for name in ORDER[::-1]:
            if name == "record":
                continue
            _wait(self.procs[name], 10.0)
        rec = self.procs.get("record")
        if rec is not None and rec.poll() is None:
            _wait(rec, 3.0)  # it stops by itself once every source said "stopped"
            if rec.poll() is None:
                rec.send_signal(signal.SIGTERM)  # it writes out its backlog, then finalises
                _wait(rec, 60.0)
        for name, proc in self.procs.items():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            out = proc.stdout.read() if proc.stdout else b""
            if proc.stdout:
                proc.stdout.close()
            try:
                self.summaries[name] = json.loads(out.decode().strip().splitlines()[-1])
            except (ValueError, IndexError):
                self.summaries[name] = {}

    def failed(self) -> list[tuple[str, int]]:
        return [(n, p.returncode) for n, p in self.procs.items() if p.returncode not in (0, None)
                and p.returncode != -signal.SIGINT]

    def last_words(self, name: str) -> str:
        try:
            lines = self.errfiles[name].read_text(errors="replace").strip().splitlines()
        except OSError:
            return "(no output)"
        return lines[-1] if lines else "(no output)"


def _wait(proc: subprocess.Popen, timeout_s: float) -> None:
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=timeout_s)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _scenario_file(args: argparse.Namespace) -> tuple[Path, str]:
    if args.scenario:
        return Path(args.scenario).resolve(), args.scenario
    tmp = Path(tempfile.mkdtemp(prefix="sdnloop-demo-scenario-")) / "paper-stable.toml"
    tmp.write_text(DEFAULT_SCENARIO, encoding="utf-8")
    return tmp, "the paper's example (built in)"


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


# -- the summary ----------------------------------------------------------------------------------
def summarize_run(run, setup, confidence: float = CONFIDENCE) -> dict:
    """Dropouts vs theory (the network's apart from software's), the stability verdict, the final
    state, from a run log. The dropout rate is judged as ``check`` judges it
    (:func:`sdnloop.offline.check.attribute`)."""
    from sdnloop.log.contract import TOPIC_APPLY, TOPIC_REJECT, TOPIC_STATE
    from sdnloop.offline.check import arrange, attribute, clopper_pearson

    applies = run.records(TOPIC_APPLY)
    states = sorted(run.records(TOPIC_STATE), key=lambda r: r.k)
    att = attribute(arrange(run), setup.d, setup.h, len(setup.dists))
    n = len(applies)
    drops = sum(1 for a in applies if not a.applied)
    n_net = att.attributed_decisions
    lo, hi = clopper_pearson(att.network_dropouts, n_net, confidence) if n_net else (0.0, 1.0)
    radius = setup.loop_radius()
    scale = run.meta.time_scale if run.meta else 1.0
    err = np.array([abs(a.t_applied - a.t_deadline) for a in applies]) * scale
    sq = np.array([float(np.dot(s.x, s.x)) for s in states])
    return {
        "steps": n, "dropouts": drops, "dropout_rate": drops / n if n else float("nan"),
        "network_dropouts": att.network_dropouts, "software_dropouts": len(att.software_dropouts),
        "software_saves": len(att.software_saves), "software_early": att.software_early,
        "unattributed_decisions": att.unattributed,
        "network_dropout_rate": att.network_dropouts / n_net if n_net else float("nan"),
        "software_late": len(att.software_late), "due_by_draw": att.due,
        "software_late_by_stage": dict(att.stages),
        "p_theory": setup.p, "p_interval": [lo, hi], "confidence": confidence,
        "dropouts_consistent": bool(lo <= setup.p <= hi),
        "p_max": setup.p_max, "stabilizable": bool(setup.p < setup.p_max),
        "gain": np.asarray(setup.K).tolist(), "gain_source": setup.gain_source, "p_model": setup.p_model,
        "ms_radius": radius, "ms_stable": bool(radius < 1.0),
        "samples": len(states), "x_final": list(states[-1].x) if states else None,
        "x_sq_final": float(sq[-1]) if sq.size else None,
        "rejections": len(run.records(TOPIC_REJECT)),
        "apply_error_wall_us": {"median": float(np.median(err) * 1e6) if n else None,
                                "p99": float(np.percentile(err, 99) * 1e6) if n else None},
        "log_complete": bool(run.complete),
        "seq_gaps": {k: v["missing"] for k, v in run.seq_gaps().items() if v["missing"]},
    }


def summary_text(s: dict) -> str:
    lo, hi = s["p_interval"]
    verdict = ("stabilizable (p < p_max)" if s["stabilizable"] else "NOT stabilizable (p >= p_max)")
    ms = "mean-square stable" if s["ms_stable"] else "mean-square UNSTABLE"
    lines = [
        f"sdnloop demo: {s['steps']} steps of {s['scenario']}",
        (f"  dropouts      {s['dropouts']}/{s['steps']}: {s['network_dropouts']} by the network "
         f"= {s['network_dropout_rate']:.4f}; " if s["steps"] else "  dropouts      none decided; ")
        + f"theory p = {s['p_theory']:.4f}, "
        f"{s['confidence']:.1%} interval [{lo:.4f}, {hi:.4f}] "
        f"({'consistent' if s['dropouts_consistent'] else 'INCONSISTENT'})",
        f"  software      {s['software_dropouts']} dropouts; {s['software_late']} of {s['due_by_draw']} "
        "copies due by their draw arrived late"
        + (" (" + ", ".join(f"{n} {st}" for st, n in s["software_late_by_stage"].items()) + ")"
           if s["software_late_by_stage"] else "")
        + (f"; {s['software_early']} not due arrived early, {s['software_saves']} network dropouts applied"
           if s["software_early"] else "")
        + (f"; {s['unattributed_decisions']} decisions unattributed" if s["unattributed_decisions"] else ""),
        f"  theory        p_max = {s['p_max']:.4f}: {verdict}; gain {s['gain']} ({s['gain_source']}): "
        f"{ms}, radius {s['ms_radius']:.4f}",
        f"  final state   x_{s['samples'] - 1} = {s['x_final']}",
        "  apply error   " + (f"median {s['apply_error_wall_us']['median']:.0f} us, "
                               f"p99 {s['apply_error_wall_us']['p99']:.0f} us (wall)"
                               if s["steps"] else "no deadline reached"),
        f"  rejections    {s['rejections']}; log {s['log']}"
        + ("" if s["log_complete"] else " (incomplete)")
        + (f"; sequence gaps {s['seq_gaps']}" if s["seq_gaps"] else ""),
    ]
    if s.get("png"):
        lines.append(f"  figure        {s['png']}")
    if s.get("interrupted"):
        lines.append("  interrupted   (Ctrl-C): the log holds the run up to the stop")
    return "\n".join(lines)


def plot_state_response(run, setup, path: Path) -> None:
    """|x_k|^2 of the run and the exact E|x_k|^2 on a log scale (the paper's Fig. 3)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from controller.design.second_moment import mean_square
    from sdnloop.log.contract import TOPIC_STATE

    states = sorted(run.records(TOPIC_STATE), key=lambda r: r.k)
    k = np.array([s.k for s in states])
    sq = np.array([float(np.dot(s.x, s.x)) for s in states])
    steps = int(k.max()) if k.size else 0
    theory = mean_square(setup.A_h, setup.B_h, setup.K, setup.p, setup.d, setup.x0, steps,
                         noise_std=setup.noise_std, p_model=setup.p_model)
    fig, ax = plt.subplots(figsize=(7, 4), dpi=120)
    ax.semilogy(np.arange(steps + 1), np.maximum(theory, 1e-300), color="C3", lw=2,
                label=r"theory $E|x_k|^2$ (exact second moment)")
    ax.semilogy(k, np.maximum(sq, 1e-300), ".", color="C0", ms=3, label=r"live run $|x_k|^2$")
    ax.set_xlabel("k (samples)")
    ax.set_ylabel(r"$|x_k|^2$")
    ax.set_title(f"state response: p = {setup.p:.4f}, p_max = {setup.p_max:.4f}, d = {setup.d}")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
