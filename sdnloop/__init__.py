"""sdnloop: networked control loops over multi-path networks, on Zenoh.

The packages beside this one hold the three parts of the loop the paper describes
(Tan, Wong, Zhang, "Integrated Stabilization Policy over a Software Defined Network"):
``controller`` (design and the decision-maker), ``pathsim`` (the flows and their delays) and
``actuator`` (the application-time deadline). This package is both the ground they stand on and
the application on top of them; each layer imports only the layers below (``lint-imports``):

- :mod:`sdnloop.app`: the command line, its commands, the demo, the plant and recorder services;
- :mod:`sdnloop.offline`: the tools that read or make logs (plot, simulate, resim, sweep, info), and
  beside them :mod:`sdnloop.live` (the live view and ``replay``);
- :mod:`sdnloop.check`: the checks that judge a log, one module per rule group;
- ``controller``, ``pathsim``, ``actuator``: the three roles, independent of each other;
- the ground: :mod:`sdnloop.service` (the lifecycle every service shares), :mod:`sdnloop.session`,
  :mod:`sdnloop.log` (the MCAP contract), :mod:`sdnloop.wire` (every key and packet),
  :mod:`sdnloop.scenario`, and below them the clock, the delay laws, exact sampling, the plant,
  matrices and the errors.

The Python API (:mod:`sdnloop.api`) is here too, loaded on first use (``sdnloop.Loop``,
``sdnloop.simulate``, ...), so that importing a low module such as :mod:`sdnloop.errors` costs
nothing more::

    import sdnloop
    loop = sdnloop.Loop.from_scenario("examples/paper-stable.toml")
    design = loop.design()              # K, p, p_max, J
    sim = sdnloop.simulate(loop, runs=200, steps=50, seed=1)
    sim.to_pandas()

Importing the package changes nothing in the process (no environment variable, no thread setting):
the command line alone (:func:`sdnloop.app.cli.main`, which every service it starts also runs)
asks for one BLAS thread.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from sdnloop.errors import InputError, LogError, MissingDependency, SdnloopError
from sdnloop.version import __version__

if TYPE_CHECKING:
    from sdnloop.api import (
        Bounds,
        Conversion,
        Design,
        Exp,
        HSet,
        LogFigures,
        LogInfo,
        Loop,
        PaperCheck,
        PmaxResult,
        Recovery,
        Replay,
        Resim,
        RobustResult,
        RunLog,
        Service,
        SharedRun,
        SharedSimulation,
        Simulation,
        SweepResult,
        TopicInfo,
        TopicLog,
        Verdict,
        bounds,
        check_log,
        convert,
        hset,
        info,
        new_keys,
        paper,
        plot_log,
        pmax,
        read_log,
        recover,
        replay,
        resim,
        retire_key,
        robust,
        rotate_key,
        run_live,
        simulate,
        simulate_shared,
        start_service,
        sweep,
    )


__all__ = [
    "Bounds",
    "Conversion",
    "Design",
    "Exp",
    "HSet",
    "InputError",
    "LogError",
    "LogFigures",
    "LogInfo",
    "Loop",
    "MissingDependency",
    "PaperCheck",
    "PmaxResult",
    "Recovery",
    "Replay",
    "Resim",
    "RobustResult",
    "RunLog",
    "SdnloopError",
    "Service",
    "SharedRun",
    "SharedSimulation",
    "Simulation",
    "SweepResult",
    "TopicInfo",
    "TopicLog",
    "Verdict",
    "__version__",
    "bounds",
    "check_log",
    "convert",
    "hset",
    "info",
    "new_keys",
    "paper",
    "plot_log",
    "pmax",
    "read_log",
    "recover",
    "replay",
    "resim",
    "retire_key",
    "robust",
    "rotate_key",
    "run_live",
    "simulate",
    "simulate_shared",
    "start_service",
    "sweep",
]

#: The API's names (:mod:`sdnloop.api`), each loaded when first asked for: the rest are here already.
_API = frozenset(__all__) - {"InputError", "LogError", "MissingDependency", "SdnloopError", "__version__"}


def __getattr__(name: str) -> Any:
    """The API's names, on first use (PEP 562): ``import sdnloop`` alone imports no numerics.

    Loaded by name, not by an import statement: this package is no layer, and a low module that
    reads :data:`__version__` from it does not depend on the API above it (``lint-imports`` would
    otherwise draw that edge from every module through this one)."""
    if name in _API:
        return getattr(importlib.import_module("sdnloop.api"), name)
    raise AttributeError(f"module 'sdnloop' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *_API})
