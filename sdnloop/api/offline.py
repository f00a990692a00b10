"""Monte Carlo and sweeps from Python: :func:`simulate` and :func:`sweep` run what ``sdnloop simulate``
and ``sdnloop sweep`` run (:mod:`sdnloop.offline.simulate`; :func:`sdnloop.offline.sweep.sweep_grid`,
the command's own call, with its cluster, its live points and its files), and return typed results
with ``.to_pandas()`` and ``.plot()`` (pandas and matplotlib are imported only there).
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from controller.design.loop_design import design_loop
from sdnloop.api.loop import Loop
from sdnloop.errors import InputError, require
from sdnloop.offline.backend import SerialBackend, backend_options, batch_runs_of, open_backend
from sdnloop.offline.progress import Progress
from sdnloop.offline.simulate import simulate_design, simulate_rare
from sdnloop.offline.sweep import sweep_grid
from sdnloop.offline.sweep_grid import parse_param
from sdnloop.scenario import scenario_toml

__all__ = ["Simulation", "SweepResult", "simulate", "sweep"]


def _curve(values: list[float | None] | None) -> np.ndarray:
    """A curve of the summary (null: diverged) as floats, ``inf`` where it diverged."""
    return np.array([np.inf if v is None else v for v in values or []], dtype=float)


@dataclass(frozen=True)
class Simulation:
    """A Monte Carlo of ``E|x_k|^2`` beside its exact value, and the cost ``J_N``.

    Attributes
    ----------
    ms, ms_lo, ms_hi : ndarray
        The runs' mean of ``|x_k|^2``, ``k = 0..steps``, and its band (``inf`` where it diverged);
        with ``engine="importance"``, the weighted estimate and its interval.
    ms_exact : ndarray
        The exact ``E|x_k|^2`` (the second-moment recursion).
    dropout_rate : float or None
        The fraction of commands that missed their deadline over all runs (None for importance
        sampling, whose runs draw their dropouts from the proposal, not the network).
    summary : dict
        Everything ``sdnloop simulate --json`` prints (the cost, the band's trust, the gain; for
        importance sampling, ``importance`` and ``tails``).
    """

    ms: np.ndarray
    ms_lo: np.ndarray
    ms_hi: np.ndarray
    ms_exact: np.ndarray
    dropout_rate: float | None
    summary: dict[str, Any] = field(repr=False)

    @property
    def runs(self) -> int:
        """The number of runs."""
        return int(self.summary["runs"])

    @property
    def steps(self) -> int:
        """Periods per run."""
        return int(self.summary["steps"])

    @property
    def J(self) -> float | None:
        """The runs' mean cost ``J_N`` (None when not measured, or importance-sampled)."""
        measured = self.summary.get("cost", {}).get("measured")
        return None if measured is None else measured["mean"]

    @property
    def J_exact(self) -> float | None:
        """The exact ``E J_N`` (None for importance sampling, which estimates ``E|x_k|^2`` only)."""
        return self.summary["cost"]["exact"]["J"] if "cost" in self.summary else None

    @property
    def tails(self) -> dict[float, dict[str, Any]]:
        """``P(|x_k| > c)`` per threshold ``c`` of ``tails=`` (importance sampling): ``mean``, ``lo``,
        ``hi``, ``trusted`` per ``k``, and the estimator's diagnostics."""
        return {t["c"]: {k: v for k, v in t.items() if k != "c"} for t in self.summary.get("tails", [])}

    def to_pandas(self):  # -> pandas.DataFrame
        """One row per ``k``: ``ms``, ``ms_lo``, ``ms_hi``, ``ms_exact``, ``band_trusted``; importance
        sampling adds the effective sample size ``ess`` and ``P(|x_k| > c)`` as ``tail_c``."""
        pd = require("pandas", "pandas", "to_pandas")
        columns: dict[str, Any] = {"ms": self.ms, "ms_lo": self.ms_lo, "ms_hi": self.ms_hi,
                                   "ms_exact": self.ms_exact, "band_trusted": self.summary["band_trusted"]}
        if "importance" in self.summary:
            columns["ess"] = _curve(self.summary["importance"]["ess"])
        for c, tail in self.tails.items():
            columns[f"tail_{c:g}"] = _curve(tail["mean"])
        return pd.DataFrame(columns, index=pd.RangeIndex(len(self.ms), name="k"))

    def plot(self, ax: Any = None):  # -> matplotlib.axes.Axes
        """``E|x_k|^2`` exact and measured with its band, on ``ax`` (default a new figure's)."""
        plt = require("matplotlib.pyplot", "plot", "plot")
        if ax is None:
            ax = plt.figure().add_subplot()
        k = np.arange(len(self.ms))
        ax.fill_between(k, self.ms_lo, self.ms_hi, alpha=0.3, label=f"{self.summary['confidence']:.0%} band")
        ax.plot(k, self.ms, label=f"Monte Carlo, {self.runs} runs")
        ax.plot(k, self.ms_exact, "k--", label="exact")
        ax.set_xlabel("k")
        ax.set_ylabel("E|x_k|^2")
        ax.set_yscale("log")
        ax.legend()
        return ax


