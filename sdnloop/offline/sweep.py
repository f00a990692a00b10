"""``sdnloop sweep``: theory against measurement over a grid of h, d, m, A or delay parameters.

At every grid point (grammar: :mod:`sdnloop.offline.sweep_grid`) the loop
``x_{k+1} = A_h x_k + gamma_{k-d} B_h u_{k-d}`` (Section III-A) is judged three ways:

- theory: Lemma 2 / Theorem 1, stabilizable iff ``p = prod_i (1 - F_i(dh)) < p_max``;
- exact: the mean-square radius of the closed loop with the gain actually used
  (:mod:`controller.design.second_moment`), < 1 iff ``E|x_k|^2 -> 0``;
- measured: a Monte Carlo of the loop (default, :mod:`sdnloop.offline.montecarlo`) or the live
  loop over Zenoh (``--live``: one ``sdnloop demo`` child per point, judged from its log).

The gain at a point is Lemma 1's for that point's ``p``; where no gain exists (``p >= p_max``), the
gain designed just inside the edge (``0.999 p_max``). ``--gain base`` uses the base scenario's gain
everywhere, as the paper's Fig. 3 does (the ``r = 0.5`` gain on the ``r = 0.2`` network).
Each point also has its quadratic cost ``J_N`` over its steps, exact and measured
(:mod:`sdnloop.offline.sweep_point`), so a sweep of one parameter shows ``J`` against ``d``, ``m``
or the delay law as JitterTime users plot cost against delay.
Points run where ``--workers`` / ``--scheduler`` say (:mod:`sdnloop.offline.backend`; live points
always here), each as its design, its batches of runs and its finish
(:mod:`sdnloop.offline.sweep_point`); each finished point is saved at once to ``points.jsonl``, so
``--resume`` skips them after an interruption. Every ``--param`` name is held against the scenario
and ``--out`` made (or found writable) before any point runs: bad input writes nothing. A sweep
whose every point fails exits 1. Writes ``sweep.csv`` (with the scenario and seed);
for a scalar plant with exponential flows and ``h`` swept against ``rbar`` (or ``A``),
``stability-map.png`` with Theorem 2's ``h_u``, ``h_l`` and the exact edge ``h_star``; for at most 8
points, ``mean-square.png`` with the Monte Carlo and exact ``E|x_k|^2`` curves (Fig. 3); for one
swept parameter, ``cost.png``: ``J_N / N`` exact and measured against it.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import json
import math
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from sdnloop.errors import InputError
from sdnloop.offline.backend import (
    SerialBackend,
    add_backend_options,
    backend_options,
    batch_runs_of,
    open_backend,
)
from sdnloop.offline.cost_interval import METHOD
from sdnloop.offline.progress import Progress
from sdnloop.offline.sweep_grid import SweepParam, check_names, grid, parse_param
from sdnloop.offline.sweep_point import (
    BaseGain,
    PointTask,
    PreparedPoint,
    batch_count,
    finish_point,
    point_batch,
    prepare_point,
)
from sdnloop.result import Result, jsonable
from sdnloop.scenario import Scenario, load_scenario
from sdnloop.strategy import add_strategy_flag, flag_strategy

CURVE_POINTS = 8  # at most this many points get their own E|x_k|^2 curve (the Fig. 3 figure)


def configure_sweep(parser) -> None:
    parser.add_argument("--scenario", required=True, metavar="FILE", help="base scenario TOML file")
    parser.add_argument("--param", action="append", default=[], metavar="NAME=VALUES",
                        help="a swept parameter: h=0.1:1.0:10, rbar=0.2,0.5, d=auto, flow1.rate=... "
                             "(repeat for a grid)")
    parser.add_argument("--steps", type=int, default=100, help="periods per run (default 100)")
    parser.add_argument("--runs", type=int, default=2000, help="Monte Carlo runs per point (default 2000)")
    parser.add_argument("--seed", type=int, default=1,
                        help="seed: batch j of point i's runs draws from "
                             "SeedSequence(seed, spawn_key=(i, j)), "
                             "its cost bootstrap and a live point from seed + i")
    parser.add_argument("--confidence", type=float, default=0.99,
                        help="confidence of the measured cost's interval (default 0.99)")
    parser.add_argument("--gain", choices=("design", "base"), default="design",
                        help="design: each point's own Lemma 1 gain (base gain where none exists); "
                             "base: the base scenario's gain everywhere (Fig. 3)")
    parser.add_argument("--live", action="store_true", help="measure with the live loop (sdnloop demo)")
    parser.add_argument("--time-scale", type=float, default=0.01, help="--live: wall s per model s")
    parser.add_argument("--out", default="sweep-out", metavar="DIR", help="output directory (sweep-out)")
    add_strategy_flag(parser)
    parser.add_argument("--quiet", action="store_true", help="no progress line")
    parser.add_argument("--progress", action="store_true",
                        help="progress lines (one every 10 %%) even when stderr is not a terminal")
    parser.add_argument("--resume", action="store_true",
                        help=f"keep the points OUT/{SAVED} saved by an interrupted run with the same "
                             "settings")
    add_backend_options(parser)


# --------------------------------------------------------------------------- driver

SAVED = "points.jsonl"  # every finished point, one JSON line each, as it finishes: what --resume reads


def _settings(args, scenario_text: str) -> dict[str, Any]:
    """What a point's numbers depend on: a saved point is reused only under the same settings."""
    return {"scenario_sha256": hashlib.sha256(scenario_text.encode()).hexdigest(), "param": list(args.param),
            "steps": args.steps, "runs": args.runs, "seed": args.seed, "confidence": args.confidence,
            "gain": args.gain, "live": args.live, "time_scale": args.time_scale,
            "batch_runs": batch_runs_of(args), "strategy": flag_strategy(args)}


