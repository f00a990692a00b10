"""Sampling-period bounds for a scalar plant with exponential delays (Theorem 2, Proposition 1).

Scalar plant ``dx/dt = A x + B u`` (B != 0), m flows with exponential delays of rates r_i, so the
dropout rate at application time ``dh`` is ``p = exp(-rbar d h)`` with ``rbar = sum r_i`` (Appendix B).
Theorem 1 gives the scalar limit ``p_max = 1 / (e^{2Ah(d+1)} - e^{2Ahd} + 1)``, so the loop is
stabilizable at (h, d) iff

    g(h) = e^{2Ah} - 1  <  f(dh),    f(t) = e^{(rbar-2A)t} - e^{-2At}          (Appendix B, eq. pro02)

Theorem 2 splits on rbar vs 2A: rbar > 2A every h works ("any"); rbar = 2A every h < ln2/(2A)
("critical"); rbar < 2A no h >= h_u works and every h <= h_l = max(h_l1, h_l2) does ("bounded").
Proposition 1 tests h in (h_l, h_u] with d1 = ceil(t_bar/h), d2 = floor(t_bar/h).

Beyond the paper this module computes the *exact* stabilizable set. For fixed d the condition is
``psi_d(h) = e^{rbar d h} + e^{2Adh} - e^{2A(d+1)h} - 1 > 0``, an exponential sum; by Laguerre's
rule of signs (real zeros <= sign changes of the coefficients ordered by exponent) each d's set has
one of three shapes, and every edge is found inside a bracket whose ends have proven signs (an
Illinois / bisection root finder, kept here so that the commands do not pay for importing
scipy.optimize):

* ``rbar d <= 2A``: empty (psi_d < 0 just right of 0 and cannot come back);
* ``(rbar - 2A) d < 2A`` and ``rbar d > 2A``: ``(0, hi_d)`` with one positive root;
* ``(rbar - 2A) d >= 2A``: ``(0, inf)``, since then ``phi_d = f(dh) - g(h) = (e^{(rbar-2A)dh} - e^{2Ah})
  + (1 - e^{-2Adh}) > 0``.

So every d's set is an interval starting at 0 and the union over d is one interval ``(0, h_star)``:
``h_star = max_d hi_d`` (bounded case; a finite, proven range of d), ``ln2/(2A)`` (critical; a limit
as d -> inf), or infinity ("any"). It is a union of several intervals only for other distributions
or vector plants (see ``controller.design.hset``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from controller.design.pmax import p_max_scalar
from sdnloop.errors import InputError

# Tolerance of every root: a few ulps relative, far below the 4 printed digits.
_XTOL = 1e-300  # absolute floor only: edges can be ~1e-13 (A ~ 1e6), so the tolerance is relative
_RTOL = 4 * np.finfo(float).eps
_MAX_EXP = 700.0  # beyond this exp() overflows; compare in the log domain instead
_MAX_D_SCAN = 10_000_000  # h_star's d range is finite; refuse an absurd one loudly


# --------------------------------------------------------------------------------------------------
# The two sides of the stabilizability inequality and the scalar closed forms
# --------------------------------------------------------------------------------------------------

def g_sampling(A: float, h: float) -> float:
    """``g(h) = e^{2Ah} - 1`` (left side of eq. pro02)."""
    return math.expm1(2.0 * A * h)


def f_delay(A: float, rbar: float, t: float) -> float:
    """``f(t) = e^{(rbar-2A)t} - e^{-2At} = e^{(rbar-2A)t} (1 - e^{-rbar t})`` (Appendix B).

    The product form keeps its digits near t = 0 and cannot overflow when rbar < 2A.
    """
    return math.exp((rbar - 2.0 * A) * t) * -math.expm1(-rbar * t)


def dropout_exp(rbar: float, d: int, h: float) -> float:
    """``p = prod_i e^{-r_i d h} = e^{-rbar d h}`` (Appendix B)."""
    return math.exp(-rbar * d * h)


def p_max_exp(A: float, h: float, d: int) -> float:
    """Theorem 1's scalar ``p_max`` for ``A_h = e^{Ah}`` (B != 0), from the design core's closed form
    (capped at 1: for A <= 0 every p < 1 is tolerated)."""
    x = A * h
    if x * (2 * d + 2) > _MAX_EXP:
        return 0.0
    return p_max_scalar(math.exp(x), 1.0, d)


def stabilizing(A: float, rbar: float, h: float, d: int) -> bool:
    """True iff ``p(dh) < p_max(h, d)``, decided by the overflow-safe sign of ``psi_d(h)``."""
    return _psi_sign(A, rbar, h, d) > 0


def _psi_sign(A: float, rbar: float, h: float, d: int) -> float:
    """Sign-faithful value of ``phi_d(h) = f(dh) - g(h)`` (same sign as psi_d); log domain if huge."""
    big = max(rbar * d * h, 2.0 * A * (d + 1) * h)
    if big < _MAX_EXP:
        return f_delay(A, rbar, d * h) - g_sampling(A, h)
    # psi_d > 0  <=>  log(e^{rbar d h} + e^{2Adh}) > log(e^{2A(d+1)h} + 1)
    return float(np.logaddexp(rbar * d * h, 2 * A * d * h) - np.logaddexp(2 * A * (d + 1) * h, 0.0))


# --------------------------------------------------------------------------------------------------
# Theorem 2 and Proposition 1 as printed
# --------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Theorem2Bounds:
    """Theorem 2's verdict: the case and the bounds that apply to it (None where not applicable)."""

    A: float
    rbar: float
    case: str  # "any" | "critical" | "bounded"
    h_u: float | None = None
    h_l: float | None = None
    h_l1: float | None = None
    h_l2: float | None = None
    h_bar: float | None = None
    t_bar: float | None = None
    note: str | None = None