def simulate(loop: Loop, runs: int = 1000, steps: int | None = None, seed: int | None = None, *,
             engine: str = "vectorized", confidence: float = 0.99, K: Any = None,
             design_p: float | None = None, out: str | Path | None = None, tails: Iterable[float] = (),
             workers: int | None = None, scheduler: str | None = None, batch_runs: int | None = None,
             progress: bool = False) -> Simulation:
    """A Monte Carlo of the loop: ``runs`` independent runs of ``steps`` periods.

    Parameters
    ----------
    loop : Loop
    runs : int, default 1000
    steps : int, optional
        Periods per run (default the scenario's ``run.steps``).
    seed : int, optional
        Seed of the runs (default the scenario's ``run.seed``); the same seed gives the same result.
    engine : {"vectorized", "cores", "importance"}
        All runs at once in numpy, the live loop's own cores under a virtual clock, or importance
        sampling of the dropouts (``simulate --importance``: late ``k`` and rare tails; the zero
        strategy and i.i.d. flows only).
    confidence : float, default 0.99
        Of the band and of the cost's interval.
    K, design_p
        Another gain, or the dropout rate the gain is designed for (:meth:`Loop.design`).
    out : path, optional
        With ``engine="cores"``: write run 1 as an MCAP run log (what :func:`read_log` reads).
    tails : iterable of float
        With ``engine="importance"``: also ``P(|x_k| > c)`` at every ``k`` for each ``c``
        (:attr:`Simulation.tails`).
    workers, scheduler
        Run the batches of runs on a local Dask cluster of ``workers`` processes, or on the cluster
        of the scheduler at ``"tcp://HOST:PORT"`` (``--workers``, ``--scheduler``; the ``dask``
        extra); default here. The cores engine runs here only.
    batch_runs : int, optional
        Runs per task (default 4000): a seed's numbers depend on it, not on the workers.
    progress : bool, default False
        A progress line on stderr (redrawn on a terminal, else every 10 %), as the command shows.

    Returns
    -------
    Simulation

    Raises
    ------
    InputError
        A bad size, or a loop with no gain (not stabilizable, and no ``K`` or ``design_p``); for
        importance sampling, another strategy than zero or correlated flows; a bad cluster option.
    MissingDependency
        ``workers`` or ``scheduler`` without the ``dask`` extra.
    """
    if out is not None and engine != "cores":
        raise InputError("out: a run log is written by the cores engine; add engine='cores'")
    thresholds = list(tails)
    if thresholds and engine != "importance":
        raise InputError("tails: tail probabilities come from the importance sampler; "
                         "add engine='importance'")
    sc = loop.scenario
    setup = design_loop(sc, K=K, design_p=design_p)
    steps = sc.run.steps if steps is None else steps
    seed = sc.run.seed if seed is None else seed
    line = Progress("simulate", 1, runs, not progress, lines=True)
    if engine == "importance":  # checked before a cluster starts
        if setup.strategy.name != "zero":
            raise InputError(f"engine: the importance sampler's tilt is built for the zero strategy (the "
                             f"paper's), not {setup.strategy}; use engine='vectorized'")
        if not all(getattr(pr, "iid", True) for pr in setup.processes):
            raise InputError("engine: the flows' dropouts are correlated or bursty; the importance sampler's "
                             "likelihood ratio is that of i.i.d. dropouts (use engine='vectorized')")
    cluster = SimpleNamespace(workers=workers, scheduler=scheduler, batch_runs=batch_runs)
    backend_options(cluster)  # checked before anything runs
    if engine == "cores" and (workers is not None or scheduler is not None):
        raise InputError("workers/scheduler: the cores engine runs here; drop them or use "
                         "engine='vectorized'")
    with open_backend(cluster) as backend:
        if engine == "importance":
            summary = simulate_rare(setup, runs, steps, seed, confidence=confidence, tails=thresholds,
                                    backend=backend, batch_runs=batch_runs_of(cluster), progress=line)
        else:
            summary = simulate_design(setup, runs, steps, seed, confidence=confidence, engine=engine, out=out,
                                      backend=backend, batch_runs=batch_runs_of(cluster), progress=line)
        summary["backend"] = backend.describe() if engine != "cores" else SerialBackend().describe()
    return Simulation(ms=_curve(summary["ms"]), ms_lo=np.array([-np.inf if v is None else v
                                                               for v in summary["ms_lo"]], dtype=float),
                      ms_hi=_curve(summary["ms_hi"]), ms_exact=_curve(summary["ms_exact"]),
                      dropout_rate=summary.get("dropout_rate"), summary=summary)