def _saved_rows(path: Path, settings: dict[str, Any]) -> dict[int, dict]:
    """The rows saved by an earlier run with the same settings (``--resume``)."""
    if not path.exists():
        return {}
    lines = path.read_text(encoding="utf-8").splitlines()
    if not lines:  # killed before it wrote its first line: nothing saved
        return {}
    try:
        head = json.loads(lines[0])["settings"] if lines else None
    except (ValueError, KeyError, TypeError):
        head = None
    if head != settings:
        differ = sorted(k for k in settings if not isinstance(head, dict) or head.get(k) != settings[k])
        raise InputError(f"--resume: {path} was made with other settings (differ: {', '.join(differ)}); "
                         "rerun with the same ones, or without --resume")
    rows: dict[int, dict] = {}
    for line in lines[1:]:
        try:
            item = json.loads(line)
            rows[int(item["index"])] = item["row"]
        except (ValueError, KeyError, TypeError):
            continue  # a line cut by the interruption: that point is run again
    return rows


def _saved_line(index: int, row: dict) -> str:
    """A point's saved line. Plain JSON (``Infinity`` kept), not :func:`jsonable`: a resumed row must
    be the row a fresh run gives, an infinite bound included."""
    kept = {k: v for k, v in row.items() if not k.startswith("_")}
    return json.dumps({"index": index, "row": kept}, default=_plain) + "\n"


def _plain(value: Any) -> Any:
    if hasattr(value, "tolist"):  # numpy scalars and arrays
        return value.tolist()
    raise TypeError(f"not JSON: {type(value).__name__}")


def run_points(backend, tasks: list[PointTask], args, watch: _Watch | None = None
               ) -> Iterator[tuple[int, dict]]:
    """``(i, row of tasks[i])`` as points finish: each point's design, then its batches of runs on
    any worker, then its finish; ``watch`` (points run here) follows the stages of each."""
    if watch is None:
        return backend.run_chained(prepare_point, point_batch, finish_point, tasks, batch_count(args))
    return backend.run_chained(watch.prepare, watch.batch, watch.finish, tasks, batch_count(args))