def check_inputs(A: float, rbar: float, h: float | None = None) -> None:
    """Raise :class:`InputError` for non-finite A, a non-positive rate sum, or a bad h."""
    if not math.isfinite(A):
        raise InputError(f"A: expected a finite number, got {A!r}")
    if not math.isfinite(rbar) or rbar <= 0:
        raise InputError(f"rbar: expected a finite rate sum > 0, got {rbar!r}")
    if h is not None and (not math.isfinite(h) or h <= 0):
        raise InputError(f"h: expected a finite sampling period > 0, got {h!r}")


def t_bar(A: float, rbar: float) -> float:
    """Maximiser of f: ``t_bar = (ln 2A - ln(2A - rbar)) / rbar`` (eq. def-t), for 0 < rbar < 2A."""
    return (math.log(2 * A) - math.log(2 * A - rbar)) / rbar


def theorem2(A: float, rbar: float) -> Theorem2Bounds:
    """Theorem 2's case and bounds exactly as the paper states them."""
    check_inputs(A, rbar)
    if A < 0:
        return Theorem2Bounds(A, rbar, "any", note=(
            "A < 0: the plant is open-loop stable, so u = 0 already makes it mean-square stable; "
            "every h > 0 and every d >= 1 work (any p <= 1 is tolerated), no sampling bound is needed"))
    if A == 0:
        return Theorem2Bounds(A, rbar, "any", note=(
            "A = 0: A_h = 1 so p_max = 1 > p = exp(-rbar d h) for every h and d; "
            "this is Theorem 2 case 1 (rbar > 2A = 0), no sampling bound is needed"))
    if rbar > 2 * A:
        return Theorem2Bounds(A, rbar, "any", note="rbar > 2A: Theorem 2 case 1, every h > 0 works")
    if rbar == 2 * A:
        return Theorem2Bounds(A, rbar, "critical", h_bar=math.log(2.0) / (2 * A),
                              note="rbar = 2A: Theorem 2 case 2, every h < ln2/(2A) works")
    tb = t_bar(A, rbar)
    h_u = math.log1p(f_delay(A, rbar, tb)) / (2 * A)
    h_l1 = math.log1p(f_delay(A, rbar, tb + h_u)) / (2 * A)
    # t_bar > 1/(2A) > ln2/(2A) > h_u always (see docs/paper-notes.md), so t_bar - h_u > 0 and h_l2 > 0.
    h_l2 = math.log1p(f_delay(A, rbar, tb - h_u)) / (2 * A)
    return Theorem2Bounds(A, rbar, "bounded", h_u=h_u, h_l=max(h_l1, h_l2), h_l1=h_l1, h_l2=h_l2,
                          t_bar=tb, note="rbar < 2A: Theorem 2 case 3")


