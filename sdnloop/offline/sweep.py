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
Writes ``sweep.csv``; for a scalar plant with exponential flows and ``h`` swept against ``rbar`` (or
``A``), ``stability-map.png`` with Theorem 2's ``h_u``, ``h_l`` and the exact edge ``h_star``; for at
most 8 points, ``mean-square.png`` with the Monte Carlo and exact ``E|x_k|^2`` curves (Fig. 3).
"""

from __future__ import annotations

import csv
import math
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sdnloop.errors import InputError, SdnloopError
from sdnloop.offline.jsonable import jsonable
from sdnloop.offline.sweep_grid import apply_point, grid, parse_param
from sdnloop.result import Result
from sdnloop.scenario import Scenario, load_scenario

CURVE_POINTS = 8  # at most this many points get their own E|x_k|^2 curve (the Fig. 3 figure)
MAX_AUGMENTED = 16  # largest augmented state n + d q for the exact radius (an N^2 x N^2 eigenproblem)


def configure_sweep(parser) -> None:
    parser.add_argument("--scenario", required=True, metavar="FILE", help="base scenario TOML file")
    parser.add_argument("--param", action="append", default=[], metavar="NAME=VALUES",
                        help="a swept parameter: h=0.1:1.0:10, rbar=0.2,0.5, d=auto, flow1.rate=... "
                             "(repeat for a grid)")
    parser.add_argument("--steps", type=int, default=100, help="periods per run (default 100)")
    parser.add_argument("--runs", type=int, default=2000, help="Monte Carlo runs per point (default 2000)")
    parser.add_argument("--seed", type=int, default=1, help="seed (point i uses seed + i)")
    parser.add_argument("--gain", choices=("design", "base"), default="design",
                        help="design: each point's own Lemma 1 gain (base gain where none exists); "
                             "base: the base scenario's gain everywhere (Fig. 3)")
    parser.add_argument("--live", action="store_true", help="measure with the live loop (sdnloop demo)")
    parser.add_argument("--time-scale", type=float, default=0.01, help="--live: wall s per model s")
    parser.add_argument("--out", default="sweep-out", metavar="DIR", help="output directory (sweep-out)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


@dataclass
class BaseGain:
    K: np.ndarray | None
    p_model: float


# --------------------------------------------------------------------------- one point


def _exp_rbar(sc: Scenario) -> float | None:
    """Total rate when every flow is exponential without loss (H5), else None."""
    total = 0.0
    for dist in sc.distributions():
        if not dist.spec.startswith("exp:") or dist.loss > 0:
            return None
        total += float(dist.rate)
    return total


def auto_d(sc: Scenario, d_max: int = 200) -> tuple[int, str]:
    """The application time closest to Theorem 1's "there exists d" at this point.

    Stabilizable at some d: the d with the widest margin ``p_max - p`` (scalar exponential loops:
    ``controller.design.sampling_bounds.best_d``, a proven-finite search). Otherwise the d with the largest
    ratio ``p_max / p`` (the least unstabilizable), so the measurement is as fair as it can be.
    """
    from controller.design.dropout_limit import p_max
    from sdnloop.discretize import discretize
    from sdnloop.distributions import dropout_probability

    rbar = _exp_rbar(sc)
    scalar_exp = sc.n == 1 and sc.q == 1 and rbar is not None
    if scalar_exp:
        from controller.design.sampling_bounds import best_d

        best = best_d(float(sc.A[0][0]), rbar, sc.h)
        if best.d is not None:
            return best.d, "best_d (widest margin)"
    arr = sc.arrays()
    A_h, B_h = discretize(arr["A"], arr["B"], sc.h)
    if scalar_exp and A_h[0, 0] > 1:
        # log p = -rbar d h exactly (no 1 - F rounding); log p_max = -log(a^{2d} (a^2 - 1) + 1) from
        # Theorem 1's closed form, in the log domain so that large d cannot overflow
        a = float(A_h[0, 0])
        ds = np.arange(1, d_max + 1)
        log_pmax = -np.logaddexp(0.0, 2 * ds * math.log(a) + math.log(a * a - 1))
        scores = log_pmax + rbar * ds * sc.h
        return int(np.argmax(scores)) + 1, "not stabilizable: largest p_max/p"
    margins, ratios = [], []
    for d in range(1, d_max + 1):
        pm = p_max(A_h, B_h, d).p_max
        p = float(dropout_probability(sc.distributions(), d * sc.h))
        if p < 1e-12:  # 1 - F(t) has no digits left here: stop before trusting noise
            break
        margins.append(pm - p)
        ratios.append(math.log(pm) - math.log(p))
        if d > 8 and max(margins) > 0 and margins[-1] < max(margins) - 0.5:
            break
    if not margins:
        return 1, "no d with a measurable dropout rate"
    if max(margins) > 0:
        return int(np.argmax(margins)) + 1, f"widest margin over d = 1..{len(margins)}"
    return int(np.argmax(ratios)) + 1, f"not stabilizable: largest p_max/p over d = 1..{len(ratios)}"


def edge_gain(setup, Q, R) -> tuple[np.ndarray | None, float]:
    """Where no gain exists: Lemma 1's gain just inside the edge, at ``p = 0.999 p_max``.

    As ``p -> p_max`` this gain tends to the one with the smallest mean-square radius, so if even it
    diverges at the point's ``p``, no gain of the family would do better.
    """
    from controller.design.loop_design import gain_at

    for frac in (0.999, 0.99, 0.9):
        p_edge = frac * setup.p_max
        K = gain_at(setup.A_h, setup.B_h, Q, R, p_edge, setup.d)
        if K is not None:
            return K, p_edge
    return None, setup.p


def measured_verdict(ms: np.ndarray) -> str:
    """From the Monte Carlo mean of |x_k|^2 over the second half: stable, unstable or inconclusive.

    The Theil-Sen slope of ``log ms_k`` with its 99 % interval: below zero is stable, above unstable.
    A trend rather than a band comparison because |x_k|^2 is heavy tailed: the normal band of the
    mean is wide and lopsided at late k (see docs/paper-notes.md), while the trend stays clear.
    """
    from scipy import stats

    half = ms[ms.size // 2:]
    if not np.isfinite(half[-1]):
        return "unstable"  # overflowed
    ok = np.isfinite(half) & (half > 0)
    if ok.sum() < 5:
        return "inconclusive"
    _, _, lo, hi = stats.theilslopes(np.log(half[ok]), np.arange(half.size)[ok], alpha=0.99)
    if hi < 0:
        return "stable"
    if lo > 0:
        return "unstable"
    return "inconclusive"


def evaluate_point(base: Scenario, point: dict[str, Any], base_gain: BaseGain, args, index: int,
                   want_curve: bool = False) -> dict:
    from controller.design.loop_design import design_loop
    from controller.design.second_moment import mean_square
    from sdnloop.offline.montecarlo import simulate_batch

    sc = apply_point(base, point)
    d_note = ""
    if point.get("d") == "auto":
        d, d_note = auto_d(sc)
        sc = sc.model_copy(update={"d": d})
    setup = design_loop(sc)
    row: dict[str, Any] = {**{f"param_{k}": v for k, v in point.items()}, "h": sc.h, "d": setup.d, "m": sc.m,
                           "A": sc.A[0][0] if sc.n == 1 else None, "rbar": _exp_rbar(sc),
                           "p": setup.p, "p_max": setup.p_max,
                           "theory": "stabilizable" if setup.stabilizable else "not stabilizable"}
    if args.gain == "base":
        K, p_model, source = base_gain.K, base_gain.p_model, "base"
    elif setup.K is None:
        arr = sc.arrays()
        K, p_model = edge_gain(setup, arr["Q"], arr["R"])
        source = f"edge design at p={p_model:.4g}"
    else:
        K, p_model, source = setup.K, setup.p_model, "design"
    row["gain_source"] = source if K is not None else "none"
    if K is None:
        row.update(K=None, ms_radius=None, exact="no gain", measured="not run")
        return row
    steps = max(args.steps, 3 * setup.d + 20)  # several application times: past the open-loop start
    augmented = sc.n + setup.d * sc.q
    if augmented <= MAX_AUGMENTED:
        radius = setup.loop_radius(K, p_model)
        operator = "augmented state"
    elif p_model == setup.p:
        # matched predictor: the delay-free operator of the predictor state decides (Lemma 1's DLE);
        # its radius differs from the augmented one, its verdict (< 1) does not
        from controller.design.riccati import ms_radius

        radius = ms_radius(setup.A_h, setup.B_h, K, setup.p, setup.d)
        operator = "predictor state (delay-free)"
    else:
        radius, operator = None, "too large to compute"
    exact = None
    if augmented <= MAX_AUGMENTED or want_curve:
        exact = mean_square(setup.A_h, setup.B_h, K, setup.p, setup.d, setup.x0, steps, setup.noise_std,
                            p_model=p_model)
    row.update(K=float(np.atleast_2d(K)[0, 0]) if np.size(K) == 1 else np.atleast_2d(K).tolist(),
               ms_radius=radius, radius_operator=operator, steps=steps,
               exact="n/a" if radius is None else "stable" if radius < 1 else "unstable",
               ms_exact_final=None if exact is None else float(exact[-1]))
    if args.live:
        row.update(_live_point(sc, steps, args, index, K))
    else:
        res = simulate_batch(setup.A_h, setup.B_h, K, p_model, setup.d, setup.h, setup.dists, setup.x0,
                             steps, args.runs, np.random.default_rng(args.seed + index), setup.noise_std)
        row.update(dropout_rate=res.dropout_rate, ms_final=float(res.ms[-1]),
                   measured=measured_verdict(res.ms))
        if exact is not None:
            row["_curves"] = (res.ms, res.ms_lo, res.ms_hi, exact)
    row["agree"] = _agree(row)
    if d_note:
        row["d_choice"] = d_note
    return row


def _agree(row: dict) -> bool | None:
    """Does the measurement agree with the exact verdict for the gain used? None if inconclusive."""
    measured = row.get("measured")
    if measured not in ("stable", "unstable") or row.get("exact") not in ("stable", "unstable"):
        return None
    return measured == row["exact"]


# --------------------------------------------------------------------------- live points


def scenario_toml(sc: Scenario) -> str:
    """A scenario as TOML (numbers, lists, strings; [run] and [[flows]] tables)."""

    def val(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int | float):
            return repr(float(v)) if isinstance(v, float) else str(v)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        raise TypeError(f"cannot write {type(v).__name__} to TOML")

    raw = sc.model_dump(mode="json")

    def is_tables(v) -> bool:
        return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)

    # plain keys first (TOML puts every key after a [table] header into that table)
    lines = [f"{k} = {val(v)}" for k, v in raw.items()
             if v is not None and not isinstance(v, dict) and not is_tables(v)]
    for k, v in raw.items():
        if isinstance(v, dict):
            lines.append(f"[{k}]")
            lines += [f"{kk} = {val(vv)}" for kk, vv in v.items() if vv is not None]
        elif is_tables(v):
            for item in v:
                lines.append(f"[[{k}]]")
                lines += [f"{kk} = {val(vv)}" for kk, vv in item.items() if vv is not None]
    return "\n".join(lines) + "\n"


def _live_point(sc: Scenario, steps: int, args, index: int, K) -> dict[str, Any]:
    """One ``sdnloop demo`` child on this point's scenario and gain; the verdicts come from its log."""
    import json

    from sdnloop.log.reader import read_run
    from sdnloop.offline.check import check_run

    out_dir = Path(args.out)
    with tempfile.TemporaryDirectory() as tmp:
        scen = Path(tmp) / "point.toml"
        scen.write_text(scenario_toml(sc), encoding="utf-8")
        log = out_dir / f"point-{index:04d}.mcap"
        cmd = [sys.executable, "-m", "sdnloop", "demo", "--scenario", str(scen), "--steps", str(steps),
               "--time-scale", repr(args.time_scale), "--seed", str(args.seed + index), "--out", str(log),
               "--K", json.dumps(np.atleast_2d(K).tolist()), "--no-plot"]
        budget = 60.0 + 3 * steps * sc.h * args.time_scale
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=budget)
        except subprocess.TimeoutExpired:
            return {"measured": "live run timed out", "log": str(log)}
        if not log.exists():
            tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
            return {"measured": f"live run failed: {tail[0][:200]}", "log": str(log)}
        checks = {c.name: c for c in check_run(read_run(log))}
    observed = checks["stability"].extra["observed"]
    return {"measured": {"decaying": "stable", "growing": "unstable"}.get(observed, "inconclusive"),
            "dropout_rate": checks["dropout_rate"].extra.get("rate"),
            "check_ok": all(c.ok for c in checks.values()),
            "checks_failed": " ".join(n for n, c in checks.items() if not c.ok),
            "log": str(log)}


