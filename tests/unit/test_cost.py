"""The exact quadratic cost J_N = E sum_{k<N} (x_k'Q x_k + v_k'R v_k), v_k = gamma_{k-d} u_{k-d},
against computations that share nothing with controller.design.cost but the loop's equations:

- closed forms worked by hand (a scalar loop over three periods; the stationary cost of a scalar
  loop without dropouts, an ARMA(1,1) process);
- enumeration of every dropout sequence, running the paper's equations and weighing each path's
  cost by its probability (the process noise by linearity, one unit impulse at a time);
- the backward (adjoint) recursion, and the limits by the project's generalized Lyapunov solver;
- the infinite-horizon cost of the command, z_0' P_z z_0 from the augmented-state Riccati equation
  (controller.design.augmented), which Lemma 1's gain minimises.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from helpers import PAPER_TOML

from controller.design.augmented import solve_augmented
from controller.design.cost import cost_weight, loop_cost, path_cost
from controller.design.loop_design import design_loop
from controller.design.riccati import generalized_lyapunov, solve_dare
from controller.design.second_moment import augmented_loop, noise_matrix
from sdnloop.discretize import discretize
from sdnloop.errors import InputError
from sdnloop.offline.cost_interval import cost_interval
from sdnloop.offline.simulate import simulate_cores
from sdnloop.offline.virtual_loop import run_virtual_loop
from sdnloop.scenario import load_scenario, scenario_from_dict


def _paper():
    a_h, b_h = discretize(0.25, 1.0, 1.0)
    p = math.exp(-2.0)
    K = solve_dare(a_h, b_h, np.eye(1), np.eye(1), p, 2).K
    return a_h, b_h, K, p


# --------------------------------------------------------------------------- closed forms


@pytest.mark.parametrize("p,p_model", [(0.3, 0.3), (0.6, 0.1), (0.0, 0.0), (1.0, 1.0)])
def test_scalar_three_periods_by_hand(p, p_model):
    """d = 1, N = 3, worked by hand. u_{-1} = 0, so v_0 = 0 and x_1 = a x_0; u_0 = K a x_0;
    x_2 = a^2 x_0 + gamma_0 b K a x_0, v_1 = gamma_0 u_0; u_1 = K (a x_1 + (1 - p_model) b u_0)
    = K a x_0 (a + (1 - p_model) b K), deterministic; v_2 = gamma_1 u_1. So
    J_3 = q x0^2 (1 + a^2 + (1-p)(a^2 + a b K)^2 + p a^4) + r (1-p) (K a x0)^2 (1 + (a + (1-p_m) b K)^2)."""
    a, b, K, q, r, x0 = 1.3, 0.8, -0.9, 2.0, 0.5, 1.7
    u0 = K * a * x0
    u1 = K * a * x0 * (a + (1 - p_model) * b * K)
    by_hand = (q * x0**2 * (1 + a**2 + (1 - p) * (a**2 + a * b * K) ** 2 + p * a**4)
               + r * (1 - p) * (u0**2 + u1**2))
    c = loop_cost([[a]], [[b]], [[K]], p, 1, [x0], 3, [[q]], [[r]], p_model=p_model)
    assert c.total == pytest.approx(by_hand, rel=1e-14)
    states = q * x0**2 * (1 + a**2 + (1 - p) * (a**2 + a * b * K) ** 2 + p * a**4)
    assert c.state_part == pytest.approx(states, rel=1e-14)
    assert c.per_step == pytest.approx(by_hand / 3, rel=1e-14)


def test_scalar_stationary_cost_without_dropouts_is_an_arma_variance():
    """p = 0, d = 1, noise sigma: xhat_{k+1|k-1} = a x_k + b u_{k-1} = x_{k+1} - w_k, so
    u_k = K (x_{k+1} - w_k) and x_{k+2} = phi x_{k+1} + w_{k+1} + theta w_k with phi = a + bK,
    theta = -bK: ARMA(1,1), Var x = sigma^2 (1 + 2 phi theta + theta^2) / (1 - phi^2). The input held
    is v_k = u_{k-1} = K (x_k - w_{k-1}), E v^2 = K^2 (Var x - sigma^2) (E x_k w_{k-1} = sigma^2).
    Stationary cost per step: q Var x + r K^2 (Var x - sigma^2)."""
    a, b, K, q, r, sigma = 1.2, 0.7, -1.1, 3.0, 0.4, 0.3
    phi, theta = a + b * K, -b * K
    var_x = sigma**2 * (1 + 2 * phi * theta + theta**2) / (1 - phi**2)
    by_hand = q * var_x + r * K**2 * (var_x - sigma**2)
    c = loop_cost([[a]], [[b]], [[K]], 0.0, 1, [0.5], 10, [[q]], [[r]], noise_std=sigma)
    assert c.stationary_per_step == pytest.approx(by_hand, rel=1e-12)
    assert c.infinite_total == math.inf  # noise: the sum itself grows without bound
    long = loop_cost([[a]], [[b]], [[K]], 0.0, 1, [0.0], 20000, [[q]], [[r]], noise_std=sigma)
    # from x0 = 0 the per-step average approaches the stationary value from below, O(1/N)
    assert long.per_step == pytest.approx(by_hand, rel=1e-3)
    assert long.per_step < by_hand


# --------------------------------------------------------------------------- enumeration


def _path(A, B, K, p_model, d, x0, gammas, noise=None):
    """One path straight from the paper's equations: states x_0..x_{N-1} and held inputs v_0..v_{N-1}."""
    q = B.shape[1]
    N = len(gammas)
    us = [np.zeros(q) for _ in range(d)]  # u_{-d}..u_{-1}
    x = np.array(x0, dtype=float)
    xs, vs = [], []
    for k in range(N):
        xhat = np.linalg.matrix_power(A, d) @ x
        for i in range(d):
            xhat = xhat + (1 - p_model) * np.linalg.matrix_power(A, i) @ B @ us[-1 - i]
        u = K @ xhat
        v = gammas[k] * us[k]  # u_{k-d}; gamma_{k-d} is indexed by the period it is applied in
        xs.append(x.copy())
        vs.append(v)
        x = A @ x + B @ v
        if noise is not None:
            x = x + noise[k]
        us.append(u)
    return np.array(xs), np.array(vs)