@dataclass(frozen=True)
class Proposition1:
    """Proposition 1 at one h: the two candidate d and whether ``g(h) < f*(d)``."""

    h: float
    d1: int
    d2: int
    f_star: float
    d_star: int  # the candidate attaining f*; d2 = 0 is never used (it is not an application time)
    holds: bool


def proposition1(A: float, rbar: float, h: float) -> Proposition1:
    """``e^{2Ah} - 1 < f* = max(f(d1 h), f(d2 h))``, d1 = ceil(t_bar/h), d2 = floor(t_bar/h).

    The paper states it for h in (h_l, h_u] as a sufficient test; since f rises up to t_bar and
    falls after it, the lattice {dh} peaks at d1 or d2, so the test is also necessary (for any h).
    """
    check_inputs(A, rbar, h)
    if not (A > 0 and rbar < 2 * A):
        raise InputError(f"rbar: Proposition 1 needs 0 < rbar < 2A, got A={A}, rbar={rbar}")
    tb = t_bar(A, rbar)
    d1, d2 = math.ceil(tb / h), math.floor(tb / h)
    candidates = [d for d in (d1, d2) if d >= 1]  # d2 = 0 when h > t_bar: f(0) = 0 is no candidate
    d_star = max(candidates, key=lambda d: f_delay(A, rbar, d * h))
    f_star = f_delay(A, rbar, d_star * h)
    return Proposition1(h, d1, d2, f_star, d_star, g_sampling(A, h) < f_star)


# --------------------------------------------------------------------------------------------------
# The exact stabilizable set
# --------------------------------------------------------------------------------------------------

def _root(fun, lo: float, hi: float) -> float:
    """A root of ``fun`` in [lo, hi], where ``fun(lo)`` and ``fun(hi)`` have opposite signs.

    Illinois regula falsi, with a bisection step whenever a step fails to halve the bracket, so
    the bracket shrinks at least geometrically and the result is within _XTOL + _RTOL |x|.
    """
    a, b = float(lo), float(hi)
    fa, fb = fun(a), fun(b)
    if fa == 0:
        return a
    if fb == 0:
        return b
    if (fa > 0) == (fb > 0):
        raise ArithmeticError(f"no sign change in [{lo}, {hi}]")
    width = abs(b - a)
    for _ in range(1000):
        c = b - fb * (b - a) / (fb - fa)
        if not (min(a, b) < c < max(a, b)) or abs(b - a) > 0.5 * width:
            c = 0.5 * (a + b)  # safeguard: bisect
        width = abs(b - a)
        fc = fun(c)
        if fc == 0:
            return c
        if (fc > 0) != (fb > 0):
            a, fa = b, fb
        else:
            fa *= 0.5  # Illinois: halve the stale end's value
        b, fb = c, fc
        if abs(b - a) <= _XTOL + _RTOL * abs(b):
            break
    return b


def _positive_point_near_zero(fun, start: float) -> float:
    """Halve ``start`` until ``fun > 0``; callers have proven fun'(0) > 0 and fun(0) = 0."""
    x = start
    for _ in range(2000):
        if fun(x) > 0:
            return x
        x *= 0.5
    raise ArithmeticError("no positive point near 0 (should be impossible: fun'(0) > 0)")


def d_intervals(A: float, rbar: float, d: int) -> list[tuple[float, float]]:
    """Exact open intervals of h where this d stabilizes (``math.inf`` for an unbounded end)."""
    check_inputs(A, rbar)
    if d < 1:
        raise InputError(f"d: expected an integer >= 1, got {d}")
    if A <= 0:
        return [(0.0, math.inf)]  # p_max >= 1 > p for every h
    phi = lambda h: _psi_sign(A, rbar, h, d)  # noqa: E731
    slope0 = rbar * d - 2 * A  # phi_d'(0)
    if slope0 <= 0:
        # Two sign changes (-, +, +, -) and a root at 0 that is (at least) double or has phi' < 0.
        return []
    if (rbar - 2 * A) * d >= 2 * A:
        # phi_d = (e^{(rbar-2A)dh} - e^{2Ah}) + (1 - e^{-2Adh}): both terms are > 0 for every h > 0.
        return [(0.0, math.inf)]
    return [(0.0, _upper_edge(phi, A))]


