"""``sdnloop bounds`` and ``sdnloop hset`` as a user runs them: real subprocesses (forked from the
tests' warm parent, :func:`helpers.sdnloop`; ``tests/live/test_forkserver.py`` holds a forked
command to what a fresh interpreter does), JSON parsed."""

from __future__ import annotations

import json
import math
import subprocess

import pytest
from helpers import sdnloop

from controller.design import sampling_bounds as sb

BOUNDS_KEYS = {"case", "h_u", "h_l", "h_bar", "t_bar", "h_star", "stabilizable_h"}


def run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return sdnloop(*args, timeout=timeout)


def run_json(*args: str) -> dict:
    proc = run(*args, "--json")
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def test_bounds_bounded_case_keys_and_values():
    out = run_json("bounds", "--A", "0.25", "--rbar", "0.4")
    assert out.keys() >= BOUNDS_KEYS
    b, s = sb.theorem2(0.25, 0.4), sb.stabilizable_set(0.25, 0.4)
    assert out["case"] == "bounded"
    assert out["h_u"] == pytest.approx(b.h_u, rel=1e-15) and round(out["h_u"], 4) == 0.8571
    assert out["h_l"] == pytest.approx(b.h_l, rel=1e-15)
    assert out["t_bar"] == pytest.approx(b.t_bar) and out["h_bar"] is None
    assert out["h_star"] == pytest.approx(s.h_star, rel=1e-15)
    assert out["stabilizable_h"] == [[0.0, out["h_star"]]]
    assert out["h_l"] <= out["h_star"] < out["h_u"]


def test_bounds_with_h_gives_best_d_and_margin():
    out = run_json("bounds", "--A", "0.25", "--rbar", "0.4", "--h", "0.8")
    best = sb.best_d(0.25, 0.4, 0.8)
    assert out["best_d"] == best.d == 5
    assert out["margin"] == pytest.approx(best.margin) and out["margin"] > 0
    assert out["proposition1"]["holds"] is True
    out = run_json("bounds", "--A", "0.25", "--rates", "0.2,0.2", "--h", "1")
    assert out["best_d"] is None and out["margin"] is None and out["stabilizable_at_h"] is False


def test_bounds_any_and_critical_and_stable_plant():
    out = run_json("bounds", "--A", "0.25", "--rates", "0.5,0.5", "--h", "1")
    assert out["case"] == "any" and out["h_u"] is None and out["h_star"] is None and out["unbounded"]
    assert out["stabilizable_h"] == [[0.0, None]]
    assert out["best_d"] == 2  # the paper's d = 2 is also the best d at h = 1
    out = run_json("bounds", "--A", "[[0.5]]", "--rbar", "1")
    assert out["case"] == "critical" and out["h_bar"] == pytest.approx(math.log(2))
    assert out["h_star"] == pytest.approx(math.log(2))
    for a in ("-0.3", "0"):
        out = run_json("bounds", "--A", a, "--rbar", "0.3")
        assert out["case"] == "any" and "no sampling bound" in out["note"]


def test_bounds_text_output():
    proc = run("bounds", "--A", "0.25", "--rbar", "0.4", "--h", "0.8")
    assert proc.returncode == 0
    assert "case 'bounded'" in proc.stdout and "h_u" in proc.stdout and "best d = 5" in proc.stdout


@pytest.mark.parametrize("args", [
    ["bounds", "--A", "[[1,0],[0,1]]", "--rbar", "1"],
    ["bounds", "--A", "nan", "--rbar", "1"],
    ["bounds", "--A", "0.5", "--rbar", "-1"],
    ["bounds", "--A", "0.5", "--rbar", "inf"],
    ["bounds", "--A", "0.5", "--rbar", "x"],
    ["bounds", "--A", "0.5", "--rates", "0.5,-1"],
    ["bounds", "--A", "0.5", "--rbar", "1", "--h", "0"],
    ["bounds", "--A", "0.5", "--rbar", "1", "--h", "nan"],
    ["hset", "--A", "1 2", "--B", "1", "--rates", "0.2"],
    ["hset", "--A", "0.25", "--B", "1 2; 3 4", "--rates", "0.2"],
    ["hset", "--A", "0.25", "--B", "1", "--rates", "0"],
    ["hset", "--A", "0.25", "--B", "1", "--delays", "foo:x=1"],
    ["hset", "--A", "0.25", "--B", "1", "--delays", "exp:rate=-1"],
    ["hset", "--A", "0.25", "--B", "1", "--rates", "0.2", "--d-max", "0"],
    ["hset", "--A", "0.25", "--B", "1", "--rates", "0.2", "--h-max", "-2"],
    ["hset", "--A", "0.25", "--B", "1", "--rates", "0.2", "--grid", "many"],
])
def test_bad_input_is_one_line_exit_2(args):
    proc = run(*args)
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "error" in lines[0] and "Traceback" not in proc.stderr


def test_hset_scalar_agrees_with_bounds():
    hs = run_json("hset", "--A", "0.25", "--B", "1", "--rates", "0.2,0.2", "--d-max", "10")
    bd = run_json("bounds", "--A", "0.25", "--rbar", "0.4")
    assert {"intervals", "h_star", "d"} <= hs.keys()
    assert hs["h_star"] == pytest.approx(bd["h_star"], abs=1e-10)
    assert len(hs["intervals"]) == 1
    assert hs["intervals"][0][0] == 0.0
    assert hs["intervals"][0][1] == pytest.approx(bd["stabilizable_h"][0][1], abs=1e-10)
    assert hs["d"] == [[2, 3, 4, 5, 6, 7, 8, 9, 10]]
    by_d = {e["d"]: e["intervals"] for e in hs["by_d"]}
    for piece in bd["by_d"]:
        assert by_d[piece["d"]][0][1] == pytest.approx(piece["hi"], abs=1e-10)


def test_hset_any_distribution_and_vector_plant():
    out = run_json("hset", "--A", "0.5", "--B", "1", "--delays", "const:value=0.8,loss=0.2",
                   "--d-max", "3", "--h-max", "1.5", "--grid", "150")
    assert len(out["intervals"]) == 2 and out["d"] == [[2, 3], [1]]
    out = run_json("hset", "--A", "0.25 0; 0 -0.5", "--B", "1 0; 0 1", "--rates", "0.2,0.2",
                   "--d-max", "6", "--h-max", "1")
    assert out["methods"] == ["decoupled (Theorem 4)"]
    assert out["h_star"] == pytest.approx(sb.stabilizable_set(0.25, 0.4).h_star, abs=1e-10)