@dataclass(frozen=True)
class SweepResult:
    """One row per point (each swept value in its column ``param_NAME``): theory (``p``, ``p_max``),
    the exact mean-square radius with the gain used, the Monte Carlo's verdict and the cost ``J_N``,
    exact and measured (the columns of ``sdnloop sweep``'s ``sweep.csv``).

    Attributes
    ----------
    param : str
        The first swept name (``h``, ``d``, ``m``, ``rbar``, ``strategy``, ``flow1.rate``, ``A``, ...):
        the x axis of :meth:`plot`.
    rows : list of dict
    params : tuple of str
        Every swept name, in the order of the grid (the first is ``param``).
    csv : Path or None
        With ``out``: the ``sweep.csv`` written.
    figures : dict of str to Path
        With ``out``: the PNGs that apply, by name (``stability_map``, ``mean_square``, ``cost``,
        ``strategies``).
    summary : dict
        Everything ``sdnloop sweep --json`` prints (the points' agreement, the backend, what
        ``resume`` kept, ``failed``).
    """

    param: str
    rows: list[dict[str, Any]] = field(repr=False)
    params: tuple[str, ...] = ()
    csv: Path | None = None
    figures: dict[str, Path] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict, repr=False)

    def to_pandas(self):  # -> pandas.DataFrame
        """The rows as a DataFrame (one per point, in the order swept)."""
        pd = require("pandas", "pandas", "to_pandas")
        return pd.DataFrame.from_records(self.rows)

    def column(self, name: str) -> np.ndarray:
        """Column ``name`` of every row as floats (NaN where a point has none)."""
        values = [r.get(name) for r in self.rows]
        return np.array([np.nan if v is None else v for v in values], dtype=float)

    def plot(self, y: str = "J_exact", ax: Any = None):  # -> matplotlib.axes.Axes
        """Column ``y`` (default the exact cost) against the first swept parameter, one line per
        value of the others; the measured cost beside the exact one when ``y`` is ``J_exact``."""
        plt = require("matplotlib.pyplot", "plot", "plot")
        if ax is None:
            ax = plt.figure().add_subplot()
        others = [p for p in self.params if p != self.param]
        lines: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
        for row in self.rows:
            lines.setdefault(tuple(row.get(f"param_{p}") for p in others), []).append(row)
        for key, rows in lines.items():
            part = SweepResult(self.param, rows)
            name = ", ".join(f"{p}={v}" for p, v in zip(others, key, strict=True))
            x = [r.get(f"param_{self.param}") for r in rows]  # a strategy's name is a category
            ax.plot(x, part.column(y), "o-", label=f"{y} {name}".rstrip())
            if y == "J_exact" and any("J_mc" in r for r in rows):
                ax.plot(x, part.column("J_mc"), "s--", label=f"J_mc (Monte Carlo) {name}".rstrip())
        ax.set_xlabel(self.param)
        ax.set_ylabel(y)
        ax.legend()
        return ax