@dataclass
class _Watch:
    """The progress line inside each point, when the points run here one after another: its runs as
    each batch ends, and its bootstrap named before it starts (it can take seconds, e.g. 5 s for
    200000 runs), so a long point does not leave the line still."""

    progress: Progress
    points: int  # finished points
    runs: int  # their runs, and the runs so far of the point under way
    fan: int  # batches per point

    def prepare(self, task: PointTask) -> PreparedPoint:
        # a live point's run happens in this stage (sdnloop.offline.sweep_point._live_point)
        doing = "design and live run" if task.args.live else "design and exact values"
        self.progress.update(self.points, self.runs, f"point {task.index + 1}: {doing}")
        return prepare_point(task)

    def batch(self, prepared: PreparedPoint, batch: int):
        result = point_batch(prepared, batch)
        if result is not None:
            self.runs += result.runs
            # after the last batch comes the bootstrap: named now, on the line a file gets at 100 %
            doing = "runs" if batch < self.fan - 1 else "bootstrap interval of its cost"
            self.progress.update(self.points, self.runs, f"point {prepared.index + 1}: {doing}")
        return result

    def finish(self, prepared: PreparedPoint, batches: list) -> dict:
        return finish_point(prepared, batches)

    def finished(self, points: int, runs: int) -> None:
        self.points, self.runs = points, runs
        self.progress.update(points, runs)


def _out_dir(text: str) -> Path:
    """``--out`` made, or found a writable directory; else bad input naming why (before any point)."""
    out = Path(text)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {text}: is a file; expected a directory (new, or an earlier sweep's)")
    above = out
    while not above.exists() and above != above.parent:
        above = above.parent
    if above != out and not above.is_dir():
        raise InputError(f"--out {text}: below the file {above}; expected a directory path")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"--out {text}: cannot create it in {above} ({exc.strerror or type(exc).__name__}); "
                         "expected a directory that can be written") from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise InputError(f"--out {text}: not writable; expected a directory that can be written")
    return out


def check_sizes(steps: int, runs: int, confidence: float) -> None:
    """A sweep's sizes: at least 2 steps and 2 runs a point, a confidence in (0, 1)."""
    if steps < 2 or runs < 2:
        raise InputError("--steps and --runs: expected whole numbers >= 2")
    if not 0 < confidence < 1:
        raise InputError(f"--confidence: expected a number in (0, 1), got {confidence}")


def point_tasks(base: Scenario, params: list[SweepParam], options) -> list[PointTask]:
    """Every point of the grid of ``params`` on ``base`` as a task (``options``: the parsed flags, or
    a namespace with the same names), each swept name first held against the scenario."""
    from controller.design.loop_design import design_loop

    points = grid(params)
    if len(points) > 100_000:
        raise InputError(f"--param: {len(points)} grid points is too many (at most 100000)")
    check_names(base, params)  # a misspelt name is bad input, not a failure of every point
    base_setup = design_loop(base)
    base_gain = BaseGain(base_setup.K, base_setup.p_model)
    return [PointTask(base, point, base_gain, options, i, len(points) <= CURVE_POINTS)
            for i, point in enumerate(points)]


def run_sweep(args) -> Result:
    if not args.param:
        raise InputError("--param: give at least one, e.g. --param h=0.1:1.0:10")
    base = load_scenario(args.scenario, {"strategy": flag_strategy(args)})
    params = [parse_param(p) for p in args.param]
    text = Path(args.scenario).read_text(encoding="utf-8")
    return sweep_grid(base, params, args, text, str(args.scenario), out=args.out, resume=args.resume,
                      quiet=args.quiet or args.json, lines=args.progress).result


@dataclass(frozen=True)
class GridSweep:
    """What :func:`sweep_grid` gives: each point's row (as measured, ``inf`` kept) and the command's
    result (its JSON and its text)."""

    rows: list[dict[str, Any]]
    result: Result