def _upper_edge(phi, A: float) -> float:
    """The one positive root of phi when phi > 0 near 0 and phi -> -inf."""
    hi = 1.0 / A
    for _ in range(2000):
        if phi(hi) < 0:
            break
        hi *= 2.0
    lo = _positive_point_near_zero(phi, hi)
    return _root(phi, lo, hi)


@dataclass(frozen=True)
class StabilizableSet:
    """The exact set of stabilizable h: open intervals, its supremum, and which d makes each part."""

    intervals: list[tuple[float, float]]  # merged; math.inf for "unbounded"
    h_star: float  # supremum (math.inf when unbounded); not attained (the intervals are open)
    by_d: list[tuple[int, float, float]] = field(default_factory=list)  # (d, lo, hi) pieces
    note: str = ""


def stabilizable_set(A: float, rbar: float) -> StabilizableSet:
    """The exact set ``{h > 0 : exists d >= 1 with p(dh) < p_max(h, d)}``."""
    bounds = theorem2(A, rbar)
    if bounds.case == "any":
        return StabilizableSet([(0.0, math.inf)], math.inf, note=bounds.note or "")
    if bounds.case == "critical":
        # d = 1 is empty; d >= 2 gives (0, hi_d) with hi_d increasing to ln2/(2A) (y^d (2-y) = 1).
        assert bounds.h_bar is not None  # set in the critical case
        return StabilizableSet([(0.0, bounds.h_bar)], bounds.h_bar, note=(
            "rbar = 2A: the union over d of (0, hi_d) is (0, ln2/(2A)); the supremum is a limit "
            "(d -> inf), no single d reaches it"))
    by_d = [(d, lo, hi) for d in bounded_d_range(A, rbar) for lo, hi in d_intervals(A, rbar, d)]
    h_star = max(hi for _, _, hi in by_d)
    return StabilizableSet([(0.0, h_star)], h_star, by_d=by_d,
                           note="rbar < 2A: every d's set is (0, hi_d), so the union is (0, max_d hi_d)")


def bounded_d_range(A: float, rbar: float) -> range:
    """All d that can attain max_d hi_d (bounded case): a finite range, proven as follows.

    With L = hi_{d0} for a good guess d0, any d with hi_d >= L has f(d hi_d) = g(hi_d) >= g(L) and
    hi_d in [L, h_u), so d hi_d lies in [t1, t2] (the two roots of f = g(L)): d in [t1/h_u, t2/L].
    """
    bounds = theorem2(A, rbar)
    assert bounds.case == "bounded" and bounds.t_bar is not None and bounds.h_u is not None
    tb, h_u = bounds.t_bar, bounds.h_u
    d_min = math.floor(2 * A / rbar) + 1
    guesses = {max(d_min, math.floor(tb / h_u)), max(d_min, math.ceil(tb / h_u))}
    L = max(d_intervals(A, rbar, d)[0][1] for d in guesses)
    t1, t2 = f_level_roots(A, rbar, g_sampling(A, L))
    lo, hi = max(d_min, math.floor(t1 / h_u)), math.ceil(t2 / L)
    lo, hi = min(lo, *guesses), max(hi, *guesses)  # the guesses belong to the range; keep them in by rounding
    if hi - lo > _MAX_D_SCAN:
        raise InputError(f"rbar: the d range to search ({hi - lo} values) is too large for A={A}")
    return range(lo, hi + 1)


def f_level_roots(A: float, rbar: float, level: float) -> tuple[float, float]:
    """Bounded case: the t1 <= t_bar <= t2 with f(t) = level, for 0 < level; a level at or above
    f(t_bar) (possible by rounding at h ~ h_u) gives t1 = t2 = t_bar."""
    tb = t_bar(A, rbar)
    fun = lambda t: f_delay(A, rbar, t) - level  # noqa: E731
    if not level > 0:
        raise ValueError("level must be > 0")
    if fun(tb) <= 0:
        return tb, tb
    t_hi = tb * 2.0
    while fun(t_hi) > 0:  # f(t) <= e^{-(2A-rbar)t} -> 0, so this ends
        t_hi *= 2.0
    return _root(fun, 0.0, tb), _root(fun, tb, t_hi)


# --------------------------------------------------------------------------------------------------
# The best application time for a given h
# --------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class BestD:
    """For one h: the d with the largest margin ``p_max(h, d) - p(dh)`` (None when no d works)."""

    h: float
    stabilizable: bool
    d: int | None
    margin: float | None
    p: float | None = None
    p_max: float | None = None
    d_range: tuple[int, int | None] | None = None  # the stabilizing d (None upper end = unbounded)
    note: str = ""


