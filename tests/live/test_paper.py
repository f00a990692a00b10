"""``sdnloop paper`` end to end: every item present, ``agrees`` honest, values independently redone.

The independent computations here share no code with the command: the scalar DARE is solved as a
scalar fixed point with ``brentq``, h_u from the printed closed form, A_h/B_h from ``math.exp``.
"""

from __future__ import annotations

import json
import math

import pytest
from helpers import sdnloop
from scipy.optimize import brentq

from sdnloop.api.paper_check import EXAMPLE_PRINTED, TABLE1, TABLE2


@pytest.fixture(scope="module")
def paper() -> dict:
    proc = sdnloop("paper", "--json", timeout=60)  # forked from the tests' warm parent
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    return {it["item"]: it for it in out["items"]} | {"_summary": out["summary"]}


def test_every_item_is_there(paper):
    expected = [f"example:{k}" for k in ("A_h", "B_h", "p", "P", "K")] + ["example:r=0.2:h_u"]
    for A, rbar, *_ in TABLE1:
        expected += [f"table1:A={A:g},rbar={rbar:g}:{k}" for k in ("h_u", "h_l", "h_star")]
    for A, rbar, *_ in TABLE2:
        expected += [f"table2:A={A:g},rbar={rbar:g}:{k}" for k in ("h_u", "h_l", "delta_h", "h_star")]
    assert "table1:A=0.4,rbar=0.7:h_l" in expected and "table2:A=0.5,rbar=0.9:delta_h" in expected
    missing = [name for name in expected if name not in paper]
    assert missing == []


def test_agrees_means_equal_at_four_printed_decimals(paper):
    for name, it in paper.items():
        if name == "_summary":
            continue
        assert set(it) >= {"item", "paper", "computed", "agrees"}
        if it["paper"] is None:
            assert it["agrees"] is None
        elif isinstance(it["paper"], bool | str):
            assert it["agrees"] == (it["paper"] == it["computed"])
        else:
            assert it["agrees"] == (f"{it['computed']:.4f}" == f"{it['paper']:.4f}"), name


def test_example_recomputed_independently(paper):
    a, b = math.exp(0.25), (math.exp(0.25) - 1) / 0.25
    p, d = math.exp(-0.5 * 2 * 2 * 1.0), 2
    c = p * (1 - p)

    def phi(P):  # Lemma 1 with the Q-sum over i < d (see docs/paper-notes.md)
        return (1 - p) ** 2 * b * b * P + c * b * b * a ** (2 * d) * P + c * b * b * sum(
            a ** (2 * i) for i in range(d)) + 1.0

    def ricc(P):
        ell = (1 - p) * b * P * a
        return a * a * P + 1.0 - ell * ell / phi(P) - P

    P = brentq(ricc, 1.0, 100.0, xtol=1e-14)
    K = -(1 - p) * b * P * a / phi(P)
    assert paper["example:A_h"]["computed"] == pytest.approx(a, rel=1e-12)
    assert paper["example:B_h"]["computed"] == pytest.approx(b, rel=1e-12)
    assert paper["example:p"]["computed"] == pytest.approx(p, rel=1e-12)
    assert paper["example:P"]["computed"] == pytest.approx(P, rel=1e-8)
    assert paper["example:K"]["computed"] == pytest.approx(K, rel=1e-8)
    assert round(P, 5) == 3.79668 and round(K, 5) == -0.72312
    assert paper["example:P"]["paper"] == EXAMPLE_PRINTED["P"]
    # the verdicts
    assert paper["example:r=0.5:stabilizable"]["computed"] is True
    assert paper["example:r=0.2:stabilizable"]["computed"] is False
    assert paper["example:r=0.5:case"]["agrees"] and paper["example:r=0.2:h_u"]["agrees"]


def test_table_h_u_from_the_printed_closed_form(paper):
    for table, rows in (("table1", TABLE1), ("table2", TABLE2)):
        for A, rbar, *_ in rows:
            q = 2 * A / rbar
            h_u = math.log(rbar * (2 * A - rbar) ** (q - 1) / (2 * A) ** q + 1) / (2 * A)
            name = f"{table}:A={A:g},rbar={rbar:g}"
            assert paper[f"{name}:h_u"]["computed"] == pytest.approx(h_u, rel=1e-12)
            h_l, h_star = paper[f"{name}:h_l"]["computed"], paper[f"{name}:h_star"]["computed"]
            assert h_l <= h_star < h_u


def test_the_known_disagreements_and_only_those(paper):
    """Each one is explained in docs/paper-notes.md (truncation, the DARE's Q-sum, typos, Delta h
    computed from rounded entries)."""
    assert sorted(paper["_summary"]["disagree"]) == sorted([
        "example:B_h", "example:P", "example:K", "example:P:printed_equation", "example:K:printed_equation",
        "table1:A=0.9,rbar=1:h_l", "table1:A=0.4,rbar=0.7:h_l", "table2:A=0.5,rbar=0.75:h_l",
        "table2:A=0.5,rbar=0.75:delta_h", "table2:A=0.5,rbar=0.6:delta_h", "table2:A=0.5,rbar=0.45:delta_h",
    ])


def test_text_output():
    # its run time (target < 2 s on a quiet machine) is bench/bench_paper.py's to measure: the
    # machine's load would move it
    proc = sdnloop("paper", timeout=60)
    assert proc.returncode == 0
    assert "table1:A=0.4,rbar=0.7:h_l" in proc.stdout and "NO" in proc.stdout
    assert "printed values agree" in proc.stdout