def sweep_grid(base: Scenario, params: list[SweepParam], options, scenario_text: str, scenario_name: str, *,
               out: str | os.PathLike[str] | None, resume: bool = False, quiet: bool = True,
               lines: bool = False, stages: bool = True) -> GridSweep:
    """Every point of the grid of ``params`` on ``base``: ``sdnloop sweep`` and :func:`sdnloop.sweep`.

    ``options`` holds the sizes, the gain and where the points run (the parsed flags, or a namespace
    with their names: ``param``, ``steps``, ``runs``, ``seed``, ``confidence``, ``gain``, ``live``,
    ``time_scale``, ``batch_runs``, ``workers``, ``scheduler``); the rest is checked here before any
    point runs. With ``out`` (a directory, made if need be), each finished point is saved to
    ``points.jsonl`` at once (``resume`` keeps those of an earlier run with the same settings), and
    the rows go to ``sweep.csv`` beside the figures that apply; without, nothing is written (a live
    sweep, whose points write their logs, needs ``out``). ``quiet`` and ``lines``: the progress line's
    (:class:`~sdnloop.offline.progress.Progress`); ``stages``: it also names each point's stages while
    the points run here (the command's line; a notebook's is redrawn once a point)."""
    check_sizes(options.steps, options.runs, options.confidence)
    backend_options(options)  # checked before anything is written
    if out is None and (options.live or resume):
        what = "a live sweep writes its points' logs" if options.live else "--resume reads the saved points"
        raise InputError(f"--out: {what} in a directory; give one")
    tasks = point_tasks(base, params, options)
    points = [t.point for t in tasks]
    out_dir = _out_dir(str(out)) if out is not None else None
    settings = _settings(options, scenario_text)
    saved_path = out_dir / SAVED if out_dir is not None else None
    rows_by_index = _saved_rows(saved_path, settings) if resume and saved_path is not None else {}
    rows_by_index = {i: r for i, r in rows_by_index.items() if i < len(points)}
    todo = [t for t in tasks if t.index not in rows_by_index]
    progress = Progress("sweep", len(points), len(points) * options.runs, quiet, lines=lines)
    # live points need this machine's clock (each is a demo child in real time): they stay here
    backend = SerialBackend() if options.live else open_backend(options)
    # points run here one after another: the line can follow each one's stages
    serial = stages and isinstance(backend, SerialBackend)
    watch = _Watch(progress, 0, 0, batch_count(options)) if serial else None
    t0 = time.monotonic()
    with backend, contextlib.ExitStack() as files:
        saved = None if saved_path is None else files.enter_context(_saved_file(saved_path, settings,
                                                                                 rows_by_index))
        if stages or rows_by_index:
            progress.update(len(rows_by_index), len(rows_by_index) * options.runs)
        for j, row in run_points(backend, todo, options, watch):
            index = todo[j].index
            rows_by_index[index] = row
            if saved is not None:
                saved.write(_saved_line(index, row))
                saved.flush()  # an interruption keeps every point finished so far
            if watch is not None:
                watch.finished(len(rows_by_index), len(rows_by_index) * options.runs)
            else:
                progress.update(len(rows_by_index), len(rows_by_index) * options.runs)
        where = backend.describe()
    rows = [rows_by_index[i] for i in range(len(points))]
    resumed = len(points) - len(todo)
    elapsed = time.monotonic() - t0
    names = [p.name for p in params]
    csv_path = None
    figures: dict[str, str] = {}
    if out_dir is not None:
        csv_path = out_dir / "sweep.csv"
        write_csv(csv_path, [{"scenario": scenario_name, "scenario_sha256": settings["scenario_sha256"], **r}
                             for r in rows])
        with progress.phase("figures"):  # matplotlib and the maps take seconds after the last point
            figures = _figures(rows, names, base, options, out_dir)
    judged = [r for r in rows if r.get("agree") is not None]
    agree = sum(1 for r in judged if r["agree"])
    payload = {"points": len(rows), "seconds": elapsed, "csv": None if csv_path is None else str(csv_path),
               "figures": figures, "saved": None if saved_path is None else str(saved_path),
               "resumed": resumed, "backend": where, "scenario": scenario_name,
               "scenario_sha256": settings["scenario_sha256"], "seed": options.seed,
               "seeds": "point i, batch j of runs: SeedSequence(seed, spawn_key=(i, j))",
               "agree": agree, "judged": len(judged), "cost_interval": {"method": METHOD,
                                                                       "confidence": options.confidence},
               "rows": [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows]}
    text = [f"swept {len(rows)} points in {elapsed:.1f} s ({'live loop' if options.live else 'simulation'})",
            f"measured verdict agrees with the exact mean-square verdict at {agree} of {len(judged)} "
            "conclusive points"]
    if csv_path is not None:
        text.append(f"CSV: {csv_path}")
    if resumed:
        text.append(f"{resumed} point(s) taken from {saved_path} (--resume)")
    text += cost_table(rows, names)
    text += [f"{name}: {path}" for name, path in figures.items()]
    errors = [r for r in rows if "error" in r]
    code = 0
    if errors and len(errors) == len(rows):
        # nothing was measured: not a success, though the rows (the reasons) are kept in the CSV
        text.append(f"every point failed ({len(errors)}), first: {errors[0]['error']}")
        payload["error"] = f"every point failed, first: {errors[0]['error']}"
        code = 1
    elif errors:
        text.append(f"{len(errors)} point(s) failed, first: {errors[0]['error']}")
    payload["failed"] = len(errors)
    return GridSweep(rows, Result(payload=jsonable(payload), text="\n".join(text), code=code))