def sweep(loop: Loop, param: str | Mapping[str, Any], values: Iterable[Any] | str | None = None, *,
          runs: int = 200, steps: int = 100, seed: int = 1, confidence: float = 0.99, gain: str = "design",
          live: bool = False, time_scale: float = 0.01, workers: int | None = None,
          scheduler: str | None = None, batch_runs: int | None = None,
          out: str | os.PathLike[str] | None = None, resume: bool = False,
          progress: bool = False) -> SweepResult:
    """Theory against measurement at each value of one parameter, or at each point of a grid of
    several: ``sdnloop sweep --param ... --param ...``, the same call.

    Parameters
    ----------
    loop : Loop
        The base loop.
    param : str or mapping
        A name ``sdnloop sweep`` sweeps: ``h``, ``d``, ``m``, ``rbar``, ``strategy``, ``flow1.rate``,
        ``A``, ...; or a mapping of several such names to their values, whose grid is swept (the
        first name varies slowest, as the command's first ``--param``).
    values : iterable or str, optional
        The values of ``param``, in order (not with a mapping); a string is the command's form,
        ``"0.1:2:5"`` (5 points from 0.1 to 2) or ``"zero,hold,ppc:H=3"``.
    runs, steps, seed, confidence
        Monte Carlo runs per point, periods per run, the seed (point ``i``'s runs draw from
        ``SeedSequence(seed, spawn_key=(i, j))``), the confidence of the cost's interval.
    gain : {"design", "base"}
        Each point's own Lemma 1 gain, or the base loop's everywhere (the paper's Fig. 3).
    live : bool, default False
        Measure each point with the live loop instead (``sweep --live``): one ``sdnloop demo`` per
        point, in real time at ``time_scale``, its log ``out/point-NNNN.mcap``; needs ``out``.
    time_scale : float, default 0.01
        With ``live``: wall seconds per model second.
    workers, scheduler
        Run the points' batches on a local Dask cluster of ``workers`` processes, or on the cluster
        of the scheduler at ``"tcp://HOST:PORT"`` (``--workers``, ``--scheduler``; the ``dask``
        extra); default here, one after another. Live points always run here.
    batch_runs : int, optional
        Runs per task (default 4000): a seed's numbers depend on it, not on the workers.
    out : path, optional
        A directory (made if need be) for what the command writes: ``sweep.csv``, the figures that
        apply (:attr:`SweepResult.figures`) and ``points.jsonl``, each point saved as it finishes;
        default nothing written.
    resume : bool, default False
        Keep the points ``out/points.jsonl`` holds from an interrupted sweep of the same settings
        (``--resume``); needs ``out``.
    progress : bool, default False
        A progress line on stderr, points and runs done, as the command shows.

    Returns
    -------
    SweepResult

    Raises
    ------
    InputError
        A name ``sweep`` does not know, a value it refuses, no values, a bad size or cluster
        option, an ``out`` that cannot be written, or ``resume`` of other settings.
    MissingDependency
        ``workers`` or ``scheduler`` without the ``dask`` extra.
    """
    if isinstance(param, Mapping):
        if values is not None:
            raise InputError("values: with a mapping of parameters, give each one's values in it")
        grid = dict(param)
    else:
        grid = {param: values}
    if not grid:
        raise InputError("param: expected at least one parameter to sweep")
    specs = []
    for name, vals in grid.items():
        spec = vals if isinstance(vals, str) else ",".join(str(v) for v in (vals if vals is not None else ()))
        if not spec:
            raise InputError(f"values: expected at least one value of {name}")
        specs.append(f"{name}={spec}")
    params = [parse_param(spec) for spec in specs]
    if gain not in ("design", "base"):
        raise InputError(f"gain: expected 'design' or 'base', got {gain!r}")
    if not time_scale > 0:
        raise InputError(f"time_scale: expected wall seconds per model second > 0, got {time_scale!r}")
    options = SimpleNamespace(param=specs, runs=runs, steps=steps, seed=seed, confidence=confidence,
                              gain=gain, live=live, time_scale=time_scale, batch_runs=batch_runs,
                              workers=workers, scheduler=scheduler, strategy=None,
                              out=None if out is None else str(out))
    done = sweep_grid(loop.scenario, params, options, scenario_toml(loop.scenario), "the loop given",
                      out=out, resume=resume, quiet=not progress, lines=True, stages=False)
    summary = done.result.payload
    rows = [{k: v for k, v in row.items() if not k.startswith("_")} for row in done.rows]
    return SweepResult(params[0].name, rows, tuple(p.name for p in params),
                       csv=None if summary["csv"] is None else Path(summary["csv"]),
                       figures={name: Path(path) for name, path in summary["figures"].items()},
                       summary=summary)