def margin(A: float, rbar: float, h: float, d: int) -> float:
    """``p_max(h, d) - p(dh)`` with the scalar closed forms."""
    return p_max_exp(A, h, d) - dropout_exp(rbar, d, h)


def best_d(A: float, rbar: float, h: float) -> BestD:
    """The integer d >= 1 that maximises the margin at this h.

    The stabilizing d form one integer range (``dh`` in (t1, t2), or a half-line when rbar >= 2A),
    and on it the margin m(u) = 1/(c e^{2Au} + 1) - e^{-rbar u}, u = dh, c = e^{2Ah} - 1, is unimodal:
    m'(u) > 0 iff R(u) = rbar (c e^{2Au} + 1)^2 e^{-(rbar+2A)u} / (2Ac) > 1, and log R is convex in u
    (its slope 2A(2c e^{2Au}/(c e^{2Au} + 1) - 1 - rbar/2A) increases), so m has at most a maximum
    followed by a minimum (rbar < 2A; the minimum lies where m < 0) or just a maximum (rbar >= 2A).
    An integer ternary search over that range therefore finds the argmax.
    """
    check_inputs(A, rbar, h)
    if A <= 0:
        return BestD(h, True, None, None, note=(
            "A <= 0: every d stabilizes and the margin keeps growing with d (p -> 0, p_max >= 1), "
            "so there is no best d"))
    level = g_sampling(A, h)
    if rbar < 2 * A:
        if level >= f_delay(A, rbar, t_bar(A, rbar)):
            return BestD(h, False, None, None, note="h >= h_u: no d stabilizes")
        t1, t2 = f_level_roots(A, rbar, level)
        d_lo, d_hi = max(1, math.floor(t1 / h)), math.ceil(t2 / h)
        while d_lo <= d_hi and not stabilizing(A, rbar, h, d_lo):  # rounding at the ends: a step or two
            d_lo += 1
        while d_hi >= d_lo and not stabilizing(A, rbar, h, d_hi):
            d_hi -= 1
        if d_lo > d_hi:
            return BestD(h, False, None, None, note="h >= h_star: no integer d stabilizes")
        return _pick(A, rbar, h, _argmax_unimodal(lambda d: margin(A, rbar, h, d), d_lo, d_hi),
                     (d_lo, d_hi))
    # rbar >= 2A: f increases, so the stabilizing d are those above t1/h (critical: none if g >= 1).
    if rbar == 2 * A and level >= 1.0:
        return BestD(h, False, None, None, note="rbar = 2A and h >= ln2/(2A): no d stabilizes")
    hi = 1
    while not stabilizing(A, rbar, h, hi):  # stabilizing is monotone in d here: double, then bisect
        hi *= 2
    lo = hi // 2
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if stabilizing(A, rbar, h, mid) else (mid, hi)
    d_first = hi
    # p_max(d) decreases in d and bounds the margin: no d with p_max(d) < margin(d_first) can win.
    m_first, top = margin(A, rbar, h, d_first), d_first
    while p_max_exp(A, h, top) >= m_first:
        top = 2 * top
    return _pick(A, rbar, h, _argmax_unimodal(lambda d: margin(A, rbar, h, d), d_first, top), (d_first, None))


def _argmax_unimodal(fun, lo: int, hi: int) -> list[int]:
    """Integer ternary search for the maximum of a unimodal ``fun`` on [lo, hi]; returns the last
    few candidates (checked exhaustively by the caller)."""
    while hi - lo > 8:
        m1 = lo + (hi - lo) // 3
        m2 = hi - (hi - lo) // 3
        if fun(m1) < fun(m2):
            lo = m1 + 1
        else:
            hi = m2
    return list(range(lo, hi + 1))


def _pick(A: float, rbar: float, h: float, cands: list[int], d_range: tuple[int, int | None]) -> BestD:
    margins = [margin(A, rbar, h, d) for d in cands]
    i = int(np.argmax(margins))
    d = cands[i]
    return BestD(h, True, d, margins[i], p=dropout_exp(rbar, d, h), p_max=p_max_exp(A, h, d),
                 d_range=d_range)