# --------------------------------------------------------------------------- driver


class Progress:
    """A plain-text progress bar on stderr (redrawn in place on a terminal, else every 10 %)."""

    def __init__(self, total: int, quiet: bool) -> None:
        self.total, self.quiet = total, quiet
        self.t0 = time.monotonic()
        self.tty = sys.stderr.isatty()
        self.last_decile = -1

    def update(self, done: int) -> None:
        if self.quiet:
            return
        frac = done / self.total if self.total else 1.0
        bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
        msg = f"sweep [{bar}] {done}/{self.total} points, {time.monotonic() - self.t0:.1f} s"
        if self.tty:
            sys.stderr.write("\r" + msg + ("\n" if done == self.total else ""))
        elif int(10 * frac) > self.last_decile:
            self.last_decile = int(10 * frac)
            sys.stderr.write(msg + "\n")
        sys.stderr.flush()


def run_sweep(args) -> Result:
    if not args.param:
        raise InputError("--param: give at least one, e.g. --param h=0.1:1.0:10")
    if args.steps < 2 or args.runs < 2:
        raise InputError("--steps and --runs: expected whole numbers >= 2")
    base = load_scenario(args.scenario)
    params = [parse_param(p) for p in args.param]
    points = grid(params)
    if len(points) > 100_000:
        raise InputError(f"--param: {len(points)} grid points is too many (at most 100000)")
    from controller.design.loop_design import design_loop

    base_setup = design_loop(base)
    base_gain = BaseGain(base_setup.K, base_setup.p_model)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    progress = Progress(len(points), args.quiet or args.json)
    rows = []
    t0 = time.monotonic()
    for i, point in enumerate(points):
        try:
            rows.append(evaluate_point(base, point, base_gain, args, i, len(points) <= CURVE_POINTS))
        except SdnloopError as exc:
            rows.append({**{f"param_{k}": v for k, v in point.items()}, "error": " ".join(str(exc).split())})
        progress.update(i + 1)
    elapsed = time.monotonic() - t0
    csv_path = out / "sweep.csv"
    write_csv(csv_path, rows)
    figures = {}
    from sdnloop.offline import sweep_plots

    names = [p.name for p in params]
    map_png = sweep_plots.stability_map(rows, names, base, out / "stability-map.png")
    if map_png:
        figures["stability_map"] = str(map_png)
    if len(rows) <= CURVE_POINTS and any("_curves" in r for r in rows):
        figures["mean_square"] = str(sweep_plots.mean_square_curves(rows, names, out / "mean-square.png"))
    judged = [r for r in rows if r.get("agree") is not None]
    agree = sum(1 for r in judged if r["agree"])
    payload = {"points": len(rows), "seconds": elapsed, "csv": str(csv_path), "figures": figures,
               "agree": agree, "judged": len(judged),
               "rows": [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows]}
    text = [f"swept {len(rows)} points in {elapsed:.1f} s ({'live loop' if args.live else 'simulation'})",
            f"measured verdict agrees with the exact mean-square verdict at {agree} of {len(judged)} "
            "conclusive points", f"CSV: {csv_path}"]
    text += [f"{name}: {path}" for name, path in figures.items()]
    errors = [r for r in rows if "error" in r]
    if errors:
        text.append(f"{len(errors)} point(s) failed, first: {errors[0]['error']}")
    return Result(payload=jsonable(payload), text="\n".join(text))


def write_csv(path: Path, rows: list[dict]) -> None:
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys and not k.startswith("_")]
    with path.open("w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        for r in rows:
            writer.writerow({k: r.get(k) for k in keys})