def _enumerate(A, B, K, p, p_model, d, x0, N, Q, R, sigma=0.0):
    n = A.shape[0]
    total = 0.0
    free = N - d  # v_k for k < d is zero whatever gamma: only N - d periods have a real dropout
    for pattern in itertools.product((0, 1), repeat=free):
        prob = math.prod(p if g == 0 else 1 - p for g in pattern)
        gammas = (0,) * d + pattern
        xs, vs = _path(A, B, K, p_model, d, x0, gammas)
        cost = path_cost(xs, vs, Q, R)
        if sigma > 0:  # E over the noise: the response to each w_j = e_i alone, by linearity
            for j in range(N - 1):
                for i in range(n):
                    w = np.zeros((N, n))
                    w[j, i] = sigma
                    xs_w, vs_w = _path(A, B, K, p_model, d, np.zeros(n), gammas, noise=w)
                    cost += path_cost(xs_w, vs_w, Q, R)
        total += prob * cost
    return total


@pytest.mark.parametrize("d", [1, 2, 3])
def test_vector_cost_equals_enumeration_with_mismatch_and_noise(d):
    rng = np.random.default_rng(40 + d)
    A = np.array([[1.1, 0.2], [0.0, 0.9]])
    B = rng.normal(size=(2, 2))
    K = -0.3 * rng.normal(size=(2, 2))
    M = rng.normal(size=(2, 2))
    Q = M @ M.T + 0.1 * np.eye(2)
    R = np.diag([0.5, 2.0])
    N = 9
    for sigma in (0.0, 0.4):
        exact = loop_cost(A, B, K, 0.35, d, [1.0, -0.5], N, Q, R, noise_std=sigma, p_model=0.1)
        brute = _enumerate(A, B, K, 0.35, 0.1, d, [1.0, -0.5], N, Q, R, sigma)
        assert exact.total == pytest.approx(brute, rel=1e-11)