@contextlib.contextmanager
def _saved_file(saved_path: Path, settings: dict[str, Any], kept: dict[int, dict]) -> Iterator[TextIO]:
    """``points.jsonl`` open to append each finished point, the settings and the ``kept`` points first.

    Written anew (a line cut by an interruption is not appended to), into a file of its own that
    replaces the old one only once complete: an interruption during the rewrite loses no point that
    was finished before."""
    from sdnloop.log.writer import temp_beside  # the log writer's module: not at --help's start-up

    partial = temp_beside(saved_path)
    with partial.open("w", encoding="utf-8") as fresh:
        fresh.write(json.dumps({"settings": settings}) + "\n")
        for index, row in sorted(kept.items()):
            fresh.write(_saved_line(index, row))
        fresh.flush()
        os.fsync(fresh.fileno())
    os.replace(partial, saved_path)
    with saved_path.open("a", encoding="utf-8") as saved:
        yield saved


def _figures(rows: list[dict], names: list[str], base, args, out: Path) -> dict[str, str]:
    """The sweep's PNGs that apply to it, by name."""
    from sdnloop.offline import sweep_plots

    figures = {}
    map_png = sweep_plots.stability_map(rows, names, base, out / "stability-map.png")
    if map_png:
        figures["stability_map"] = str(map_png)
    if len(rows) <= CURVE_POINTS and any("_curves" in r for r in rows):
        figures["mean_square"] = str(sweep_plots.mean_square_curves(rows, names, out / "mean-square.png"))
    cost_png = sweep_plots.cost_against(rows, names, args.confidence, out / "cost.png")
    if cost_png:
        figures["cost"] = str(cost_png)
    strategies_png = sweep_plots.strategy_costs(rows, names, args.confidence, out / "strategies.png")
    if strategies_png:
        figures["strategies"] = str(strategies_png)
    return figures


def cost_table(rows: list[dict], names: list[str], limit: int = 40) -> list[str]:
    """``J_N`` per point (exact; measured with its interval, ``?`` where not trusted), for at most
    ``limit`` points."""
    costed = [r for r in rows if r.get("J_exact") is not None]
    if not costed or len(rows) > limit:
        return []

    def fmt(v):
        return "inf" if v is None or not math.isfinite(v) else f"{v:.5g}"

    head = "  ".join(f"{n:>8}" for n in names)
    lines = ["", f"{head}  {'steps':>5}  {'E J_N exact':>12}  {'J_N/N':>9}  measured J_N [interval]"]
    for r in costed:
        vals = "  ".join(f"{r.get('param_' + n)!s:>8}" for n in names)
        measured = ""
        if r.get("J_mc") is not None:
            why = r.get("J_mc_untrusted_reason") or "see why"
            measured = (f"{fmt(r['J_mc'])} [{fmt(r['J_mc_lo'])}, {fmt(r['J_mc_hi'])}]"
                        + ("" if r["J_mc_trusted"] else f" ? (not trusted: {why})"))
        elif r.get("J_live") is not None:
            measured = f"{fmt(r['J_live'])} (one live run, J_{r['J_live_horizon']})"
        lines.append(f"{vals}  {r['steps']:>5}  {fmt(r['J_exact']):>12}  {fmt(r['J_exact_per_step']):>9}  "
                     f"{measured}")
    return lines


def write_csv(path: Path, rows: list[dict]) -> None:
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys and not k.startswith("_")]
    with path.open("w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        for r in rows:
            writer.writerow({k: r.get(k) for k in keys})
