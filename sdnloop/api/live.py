"""A live run from Python: :func:`run_live` runs the loop as ``sdnloop demo`` does (the plant, the
controller, the shapers, the actuator and the recorder, each its own process, over Zenoh on
loopback, in real time) and returns its log; given a shared scenario (``[[links]]`` and
``[[loops]]``), every loop of it and the links they share, as ``sdnloop demo --scenario SHARED.toml``
runs them, and a :class:`SharedRun` of the one log of every loop.

The services are processes whatever starts them, so the call starts the command itself, as a
child of this interpreter, waits for the run to end and reads the log it recorded; the command's
one-line error becomes the documented exception (exit 2: :class:`~sdnloop.errors.InputError`, else
:class:`~sdnloop.errors.SdnloopError`).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, overload

from sdnloop.api.loop import Loop
from sdnloop.errors import InputError, SdnloopError
from sdnloop.log.reader import RunLog, read_run
from sdnloop.scenario import scenario_toml
from sdnloop.shared_scenario import SharedScenario, is_shared_scenario, shared_scenario_toml

__all__ = ["SharedRun", "run_live"]

def command_error(stderr: str, code: int, call: str) -> SdnloopError:
    """A command's last line on stderr (``sdnloop CMD: error: ...``) as the error it stands for:
    exit 2 is bad input (:class:`InputError`), any other failure a :class:`SdnloopError` of ``call``."""
    lines = [line for line in stderr.splitlines() if line.strip()]
    last = lines[-1] if lines else f"exit {code}"
    message = last.split(": error: ", 1)[-1]
    return InputError(message) if code == 2 else SdnloopError(f"{call}: {message}")


@dataclass(frozen=True)
class SharedRun:
    """A live run of several loops over shared links: one log holding every loop.

    Attributes
    ----------
    path : Path
        The log (``sdnloop.read_log(path, loop=ID)`` reads one loop of it).
    loops : tuple of str
        The loop ids, in the scenario's order.
    summary : dict
        Everything ``sdnloop demo --scenario SHARED.toml --json`` prints: per loop its decisions,
        dropouts and network rate (beside the simulated range of one run's rate, with ``sim_runs``),
        the links' counts and every service's summary.
    """

    path: Path
    loops: tuple[str, ...]
    summary: dict[str, Any] = field(repr=False)

    def log(self, loop: str) -> RunLog:
        """The log of loop ``loop`` (a :class:`~sdnloop.log.RunLog`, judged by :func:`sdnloop.check_log`)."""
        if loop not in self.loops:
            raise InputError(f"loop: expected one of {', '.join(self.loops)}, got {loop!r}")
        return read_run(self.path, loop=loop)

    @property
    def network_rate(self) -> dict[str, float | None]:
        """Per loop, the fraction of its decisions the network dropped (None: none attributed)."""
        return {lp["loop"]: lp["network_rate"] for lp in self.summary["loops"]}


def _flag_values(steps: int | None, time_scale: float | None, seed: int | None) -> list[str]:
    argv: list[str] = []
    for flag, value in (("--steps", steps), ("--time-scale", time_scale), ("--seed", seed)):
        if value is not None:
            argv += [flag, repr(value)]
    return argv


def foxglove_endpoint(foxglove: int | str) -> str:
    """``foxglove=`` as the demo's ``--foxglove HOST:PORT`` (a bare port: on loopback)."""
    if isinstance(foxglove, bool) or not isinstance(foxglove, int | str):
        raise InputError(f"foxglove: expected a port or 'HOST:PORT', got {foxglove!r}")
    if isinstance(foxglove, int):
        if not 1 <= foxglove <= 65535:
            raise InputError(f"foxglove: expected a port 1-65535, got {foxglove}")
        return f"127.0.0.1:{foxglove}"
    return foxglove


def _run(argv: list[str]) -> str:
    done = subprocess.run([sys.executable, "-m", "sdnloop", "demo", *argv], capture_output=True, text=True,
                          check=False)
    if done.returncode != 0:
        raise command_error(done.stderr, done.returncode, "run_live")
    return done.stdout


@overload
def run_live(loop: Loop, steps: int | None = None, *, out: str | os.PathLike[str] | None = None,
             time_scale: float | None = None, seed: int | None = None, K: Any = None,
             design_p: float | None = None, keys: str | os.PathLike[str] | None = None,
             foxglove: int | str | None = None, ros2: bool | str = False,
             sim_runs: int = 0) -> RunLog: ...


@overload
def run_live(loop: SharedScenario | str | os.PathLike[str], steps: int | None = None, *,
             out: str | os.PathLike[str] | None = None, time_scale: float | None = None,
             seed: int | None = None, K: Any = None, design_p: float | None = None,
             keys: str | os.PathLike[str] | None = None, foxglove: int | str | None = None,
             ros2: bool | str = False, sim_runs: int = 0) -> SharedRun: ...


def run_live(loop: Loop | SharedScenario | str | os.PathLike[str], steps: int | None = None, *,
             out: str | os.PathLike[str] | None = None, time_scale: float | None = None,
             seed: int | None = None, K: Any = None, design_p: float | None = None,
             keys: str | os.PathLike[str] | None = None, foxglove: int | str | None = None,
             ros2: bool | str = False, sim_runs: int = 0) -> RunLog | SharedRun:
    """Run the loop live over Zenoh on loopback and return its log; the call returns when the run
    has ended (``steps`` periods at ``time_scale``, plus the services' start, about two seconds).

    Parameters
    ----------
    loop : Loop, path or SharedScenario
        The loop; or a shared scenario (``[[links]]`` and ``[[loops]]``, as ``examples/shared.toml``),
        its path or one read already (as :func:`sdnloop.simulate_shared` takes it): every loop of it
        over the links they share, one log.
    steps : int, optional
        Control periods to run (default the scenario's ``run.steps``).
    out : path, optional
        Where the log goes (default a new temporary directory's ``run.mcap``).
    time_scale : float, optional
        Wall seconds per model second (default the scenario's ``run.time_scale``).
    seed : int, optional
        Seed of the delays and the plant noise (default the scenario's ``run.seed``); of a shared
        scenario, its links' cross traffic (each loop's own seed is its entry's).
    K, design_p
        Another gain, or the dropout rate the gain is designed for (as :meth:`Loop.design`; one
        loop only).
    keys : path, optional
        A key directory (:func:`sdnloop.new_keys`) whose keys the services sign with, so that
        ``check_log(log, keyring=keys)`` proves who wrote each record (default: keys of this run
        alone; one loop only).
    foxglove : int or str, optional
        Serve every record live to Foxglove while the run lasts (``demo --foxglove``): a port on
        loopback, or ``"HOST:PORT"``; the ``live`` extra. A viewer connects while this call waits
        (call it from a thread of its own to watch from the same process); one loop only.
    ros2 : bool or str, default False
        The loop services also publish the loop as ROS 2 topics in rmw_zenoh's conventions
        (``demo --ros2``), connected to a Zenoh router of ROS 2: ``True`` for rmw_zenoh's default
        ``tcp/127.0.0.1:7447``, or its endpoint; the router must be up. One loop only.
    sim_runs : int, default 0
        With a shared scenario: simulated runs whose range of one run's rate each loop's live rate
        is set beside in :attr:`SharedRun.summary` (``demo --sim-runs``; 0: none).

    Returns
    -------
    RunLog or SharedRun
        The recorded run of a :class:`Loop` (:func:`sdnloop.check_log` judges it); of a shared
        scenario, a :class:`SharedRun` (``run.log(loop_id)`` is each loop's).

    Raises
    ------
    InputError
        A setting the command refuses (one line naming it), a scenario path of one loop (use
        :meth:`Loop.from_scenario`), or an option of one loop given a shared scenario.
    SdnloopError
        A service failed, or the run was interrupted.
    """
    work = Path(tempfile.mkdtemp(prefix="sdnloop-live-"))
    try:
        run = _run_live(loop, work, Path(out) if out is not None else work / "run.mcap", steps,
                        time_scale, seed, K, design_p, keys, foxglove, ros2, sim_runs)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    if out is not None:  # the folder held the scenario only; without out it holds the log too
        shutil.rmtree(work, ignore_errors=True)
    return run


def _run_live(loop: Loop | SharedScenario | str | os.PathLike[str], work: Path, log: Path, steps: int | None,
              time_scale: float | None, seed: int | None, K: Any, design_p: float | None,
              keys: str | os.PathLike[str] | None, foxglove: int | str | None, ros2: bool | str,
              sim_runs: int) -> RunLog | SharedRun:
    if isinstance(loop, SharedScenario):
        shared = work / "shared.toml"
        shared.write_text(shared_scenario_toml(loop), encoding="utf-8")
        loop = shared
    if not isinstance(loop, Loop):
        return _run_shared(Path(loop), log, steps, time_scale, seed, sim_runs,
                           {"K": K, "design_p": design_p, "keys": keys, "foxglove": foxglove,
                            "ros2": ros2 or None})
    scenario = work / "scenario.toml"
    scenario.write_text(scenario_toml(loop.scenario), encoding="utf-8")
    argv = ["--scenario", str(scenario), "--out", str(log), "--no-plot", "--json",
            *_flag_values(steps, time_scale, seed)]
    if design_p is not None:
        argv += ["--design-p", repr(design_p)]
    if K is not None:
        argv += ["--K", str(K)]
    if keys is not None:
        argv += ["--keys", str(keys)]
    if foxglove is not None:
        argv += ["--foxglove", foxglove_endpoint(foxglove)]
    if ros2 is not False:
        if not isinstance(ros2, bool | str) or ros2 == "":
            raise InputError(f"ros2: expected True or a router endpoint such as tcp/127.0.0.1:7447, "
                             f"got {ros2!r}")
        argv += ["--ros2"] if ros2 is True else ["--ros2", ros2]  # bare: the demo's default router
    _run(argv)
    return read_run(log)


def _run_shared(path: Path, log: Path, steps: int | None, time_scale: float | None, seed: int | None,
                sim_runs: int, one_loop: dict[str, Any]) -> SharedRun:
    """``sdnloop demo --scenario SHARED.toml``, its summary and its one log of every loop."""
    if not path.is_file():
        raise InputError(f"loop: expected a Loop or the path of a shared scenario file, got {str(path)!r}")
    if not is_shared_scenario(path):
        raise InputError(f"loop: {str(path)!r} is a scenario of one loop; pass "
                         "sdnloop.Loop.from_scenario(path), or a shared scenario ([[links]], [[loops]])")
    for name, value in one_loop.items():
        if value is not None:
            raise InputError(f"{name}: not for a shared scenario (set it in each loop's scenario)")
    if isinstance(sim_runs, bool) or not isinstance(sim_runs, int) or sim_runs < 0:
        raise InputError(f"sim_runs: expected a whole number >= 0, got {sim_runs!r}")
    summary = json.loads(_run(["--scenario", str(path), "--out", str(log), "--json",
                               "--sim-runs", str(sim_runs), *_flag_values(steps, time_scale, seed)]))
    return SharedRun(path=log, loops=tuple(lp["loop"] for lp in summary["loops"]), summary=summary)