def _moments_by_enumeration(A, B, K, p, p_model, d, x0, N, Q, R, sigma=0.0):
    """``(E J_N, Var J_N)``: per dropout sequence the path is linear in x_0 and the noise xi, so J is
    the quadratic c0 + 2 b'xi + xi'H xi, with mean c0 + sigma^2 tr H and variance
    4 sigma^2 b'b + 2 sigma^4 tr H^2 over xi ~ N(0, sigma^2 I); then mixed over the sequences."""
    n = A.shape[0]
    first = second = 0.0
    for pattern in itertools.product((0, 1), repeat=N - d):
        prob = math.prod(p if g == 0 else 1 - p for g in pattern)
        gammas = (0,) * d + pattern
        paths = [_path(A, B, K, p_model, d, x0, gammas)]
        if sigma > 0:
            for j in range(N - 1):
                for i in range(n):
                    w = np.zeros((N, n))
                    w[j, i] = 1.0
                    paths.append(_path(A, B, K, p_model, d, np.zeros(n), gammas, noise=w))
        X = np.array([xs for xs, _ in paths])  # (paths, N, n)
        V = np.array([vs for _, vs in paths])
        G = np.einsum("aki,ij,bkj->ab", X, Q, X) + np.einsum("aki,ij,bkj->ab", V, R, V)
        c0, b, H = G[0, 0], G[0, 1:], G[1:, 1:]
        mean = c0 + sigma**2 * np.trace(H)
        var = 4 * sigma**2 * b @ b + 2 * sigma**4 * np.trace(H @ H)
        first += prob * mean
        second += prob * (var + mean**2)
    return first, second - first**2


@pytest.mark.parametrize("d,sigma", [(1, 0.0), (2, 0.0), (2, 0.4), (3, 0.25)])
def test_the_spread_of_the_cost_equals_enumeration(d, sigma):
    rng = np.random.default_rng(60 + d)
    A = np.array([[1.1, 0.2], [0.0, 0.9]])
    B = rng.normal(size=(2, 1))
    K = -0.3 * rng.normal(size=(1, 2))
    Q = np.array([[2.0, 0.3], [0.3, 1.0]])
    R = np.array([[0.7]])
    N = 8
    exact = loop_cost(A, B, K, 0.35, d, [1.0, -0.5], N, Q, R, noise_std=sigma, p_model=0.2, spread=True)
    mean, var = _moments_by_enumeration(A, B, K, 0.35, 0.2, d, [1.0, -0.5], N, Q, R, sigma)
    assert exact.total == pytest.approx(mean, rel=1e-11)
    assert exact.variance == pytest.approx(var, rel=1e-9)
    assert var > 1e-3 * mean**2  # a real spread, not rounding


def test_no_dropouts_and_no_noise_leave_no_spread():
    a_h, b_h, K, _ = _paper()
    c = loop_cost(a_h, b_h, K, 0.0, 2, [2.0], 30, np.eye(1), np.eye(1), spread=True)
    assert loop_cost(a_h, b_h, K, 0.0, 2, [2.0], 30, np.eye(1), np.eye(1)).variance is None  # not asked
    assert c.variance is not None and c.variance <= 1e-10 * c.total**2


# --------------------------------------------------------------------------- other computations


def test_backward_recursion_gives_the_same_finite_horizon_cost():
    """J_N = <P_N, Z_0> + sum_{k=1}^{N-1} <P_k, S> with P_1 = W and
    P_{j+1} = W + (1-p) M_a'P_j M_a + p M_0'P_j M_0 (the cost-to-go, run backwards)."""
    a_h, b_h, K, p = _paper()
    sigma, N = 0.3, 60
    loop = augmented_loop(a_h, b_h, K, p, 2)
    W = cost_weight(loop, np.eye(1), np.eye(1), p)
    S = noise_matrix(loop, sigma)
    z0 = loop.initial_state([2.0])
    P = W.copy()
    backward = 0.0
    for _ in range(1, N):
        backward += float(np.sum(P * S))
        P = W + (1 - p) * loop.M_apply.T @ P @ loop.M_apply + p * loop.M_drop.T @ P @ loop.M_drop
    backward += float(z0 @ P @ z0)
    c = loop_cost(a_h, b_h, K, p, 2, [2.0], N, np.eye(1), np.eye(1), noise_std=sigma)
    assert c.total == pytest.approx(backward, rel=1e-12)


