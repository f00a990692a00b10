"""The stabilizable-h scan for any plant and delays, against exact answers it does not use.

* scalar plants, exponential delays: the exact per-d intervals of ``controller.design.sampling_bounds``;
* a similarity-transformed decoupled plant (general certified path) against the same plant in
  diagonal form (Theorem 4 path) and the scalar answer of its unstable mode;
* a constant delay with loss, whose stabilizable set is a union of disjoint intervals known in
  closed form: d works iff dh >= c (then p = loss) and loss < p_max(h, d).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from controller.design import sampling_bounds as sb
from controller.design.hset import stabilizable_h_set
from sdnloop.distributions import exponential_flows, parse_delay_list
from sdnloop.errors import InputError


@pytest.mark.parametrize(("A", "rates"), [(0.25, "0.2,0.2"), (0.5, "0.45"), (0.4, "0.35,0.35"),
                                          (0.5, "0.5,0.5"), (0.25, "0.5,0.5")])
def test_scalar_exponential_agrees_with_exact_bounds(A, rates):
    flows = exponential_flows(rates)
    rbar = sum(f.rate for f in flows)
    res = stabilizable_h_set(A, 1.0, flows, d_max=12, h_max=3.0, grid=40)
    for d in range(1, 13):
        exact = [(lo, min(hi, 3.0)) for lo, hi in sb.d_intervals(A, rbar, d)]
        got = res.by_d[d]
        assert len(got) == len(exact), d
        for (lo, hi), (elo, ehi) in zip(got, exact, strict=True):
            assert lo == elo == 0.0
            assert hi == pytest.approx(ehi, abs=1e-10), d
    case = sb.theorem2(A, rbar).case
    if case == "bounded":
        assert res.h_star == pytest.approx(sb.stabilizable_set(A, rbar).h_star, abs=1e-10)
        assert [iv.d for iv in res.intervals] == [[d for d in range(1, 13) if res.by_d[d]]]
    elif case == "critical":  # d <= 12 reaches hi_12, just below the limit ln2/(2A)
        assert res.h_star == pytest.approx(sb.d_intervals(A, rbar, 12)[0][1], abs=1e-10)
        assert res.h_star < sb.stabilizable_set(A, rbar).h_star
    else:
        assert res.h_star is None and res.intervals[-1].truncated


def test_b_scales_nothing():
    # p_max of a scalar plant does not depend on B != 0
    flows = exponential_flows("0.2,0.2")
    a = stabilizable_h_set(0.25, 1.0, flows, d_max=6, h_max=1.0, grid=16)
    b = stabilizable_h_set(0.25, -7.5, flows, d_max=6, h_max=1.0, grid=16)
    assert a.h_star == pytest.approx(b.h_star, abs=1e-10)


def test_similarity_transformed_decoupled_plant_uses_the_general_path_and_agrees():
    T = np.array([[1.0, 0.5], [0.3, 1.0]])
    diag_A, diag_B = np.diag([0.25, -0.5]), np.eye(2)
    A, B = T @ diag_A @ np.linalg.inv(T), T @ diag_B
    flows = exponential_flows("0.2,0.2")
    general = stabilizable_h_set(A, B, flows, d_max=6, h_max=1.0, grid=10)
    decoupled = stabilizable_h_set(diag_A, diag_B, flows, d_max=6, h_max=1.0, grid=10)
    assert general.methods == ["certified test"]
    assert decoupled.methods == ["decoupled (Theorem 4)"]
    for d in range(1, 7):
        exact = sb.d_intervals(0.25, 0.4, d)  # only the unstable mode A_1 = 0.25 matters (Theorem 4)
        assert len(general.by_d[d]) == len(decoupled.by_d[d]) == len(exact)
        for g, c, e in zip(general.by_d[d], decoupled.by_d[d], exact, strict=True):
            assert c[1] == pytest.approx(e[1], abs=1e-10)
            assert g[1] == pytest.approx(e[1], abs=2e-5)  # the general path's edge tolerance
    assert general.h_star == pytest.approx(sb.stabilizable_set(0.25, 0.4).h_star, abs=2e-5)


def test_constant_delay_with_loss_gives_disjoint_intervals():
    A, c, loss, d_max = 0.5, 0.8, 0.2, 3
    flows = parse_delay_list(f"const:value={c},loss={loss}")
    res = stabilizable_h_set(A, 1.0, flows, d_max=d_max, h_max=1.5, grid=150)

    def upper(d):  # loss < p_max(h, d) <=> h < H_d, p_max decreasing in h
        return brentq(lambda h: 1 / (math.exp(2 * A * h * (d + 1)) - math.exp(2 * A * h * d) + 1) - loss,
                      1e-9, 10.0, xtol=1e-14)

    exact = [(c / d, upper(d)) for d in range(1, d_max + 1)]
    for d in range(1, d_max + 1):
        (lo, hi), = res.by_d[d]
        assert lo == pytest.approx(exact[d - 1][0], abs=1e-9)
        assert hi == pytest.approx(exact[d - 1][1], abs=1e-9)
    # union: [c/3, H_2) U [c, H_1): a gap between H_2 ~ 0.60 and c = 0.8
    assert len(res.intervals) == 2
    first, second = res.intervals
    assert first.d == [2, 3] and second.d == [1]
    assert first.hi == pytest.approx(exact[1][1], abs=1e-9)
    assert second.lo == pytest.approx(c, abs=1e-9)
    assert first.hi < second.lo
    assert res.h_star == pytest.approx(exact[0][1], abs=1e-9)


def test_open_loop_stable_plant_is_stabilizable_everywhere():
    res = stabilizable_h_set(-0.3, 1.0, exponential_flows("0.1"), d_max=2, h_max=2.0, grid=8)
    assert len(res.intervals) == 1
    iv = res.intervals[0]
    assert iv.from_zero and iv.truncated and res.h_star is None and "reaches h_max" in res.note


def test_nothing_stabilizable_is_an_empty_set_not_an_error():
    # const delay longer than d_max * h_max: p = 1 everywhere
    res = stabilizable_h_set(0.5, 1.0, parse_delay_list("const:value=50"), d_max=3, h_max=2.0, grid=8)
    assert res.intervals == [] and res.h_star is None and "no h" in res.note


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"d_max": 0}, "d_max"), ({"h_max": -1.0}, "h_max"), ({"h_max": math.inf}, "h_max"),
    ({"grid": 2}, "grid"), ({"edge_tol": 0.0}, "edge_tol")])
def test_bad_scan_parameters(kwargs, field):
    with pytest.raises(InputError, match=field):
        stabilizable_h_set(0.25, 1.0, exponential_flows("0.2"), **kwargs)


def test_bad_plant_shapes():
    with pytest.raises(InputError, match="A:"):
        stabilizable_h_set([[1.0, 2.0]], 1.0, exponential_flows("0.2"))
    with pytest.raises(InputError, match="B:"):
        stabilizable_h_set(np.eye(2), [[1.0]], exponential_flows("0.2"))
    with pytest.raises(InputError, match="flows"):
        stabilizable_h_set(0.25, 1.0, [])


def test_coupled_plant_edge_checked_on_the_exact_augmented_second_moment():
    """A coupled plant (one input, two unstable modes): just inside the scanned edge of d = 2 the
    design core's gain has exact augmented-state mean-square radius < 1; just outside it no gain on a
    41 x 41 grid that does reach radius < 1 inside gets below 1 (independent of the certified test)."""
    from controller.design.riccati import solve_dare
    from controller.design.second_moment import mean_square_radius
    from sdnloop.discretize import discretize
    from sdnloop.distributions import dropout_probability

    A, B = np.array([[0.3, 1.0], [0.0, 0.2]]), np.array([[0.0], [1.0]])
    flows = exponential_flows("0.5,0.5")
    res = stabilizable_h_set(A, B, flows, d_max=2, h_max=1.0, grid=6)
    assert res.undecided == []
    assert res.by_d[1] == []
    (lo, edge), = res.by_d[2]
    assert lo == 0.0 and 0.3 < edge < 0.7
    gains = [np.array([[k1, k2]]) for k1 in np.linspace(-3, 1, 41) for k2 in np.linspace(-3, 1, 41)]
    radii = {}
    for h in (0.9 * edge, 1.1 * edge):
        a_h, b_h = discretize(A, B, h)
        p = float(dropout_probability(flows, 2 * h))
        radii[h] = min(mean_square_radius(a_h, b_h, k, p, 2) for k in gains)
        if h < edge:
            sol = solve_dare(a_h, b_h, np.eye(2), np.eye(1), p, 2)
            assert mean_square_radius(a_h, b_h, sol.K, p, 2) < 1.0
    inside, outside = radii[0.9 * edge], radii[1.1 * edge]
    assert inside < 1.0 < outside


def test_two_unstable_modes_default_grid_every_point_decided():
    """Both modes unstable (A = T diag(0.25, 0.1) T^-1, B = T): on the default grid, down to
    h = 1e-6 h_max (A_h within 1e-6 of I), every point gets a certificate, and each d's set is
    (0, edge) with the edge of the dominant mode's scalar answer (Theorem 4)."""
    T = np.array([[1.0, 0.5], [0.3, 1.0]])
    A, B = T @ np.diag([0.25, 0.1]) @ np.linalg.inv(T), T
    res = stabilizable_h_set(A, B, exponential_flows("0.2,0.2"), d_max=6, h_max=1.0)
    assert res.undecided == [] and res.methods == ["certified test"]
    for d in range(1, 7):
        exact = sb.d_intervals(0.25, 0.4, d)
        assert len(res.by_d[d]) == len(exact), d
        for (lo, hi), (elo, ehi) in zip(res.by_d[d], exact, strict=True):
            assert lo == elo == 0.0
            assert hi == pytest.approx(min(ehi, 1.0), abs=2e-5), d
