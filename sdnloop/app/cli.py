"""The ``sdnloop`` command line.

Each command lives in the module that owns its subject and exposes two functions,
``configure_<name>(parser)`` and ``run_<name>(args) -> Result``; this module only dispatches,
adds ``--json`` everywhere and turns user errors into one line and exit code 2.

Start-up: only the chosen command's module is imported, and command modules import the numerics
(scipy, the design core, the log reader) inside ``run_<name>``, so ``--help`` and the light commands
start in a few tenths of a second. No import is deferred to dodge a cycle: the layers are acyclic
(``lint-imports``).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from typing import TYPE_CHECKING

from sdnloop.collector import collector_paused
from sdnloop.errors import InputError, LogError, SdnloopError

if TYPE_CHECKING:  # sdnloop.result imports numpy, which must wait for one_blas_thread()
    from sdnloop.result import Result

#: The BLAS thread variables :func:`one_blas_thread` sets unless the user chose them.
BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def one_blas_thread() -> None:
    """One BLAS thread for this process and every service it starts, unless the user chose otherwise.

    The numerics are small dense matrices, for which a multi-threaded BLAS is ~100x slower (thread
    wake-ups per call). BLAS reads these variables once, when numpy is first imported, so this runs
    first in :func:`main`, before anything imports numpy; children (the services, sweep's demos,
    local Dask workers) inherit them. A program that imports sdnloop as a library keeps its own.
    """
    for var in BLAS_THREAD_VARS:
        os.environ.setdefault(var, "1")

# name -> (module, one-line help). Modules are imported only when their command runs.
COMMANDS: dict[str, tuple[str, str]] = {
    # design core (controller/)
    "design": ("sdnloop.app.design_command", "design the predictor-feedback controller and test stability"),
    "pmax": ("sdnloop.app.design_command", "maximum tolerable dropout rate for a plant, h and d"),
    "bounds": ("sdnloop.app.sampling_command", "sampling-period bounds, scalar plant, exponential delays"),
    "hset": ("sdnloop.app.sampling_command", "exact set of stabilizable sampling periods, any plant"),
    "robust": ("sdnloop.app.design_command", "certify a gain for every dropout rate in [0, p_hat]"),
    "paper": ("sdnloop.app.paper_command", "recompute every number of the paper's example and tables"),
    # live loop services
    "plant": ("sdnloop.app.service_commands", "run the plant and its sensor"),
    "controller": ("sdnloop.app.service_commands", "run the decision-maker: replicate u_k over m flows"),
    "pathsim": ("sdnloop.app.service_commands", "run the per-flow delay shapers"),
    "links": ("sdnloop.app.service_commands", "run the shared links of several loops (a shared scenario)"),
    "actuator": ("sdnloop.app.service_commands", "run the actuator: apply the first copy by the deadline"),
    "record": ("sdnloop.app.service_commands", "record every packet and state of a run to MCAP"),
    "router": ("sdnloop.app.service_commands", "run a Zenoh router for multi-host setups"),
    "keys": ("sdnloop.app.service_commands", "make, rotate or retire the services' signing keys"),
    "demo": ("sdnloop.app.demo", "start every service over Zenoh on loopback, run, summarise"),
    # offline
    "convert": ("sdnloop.log.convert", "cut a window out of a log, merge the logs of one run, or "
                "write one as a rosbag2 for ROS 2"),
    "check": ("sdnloop.check.command", "prove from a log that the loop kept the paper's rules"),
    "info": ("sdnloop.offline.info", "topics, counts, duration and scenario of a log"),
    "plot": ("sdnloop.offline.plot", "PNG figures of a log"),
    "recover": ("sdnloop.log.recover", "rescue the completed chunks of a broken log"),
    "replay": ("sdnloop.live.replay", "republish a log's records on their Zenoh keys"),
    "resim": ("sdnloop.offline.resim", "re-run a logged loop in virtual time with another d or K"),
    "simulate": ("sdnloop.offline.simulate", "Monte Carlo of the loop under a virtual clock"),
    "sweep": ("sdnloop.offline.sweep", "sweep h, d, m or delay parameters; CSV and stability map"),
}


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (no usage dump) and exit code 2."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser(selected: str | None = None) -> argparse.ArgumentParser:
    """The parser; only ``selected``'s module is imported to add its options (fast start-up)."""
    parser = _Parser(
        prog="sdnloop",
        description="Run, record and check networked control loops over multi-path networks.",
    )
    from sdnloop import __version__

    parser.add_argument("--version", action="version", version=f"sdnloop {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.add_argument("--json", action="store_true", help="print one JSON object and nothing else")
        p.set_defaults(_module=module)
        if name == selected:
            configure = _function(module, f"configure_{name}", optional=True)
            if configure is not None:
                configure(p)
    return parser


def _function(module: str, name: str, optional: bool = False):
    mod = importlib.import_module(module)
    fn = getattr(mod, name, None)
    if fn is None and not optional:
        raise AttributeError(f"{module} has no {name}")
    return fn



def main(argv: list[str] | None = None) -> int:
    one_blas_thread()  # before any command module imports numpy
    from sdnloop.result import to_json

    argv = sys.argv[1:] if argv is None else argv
    selected = next((a for a in argv if not a.startswith("-")), None)
    try:  # Ctrl-C while the command's modules are still loading is an interruption too, not a traceback
        with collector_paused():  # loading modules makes many objects and frees none
            parser = build_parser(selected if selected in COMMANDS else None)
            args = parser.parse_args(argv)
            if not args.command:
                parser.print_help()
                return 2
            run = _function(args._module, f"run_{args.command}")
    except KeyboardInterrupt:
        print(f"sdnloop {selected}: interrupted while starting" if selected else "sdnloop: interrupted",
              file=sys.stderr)
        return 130
    try:
        result: Result = run(args)
    except KeyboardInterrupt:
        print(f"sdnloop {args.command}: interrupted", file=sys.stderr)
        return 130
    except (InputError, LogError) as exc:
        print(f"sdnloop {args.command}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except SdnloopError as exc:
        print(f"sdnloop {args.command}: error: {_one_line(exc)}", file=sys.stderr)
        return 1
    if args.json:
        sys.stdout.write(to_json(result.payload) + "\n")
    elif result.text:
        sys.stdout.write(result.text.rstrip("\n") + "\n")
    sys.stdout.flush()
    return result.code


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


if __name__ == "__main__":
    sys.exit(main())