def test_limits_by_the_generalized_lyapunov_solver():
    """The limits solve (I - L) vec = vec by a dense solve; the adjoint P = W + L*(P), written as
    P = Mbar'P Mbar + p(1-p) M_1'P M_1 + W (Mbar = M_0 + (1-p) M_1), by the project's other solver:
    J_inf = z_0'P z_0 without noise, the stationary cost trace(P S) with it."""
    a_h, b_h, K, p = _paper()
    loop = augmented_loop(a_h, b_h, K, p, 2)
    W = cost_weight(loop, np.eye(1), np.eye(1), p)
    mbar = loop.M_drop + (1 - p) * loop.M_hit
    P = generalized_lyapunov(mbar, loop.M_hit, p * (1 - p), W, method="stein")
    z0 = loop.initial_state([2.0])
    quiet = loop_cost(a_h, b_h, K, p, 2, [2.0], 50, np.eye(1), np.eye(1))
    assert quiet.infinite_total == pytest.approx(float(z0 @ P @ z0), rel=1e-10)
    assert quiet.stationary_per_step == 0.0
    noisy = loop_cost(a_h, b_h, K, p, 2, [2.0], 50, np.eye(1), np.eye(1), noise_std=0.5)
    assert noisy.stationary_per_step == pytest.approx(float(np.sum(P * noise_matrix(loop, 0.5))), rel=1e-10)
    # and the finite horizons approach them
    assert loop_cost(a_h, b_h, K, p, 2, [2.0], 400, np.eye(1), np.eye(1)).total == pytest.approx(
        quiet.infinite_total, rel=1e-12)


def test_the_command_cost_of_lemma1s_gain_is_the_augmented_riccati_value():
    """Lemma 1's LQ problem weighs the command u_k: its optimal value from z_0 = [x_0, 0..0] is
    z_0'P_z z_0 (augmented-state Riccati, value iteration + Newton); with inputs='commanded' the
    cost's limit must equal it. The applied input's sum is (1 - p) times the command's, since
    v_{k+d} = gamma_k u_k, gamma_k independent of u_k."""
    cases = [(discretize(0.25, 1.0, 1.0), math.exp(-2.0), 2, [2.0], np.eye(1), np.eye(1))]
    rng = np.random.default_rng(5)
    for n, q, d, p in ((2, 1, 2, 0.1), (3, 2, 1, 0.2), (2, 2, 3, 0.05)):
        a = rng.standard_normal((n, n)) * 0.5
        b = rng.standard_normal((n, q))
        m = rng.standard_normal((n, n))
        cases.append((discretize(a, b, 0.3), p, d, rng.normal(size=n).tolist(), m @ m.T + 0.5 * np.eye(n),
                      np.diag(rng.uniform(0.5, 2.0, q))))
    for (a_h, b_h), p, d, x0, Q, R in cases:
        K = solve_dare(a_h, b_h, Q, R, p, d).K
        aug = solve_augmented(a_h, b_h, Q, R, p, d)
        z0 = np.concatenate([x0, np.zeros(d * b_h.shape[1])])
        commanded = loop_cost(a_h, b_h, K, p, d, x0, 2000, Q, R, inputs="commanded")
        assert commanded.infinite_total == pytest.approx(float(z0 @ aug.P @ z0), rel=1e-8)
        applied = loop_cost(a_h, b_h, K, p, d, x0, 2000, Q, R)
        assert applied.input_part == pytest.approx((1 - p) * commanded.input_part, rel=1e-9)
        assert applied.state_part == pytest.approx(commanded.state_part, rel=1e-12)
        assert applied.infinite_total == pytest.approx(applied.total, rel=1e-9)


