"""The dispatcher: one-line errors with exit code 2, JSON output that is always valid JSON."""

import functools
import json
import math

from helpers import sdnloop

from sdnloop.app.cli import COMMANDS
from sdnloop.result import finite as _finite

_run = functools.partial(sdnloop, timeout=60)


def test_every_command_module_defines_its_run_function():
    import importlib

    for name, (module, _help) in COMMANDS.items():
        assert callable(getattr(importlib.import_module(module), f"run_{name}")), name


def test_a_bad_flag_is_one_line_and_exit_2():
    proc = _run("design", "--no-such-flag")
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1
    assert "--no-such-flag" in proc.stderr


def test_non_finite_figures_become_null_in_json():
    cleaned = _finite({"median": math.nan, "p99": [1.0, math.inf], "nested": {"x": -math.inf, "k": 3}})
    assert cleaned == {"median": None, "p99": [1.0, None], "nested": {"x": None, "k": 3}}
    json.dumps(cleaned, allow_nan=False)  # would raise on any NaN left


def test_json_output_is_one_object_and_nothing_else():
    proc = _run("pmax", "--A", "0.25", "--B", "1", "--h", "1", "--d", "2", "--json")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert len(lines) == 1
    assert json.loads(lines[0])["p_max"] > 0
