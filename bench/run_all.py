"""Run every benchmark in ``bench/`` and write ``bench/results.json`` (``make bench``).

Convention: each ``bench/bench_<topic>.py`` defines ``main(argv: list[str] | None = None) -> dict``
that, called with no arguments, runs with its default settings and returns its figures as a JSON-able
dict (it may also print them). ``python -m bench.bench_<topic> [flags]`` runs one alone.

The results file holds, per benchmark, its figures (or the error that stopped it) and its wall time,
and a description of the machine they were measured on: figures from different machines are not
comparable, so the README's performance table must quote them together.

    python -m bench.run_all [--only load,zenoh] [--out FILE]

With ``--only`` the default file is ``bench/results-<topics>.json`` (``results-flood.json``), so a
partial run never overwrites the whole record in ``bench/results.json``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import importlib
import json
import math
import os
import platform
import subprocess
import sys
import time
import traceback
from importlib import metadata
from pathlib import Path
from typing import Any

BENCH_DIR = Path(__file__).resolve().parent
PACKAGES = ("sdnloop", "eclipse-zenoh", "numpy", "scipy", "pydantic", "mcap", "matplotlib", "cvxpy",
            "clarabel", "distributed")


def without_local_paths(text: str) -> str:
    """Error texts quote tracebacks; the results file is shared, so it names no local folders."""
    for folder, name in ((str(BENCH_DIR.parent), "<project>"), (sys.base_prefix, "<python>"),
                         (sys.prefix, "<venv>"), (os.path.expanduser("~"), "<home>")):
        if len(folder) > 1:
            text = text.replace(json.dumps(folder)[1:-1], name)
    return text


def discover() -> list[str]:
    """Module names of every ``bench/bench_*.py``, sorted."""
    return sorted(f"bench.{p.stem}" for p in BENCH_DIR.glob("bench_*.py"))


def machine() -> dict[str, Any]:
    """CPU model, cores, memory, OS, Python and package versions, date: what the figures depend on."""
    info: dict[str, Any] = {
        "date_utc": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "os": f"{platform.system()} {platform.release()}",
        "machine": platform.machine(),
        "cpu_model": _cpu_model(),
        "cpu_logical_cores": os.cpu_count(),
        "cpu_usable_cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "memory_total_bytes": _memory_total(),
        "python": f"{platform.python_implementation()} {platform.python_version()}",
        "packages": {},
        "git_commit": _git_commit(),
    }
    for name in PACKAGES:
        try:
            info["packages"][name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            info["packages"][name] = None
    return info


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _memory_total() -> int | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=BENCH_DIR, capture_output=True, text=True,
                             timeout=5, check=True)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def run_one(module: str) -> dict[str, Any]:
    """Import ``module`` and call its ``main()``; an exception is recorded, not raised."""
    started = time.perf_counter()
    saved_argv = sys.argv
    sys.argv = [module]  # a main() that parses sys.argv itself sees no flags: defaults
    try:
        mod = importlib.import_module(module)
        main = getattr(mod, "main", None)
        if main is None:
            raise AttributeError(f"{module} has no main()")
        figures = main()
        if not isinstance(figures, dict):
            raise TypeError(f"{module}.main() returned {type(figures).__name__}, expected a dict")
        entry: dict[str, Any] = {"ok": True, "figures": figures}
    except BaseException as exc:  # a benchmark's failure must not stop the others
        if isinstance(exc, KeyboardInterrupt):
            raise
        entry = {"ok": False, "error": f"{type(exc).__name__}: {exc}",
                 "traceback": traceback.format_exc(limit=5)}
    finally:
        sys.argv = saved_argv
    entry["wall_s"] = round(time.perf_counter() - started, 3)
    return entry


def jsonable(obj: Any) -> Any:
    """Plain JSON: numpy scalars/arrays to Python, non-finite floats to None."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple | set):
        return [jsonable(v) for v in obj]
    if hasattr(obj, "tolist") and callable(obj.tolist):  # numpy array or scalar
        return jsonable(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if obj is None or isinstance(obj, bool | int | float | str):
        return obj
    return str(obj)


def write_results(path: Path, results: dict[str, Any]) -> None:
    """``results`` as plain JSON naming no local folders, written whole or not at all (to a temporary
    name, then renamed: an interrupted run never leaves a half-written results file)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(without_local_paths(json.dumps(jsonable(results), indent=2, allow_nan=False)) + "\n")
    tmp.replace(path)


def write_one(path: Path, topic: str, figures: dict[str, Any], argv: list[str]) -> None:
    """One benchmark's figures run alone with ``argv``, with the machine, in the layout ``main``
    writes (so ``python -m bench.bench_<topic> ... --out FILE`` keeps its flags on record)."""
    write_results(path, {"machine": machine(),
                         "benchmarks": {topic: {"ok": True, "argv": argv, "figures": figures}}})


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(prog="python -m bench.run_all", description=__doc__.splitlines()[0])
    parser.add_argument("--only", default="", help="comma-separated topics (bench_<topic>) to run")
    parser.add_argument("--out", type=Path, default=None,
                        help="results file (default bench/results.json; with --only, "
                             "bench/results-TOPICS.json, so a partial run never overwrites the whole record)")
    args = parser.parse_args(argv)
    modules = discover()
    if args.only:
        topics = [t.strip().removeprefix("bench_") for t in args.only.split(",") if t.strip()]
        wanted = {f"bench.bench_{t}" for t in topics}
        unknown = wanted - set(modules)
        if unknown:
            parser.error(f"--only: no such benchmark {sorted(unknown)}; have {modules}")
        modules = [m for m in modules if m in wanted]
    if args.out is None:
        args.out = BENCH_DIR / ("results-" + "-".join(topics) + ".json" if args.only else "results.json")
    results: dict[str, Any] = {"machine": machine(), "benchmarks": {}}
    for module in modules:
        print(f"[bench] {module} ...", file=sys.stderr, flush=True)
        entry = run_one(module)
        status = "ok" if entry["ok"] else f"FAILED ({entry['error']})"
        print(f"[bench] {module}: {status} in {entry['wall_s']} s", file=sys.stderr, flush=True)
        results["benchmarks"][module.removeprefix("bench.")] = entry
    write_results(args.out, results)
    print(f"[bench] wrote {args.out}", file=sys.stderr)
    return results


if __name__ == "__main__":
    outcome = main(sys.argv[1:])
    sys.exit(0 if all(e["ok"] for e in outcome["benchmarks"].values()) else 1)