def test_an_unstable_loop_has_infinite_limits_and_a_growing_finite_cost():
    a_h, b_h = discretize(0.25, 1.0, 1.0)
    p_design = math.exp(-2.0)
    K = solve_dare(a_h, b_h, np.eye(1), np.eye(1), p_design, 2).K
    p = math.exp(-0.8)  # Fig. 3's blue curve: the r = 0.5 gain on the r = 0.2 network
    short = loop_cost(a_h, b_h, K, p, 2, [2.0], 40, np.eye(1), np.eye(1), p_model=p_design)
    longer = loop_cost(a_h, b_h, K, p, 2, [2.0], 80, np.eye(1), np.eye(1), p_model=p_design)
    assert short.loop_radius > 1
    assert short.infinite_total == math.inf and short.stationary_per_step == math.inf
    assert math.isfinite(longer.total) and longer.total > 100 * short.total
    assert "not mean-square stable" in short.note


def test_loop_design_cost_uses_the_scenarios_weights_horizon_and_noise():
    raw = {"A": [[0.0, 1.0], [2.0, -0.5]], "B": [[0.0], [1.0]], "h": 0.1, "d": 2, "x0": [0.5, 0.0],
           "Q": [[10.0, 0.0], [0.0, 1.0]], "R": [[2.0]], "flows": [{"delay": "exp:rate=12"}],
           "run": {"steps": 77, "process_noise": 0.05}}
    setup = design_loop(scenario_from_dict(raw))
    c = setup.cost()
    assert c.horizon == 77
    same = loop_cost(setup.A_h, setup.B_h, setup.K, setup.p, setup.d, [0.5, 0.0], 77,
                     [[10.0, 0.0], [0.0, 1.0]], [[2.0]], noise_std=0.05)
    assert c.total == same.total and c.stationary_per_step == same.stationary_per_step
    assert setup.cost(10).horizon == 10


def test_path_cost_is_the_plain_sum():
    xs = np.array([[1.0, 2.0], [0.5, -1.0]])
    vs = np.array([[0.0], [3.0]])
    Q = np.array([[2.0, 0.5], [0.5, 1.0]])
    R = np.array([[0.1]])
    assert path_cost(xs, vs, Q, R) == pytest.approx((2 + 2 + 4) + (0.5 - 0.5 + 1) + 0.1 * 9)


@pytest.mark.parametrize("kw,word", [
    (dict(Q=np.eye(2)), "Q"),
    (dict(R=[[1.0, 0.0]]), "R"),
    (dict(Q=[[1.0]], R=[[-1.0]]), "semidefinite"),
    (dict(horizon=0), "horizon"),
    (dict(p=1.5), "p"),
    (dict(noise_std=-1.0), "noise"),
])
def test_bad_input_names_what_is_wrong(kw, word):
    a_h, b_h, K, p = _paper()
    args = dict(A_h=a_h, B_h=b_h, K=K, p=p, d=2, x0=[2.0], horizon=10, Q=[[1.0]], R=[[1.0]])
    args.update(kw)
    with pytest.raises(InputError, match=word):
        loop_cost(**args)


# --------------------------------------------------------------------------- Monte Carlo


@pytest.mark.slow  # 500 runs of the live loop's cores in Python: make test, not make test-fast
def test_the_virtual_loop_measures_the_exact_cost_within_its_interval():
    """The live loop's own cores under the virtual clock (sdnloop simulate --cores): 500 runs of the
    paper's example over 40 steps, seeds 1..500, each run's J from its states and held inputs.
    The 99 % studentized-bootstrap interval holds E J_40; the trust rule accepts this sample. That
    interval's coverage on this very case was measured against the exact value across 1000 samples
    (``python -m bench.cost_coverage --only paper-40 --runs 500``): the rule trusted 706, of which
    703 held E J_40 (99.6 %; the one-sided binomial test does not reject 99 %)."""
    setup = design_loop(load_scenario(PAPER_TOML))
    res = simulate_cores(setup, 40, 500, 1, confidence=0.99)
    exact = setup.cost(40, spread=True)
    ci = cost_interval(res.cost, 0.99, 1, exact.sd)
    assert ci.trusted, ci.why
    assert ci.lo <= exact.total <= ci.hi, (ci, exact.total)
    assert ci.hi - ci.lo < 0.5 * exact.total  # and it says something


