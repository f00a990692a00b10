"""The Python API: what the command line does, as typed calls (re-exported by :mod:`sdnloop`).

- :class:`Loop` (from a scenario file or built in Python, a python-control ``StateSpace`` accepted)
  and :meth:`Loop.design`, a :class:`Design`;
- :func:`simulate` (a :class:`Simulation`) and :func:`sweep` (a :class:`SweepResult`: its live
  points, its cluster and its files too), each with ``.to_pandas()`` and ``.plot()``;
- :func:`simulate_shared` (a :class:`SharedSimulation`): several loops whose flows share links;
- :func:`run_live`: the loop live over Zenoh on loopback, as ``sdnloop demo`` runs it, its log back,
  signed with the keys of :func:`new_keys` if asked (:func:`rotate_key` and :func:`retire_key` roll a
  role over to a new key), served to Foxglove and published as ROS 2 topics if asked; of a shared
  scenario, a :class:`SharedRun` of every loop;
- :func:`start_service` (a :class:`Service`): one service of a run, started by hand;
- :func:`replay` (a :class:`Replay`): a log played again, driven by the handle's calls;
- :func:`read_log` (a :class:`~sdnloop.log.RunLog`, ``.to_pandas(topic)``) and :func:`check_log`
  (a :class:`~sdnloop.check.run.Verdict`);
- the theory: :func:`pmax`, :func:`robust`, :func:`hset` and :func:`bounds` (a :class:`Bounds`), and
  :func:`paper` (a :class:`PaperCheck`: the paper's numbers beside this code's);
- the log's tools, each the call its command makes: :func:`info` (a :class:`LogInfo`),
  :func:`plot_log` (a :class:`LogFigures`), :func:`recover` (a :class:`Recovery`), :func:`convert`
  (a :class:`Conversion`) and :func:`resim` (a :class:`Resim`).

Every error is an :class:`~sdnloop.errors.SdnloopError`: :class:`~sdnloop.errors.InputError` for
bad input, :class:`~sdnloop.errors.LogError` for a log that cannot be read,
:class:`~sdnloop.errors.MissingDependency` for an optional package not installed.

Each name is loaded from its module on first use (PEP 562), so that a command which needs one call
(``sdnloop bounds``: :func:`bounds`) imports that call's module, not the numerics of every other.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from sdnloop.api.live import SharedRun, run_live
    from sdnloop.api.logs import check_log, read_log
    from sdnloop.api.loop import Design, Exp, Loop
    from sdnloop.api.offline import Simulation, SweepResult, simulate, sweep
    from sdnloop.api.paper_check import PaperCheck, paper
    from sdnloop.api.replays import Replay, replay
    from sdnloop.api.services import Service, start_service
    from sdnloop.api.shared import SharedSimulation, simulate_shared
    from sdnloop.api.theory import Bounds, HSet, PmaxResult, RobustResult, bounds, hset, pmax, robust
    from sdnloop.check.run import Verdict
    from sdnloop.log.convert import Conversion, convert
    from sdnloop.log.reader import RunLog, TopicLog
    from sdnloop.log.recover import Recovery, recover
    from sdnloop.offline.info import LogInfo, TopicInfo, info
    from sdnloop.offline.plot import LogFigures, plot_log
    from sdnloop.offline.resim import Resim, resim
    from sdnloop.wire.keyfiles import new_keys, retire_key, rotate_key

__all__ = ["Bounds", "Conversion", "Design", "Exp", "HSet", "LogFigures", "LogInfo", "Loop", "PaperCheck",
           "PmaxResult", "Recovery", "Replay", "Resim", "RobustResult", "RunLog", "Service", "SharedRun",
           "SharedSimulation", "Simulation", "SweepResult", "TopicInfo", "TopicLog", "Verdict", "bounds",
           "check_log", "convert", "hset", "info", "new_keys", "paper", "plot_log", "pmax", "read_log",
           "recover", "replay", "resim", "retire_key", "robust", "rotate_key", "run_live", "simulate",
           "simulate_shared", "start_service", "sweep"]

#: Each module and the names of :data:`__all__` it defines.
_MODULES: dict[str, tuple[str, ...]] = {
    "sdnloop.api.live": ("SharedRun", "run_live"),
    "sdnloop.api.logs": ("check_log", "read_log"),
    "sdnloop.api.loop": ("Design", "Exp", "Loop"),
    "sdnloop.api.offline": ("Simulation", "SweepResult", "simulate", "sweep"),
    "sdnloop.api.paper_check": ("PaperCheck", "paper"),
    "sdnloop.api.replays": ("Replay", "replay"),
    "sdnloop.api.services": ("Service", "start_service"),
    "sdnloop.api.shared": ("SharedSimulation", "simulate_shared"),
    "sdnloop.api.theory": ("Bounds", "HSet", "PmaxResult", "RobustResult", "bounds", "hset", "pmax",
                          "robust"),
    "sdnloop.check.run": ("Verdict",),
    "sdnloop.log.convert": ("Conversion", "convert"),
    "sdnloop.log.reader": ("RunLog", "TopicLog"),
    "sdnloop.log.recover": ("Recovery", "recover"),
    "sdnloop.offline.info": ("LogInfo", "TopicInfo", "info"),
    "sdnloop.offline.plot": ("LogFigures", "plot_log"),
    "sdnloop.offline.resim": ("Resim", "resim"),
    "sdnloop.wire.keyfiles": ("new_keys", "retire_key", "rotate_key"),
}
_HOMES = {name: module for module, names in _MODULES.items() for name in names}


def __getattr__(name: str) -> Any:
    if name in _HOMES:
        value = getattr(importlib.import_module(_HOMES[name]), name)
        globals()[name] = value  # looked up once
        return value
    raise AttributeError(f"module 'sdnloop.api' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *_HOMES})