def test_each_cores_run_cost_is_its_path_cost():
    setup = design_loop(load_scenario(PAPER_TOML, {"run.process_noise": 0.2}))
    res = simulate_cores(setup, 25, 3, 7, confidence=0.99)
    for i in range(3):
        run = run_virtual_loop(setup, 25, 7 + i)
        # the held input is the applied command (d = 2: none before k = 2), zero on a dropout
        assert np.all(run.inputs[:2] == 0)
        assert run.x.shape[0] == 25 + setup.d + 1  # the plant samples on to x_{steps+d}, as live
        assert res.cost[i] == path_cost(run.x[:25], run.inputs[:25], setup.Q, setup.R)


def test_the_interval_and_its_verdict():
    rng = np.random.default_rng(3)
    x = rng.exponential(2.0, size=300)  # sd = mean = 2
    ci = cost_interval(x, 0.95, 1, 2.0)
    assert ci.trusted and ci.lo < x.mean() < ci.hi
    assert ci.hi - x.mean() > x.mean() - ci.lo  # skewed data: the studentized bootstrap leans right
    assert cost_interval(x, 0.95, 1, 2.0) == ci  # fixed by its seed
    # a sample that missed the tail: spread far below the exact one
    missed = cost_interval(np.r_[np.full(99, 1.0), 1.5], 0.95, 1, 3.0)
    assert not missed.trusted and "missed" in missed.why
    assert not cost_interval(x, 0.95, 1, None).trusted  # no exact spread: no verdict
    point = cost_interval(np.full(10, 4.0), 0.99, 1, 0.0)
    assert point.trusted and point.lo == point.hi == 4.0
    assert not cost_interval([1.0], 0.99, 1, 1.0).trusted
    overflowed = cost_interval([1.0, np.inf], 0.99, 1, 1.0)
    assert not overflowed.trusted and "overflow" in overflowed.why


def test_the_interval_covers_the_mean_of_a_skewed_law_at_its_confidence():
    """300 samples of 50 exponential draws (seed 4), 90 % intervals: the coverage count must not
    fall below the binomial(300, 0.9) 0.1 % quantile (253)."""
    rng = np.random.default_rng(4)
    hits = 0
    for i in range(300):
        ci = cost_interval(rng.exponential(1.0, size=50), 0.9, i, 1.0)
        hits += ci.lo <= 1.0 <= ci.hi
    assert hits >= 253, hits


def test_square_norm_spread_matches_enumerating_every_dropout_pattern():
    """sd(|x_k|^2) from the fourth-moment recursion against an independent computation: the 2^10
    dropout patterns of the paper's loop over 10 steps, each run exactly and weighted by its
    probability."""
    import itertools

    from controller.design.cost import square_norm_spread
    from controller.design.loop_design import design_loop
    from controller.design.second_moment import augmented_loop
    from sdnloop.scenario import load_scenario

    s = design_loop(load_scenario(PAPER_TOML))
    K, steps = s.require_gain(), 10
    sd = square_norm_spread(s.A_h, s.B_h, K, s.p, s.d, s.x0, steps, p_model=s.p_model)
    loop = augmented_loop(s.A_h, s.B_h, K, s.p_model, s.d)
    m2, m4 = np.zeros(steps + 1), np.zeros(steps + 1)
    for pattern in itertools.product((0, 1), repeat=steps):
        w = math.prod(s.p if g == 0 else 1 - s.p for g in pattern)
        z = loop.initial_state(s.x0)
        for k in range(steps + 1):
            x2 = float(z[:loop.n] @ z[:loop.n])
            m2[k] += w * x2
            m4[k] += w * x2 * x2
            if k < steps:
                z = (loop.M_apply if pattern[k] else loop.M_drop) @ z
    brute = np.sqrt(np.maximum(m4 - m2**2, 0.0))
    assert sd is not None and np.all(sd[:s.d + 1] == 0)  # deterministic before the first decision
    np.testing.assert_allclose(sd[s.d + 1:], brute[s.d + 1:], rtol=1e-9)
