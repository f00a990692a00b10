"""The stabilizable sampling periods of any plant under any delay distributions (the open question
of the paper's Remark after Theorem 4: "for the general vector system, it is an open question on how
to calculate the sampling period bounds").

For sampling period h and application time dh the loop is stabilizable iff (Lemma 1, Lemma 2)

    p(dh) = prod_i (1 - F_i(dh))  <  p_max(A_h, B_h, d),      (A_h, B_h) = ZOH(A, B, h)

so for each d = 1..d_max this module scans h over (0, h_max], finds where the margin
``p_max - p`` changes sign and refines every edge by bisection. The answer is a union of open
intervals with the d that makes each part stabilizable.

How each point is decided (all through the design core, never re-derived here):
* A_h Schur stable: stabilizable for every p (``p_max`` says "trivial-stable");
* scalar plant: ``p_max`` closed form (Theorem 1);
* decoupled plant (diagonal A and B): Theorem 4, the minimum of the scalar closed forms;
* otherwise: the design core's certified test (``controller.design.pmax.certified_test``) on the
  unstable part at ``p = p(dh)`` (a gain with mean-square radius < 1, or a Collatz-Wielandt proof
  that no gain has one). Because the stabilizable dropout rates form an interval ``[0, p_max)``,
  this is exactly the sign of ``p_max - p``, at one test instead of a whole bisection on p. What one
  test found (boundary eigenvector, Riccati solution) starts the next test at the same d: the scan
  and the edge bisections move in small steps of h. An undecided test (p within rounding of p_max)
  counts as not stabilizable and is listed.

Resolution: an interval narrower than the grid spacing can fall between two grid points and be
missed; edges are refined to ``edge_tol``. A set that reaches h_max is reported as truncated there,
and one that is still stabilizable at the smallest probed h (``h_max * 1e-6``) is reported from 0.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from controller.design import pmax
from controller.design.pmax import p_max, p_max_decoupled
from sdnloop.discretize import discretize
from sdnloop.distributions import DelayDistribution, dropout_probability
from sdnloop.errors import InputError
from sdnloop.matrices import check_shape, parse_matrix

SMALLEST_H_FRACTION = 1e-6  # the smallest probed h, as a fraction of h_max


@dataclass(frozen=True)
class Verdict:
    """One (h, d): is p(dh) < p_max, the margin when it is cheap to know, and how it was decided."""

    stabilizable: bool
    margin: float | None
    p: float
    method: str
    undecided: bool = False


@dataclass(frozen=True)
class HInterval:
    """A merged open interval (lo, hi) of stabilizable h and the d whose own intervals make it up."""

    lo: float
    hi: float
    d: list[int]
    from_zero: bool = False  # stabilizable down to the smallest probed h, reported from 0
    truncated: bool = False  # still stabilizable at h_max: the true upper edge is >= h_max


@dataclass(frozen=True)
class HSet:
    intervals: list[HInterval]
    by_d: dict[int, list[tuple[float, float]]]
    h_star: float | None  # supremum; None when the set is empty or reaches h_max (then >= h_max)
    h_max: float
    d_max: int
    evaluations: int
    methods: list[str] = field(default_factory=list)
    note: str = ""
    undecided: list[tuple[int, float]] = field(default_factory=list)  # counted as not stabilizable


class MarginEvaluator:
    """``verdict(h, d)`` for one plant and one set of flows, counting the evaluations."""

    def __init__(self, A, B, dists: Sequence[DelayDistribution]):
        self.A = parse_matrix(A, "A")
        check_shape(self.A, "A", square=True)
        self.B = parse_matrix(B, "B")
        check_shape(self.B, "B", rows=self.A.shape[0])
        if not dists:
            raise InputError("flows: expected at least one delay distribution (m >= 1)")
        self.dists = list(dists)
        n = self.A.shape[0]
        self.decoupled = (n > 1 and self.B.shape == (n, n) and _is_diagonal(self.A) and _is_diagonal(self.B))
        self.evaluations = 0
        self.methods: set[str] = set()
        self.undecided: list[tuple[int, float]] = []  # (d, h) the certified test could not decide
        self._hints: dict[int, pmax.TestHint] = {}  # d -> what the last test at this d found

    def verdict(self, h: float, d: int) -> Verdict:
        self.evaluations += 1
        a_h, b_h = discretize(self.A, self.B, h)
        p = float(dropout_probability(self.dists, d * h))
        v = self._decide(a_h, b_h, p, d)
        self.methods.add(v.method)
        if v.undecided:
            self.undecided.append((d, h))
        return v

    def _decide(self, a_h: np.ndarray, b_h: np.ndarray, p: float, d: int) -> Verdict:
        if self.A.shape[0] == 1:
            res = p_max(a_h, b_h, d)
            if res.method == "trivial-stable":
                return Verdict(True, res.p_max - p, p, res.method)
            return Verdict(p < res.p_max, res.p_max - p, p, res.method)
        if self.decoupled:
            pm = p_max_decoupled(np.diag(a_h), np.diag(b_h), d)
            if np.all(np.abs(np.diag(a_h)) < 1.0):
                return Verdict(True, pm - p, p, "trivial-stable")
            return Verdict(p < pm, pm - p, p, "decoupled (Theorem 4)")
        # None = undecided (p within rounding of p_max, or budgets exhausted): "p < p_max" is not
        # established, so the point counts as not stabilizable. The boundary found at the last h for this
        # d starts the next test's Newton (neighbouring h have nearby boundary eigenvectors).
        test = pmax.certified_test(a_h, b_h, p, d, hint=self._hints.get(d))
        if test.hint is not None:
            self._hints[d] = test.hint
        if test.method == "trivial-stable":
            return Verdict(True, 1.0 - p, p, "trivial-stable")
        return Verdict(test.stabilizable is True, None, p, "certified test", test.stabilizable is None)


def _is_diagonal(m: np.ndarray) -> bool:
    return bool(np.all(m == np.diag(np.diag(m))))


def stabilizable_h_set(A, B, dists: Sequence[DelayDistribution], *, d_max: int = 10, h_max: float = 2.0,
                       grid: int = 48, edge_tol: float | None = None) -> HSet:
    """The set of h in (0, h_max] at which some d in 1..d_max stabilizes the loop.

    ``grid``: h points per d (plus a geometric tail towards 0); ``edge_tol``: absolute accuracy of
    every edge (default ``1e-12 h_max`` when margins are closed forms, ``1e-5 h_max`` otherwise).
    """
    _check_scan(d_max, h_max, grid, edge_tol)
    ev = MarginEvaluator(A, B, dists)
    cheap = ev.A.shape[0] == 1 or ev.decoupled
    tol = edge_tol if edge_tol is not None else h_max * (1e-12 if cheap else 1e-5)
    hs = _grid(h_max, grid)
    by_d: dict[int, list[tuple[float, float]]] = {}
    for d in range(1, d_max + 1):
        def stabilizes(h: float, d: int = d) -> bool:
            return ev.verdict(h, d).stabilizable

        pieces = _scan_one_d(stabilizes, hs, tol)
        by_d[d] = [(lo, hi) for lo, hi, _, _ in pieces]
    intervals = _merge(by_d, hs, h_max)
    reaches = any(iv.truncated for iv in intervals)
    h_star = None if (not intervals or reaches) else max(iv.hi for iv in intervals)
    note = ""
    if not intervals:
        note = f"no h in (0, {h_max:g}] is stabilizable with d <= {d_max}"
    elif reaches:
        note = f"the set reaches h_max = {h_max:g}: h_star >= {h_max:g} (raise --h-max)"
    if ev.undecided:
        note = (note + "; " if note else "") + (
            f"{len(ev.undecided)} point(s) undecided by the certified test (counted as not stabilizable), "
            f"smallest h {min(h for _, h in ev.undecided):.3g}")
    return HSet(intervals, by_d, h_star, h_max, d_max, ev.evaluations, sorted(ev.methods), note,
                undecided=sorted(ev.undecided))


def _check_scan(d_max: int, h_max: float, grid: int, edge_tol: float | None) -> None:
    if isinstance(d_max, bool) or not isinstance(d_max, int) or d_max < 1:
        raise InputError(f"d_max: expected an integer >= 1, got {d_max!r}")
    if not (isinstance(h_max, int | float) and math.isfinite(h_max) and h_max > 0):
        raise InputError(f"h_max: expected a finite number > 0, got {h_max!r}")
    if isinstance(grid, bool) or not isinstance(grid, int) or grid < 4:
        raise InputError(f"grid: expected an integer >= 4, got {grid!r}")
    if edge_tol is not None and not (math.isfinite(edge_tol) and edge_tol > 0):
        raise InputError(f"edge_tol: expected a finite number > 0, got {edge_tol!r}")


def _grid(h_max: float, n: int) -> np.ndarray:
    """n evenly spaced points up to h_max, plus a geometric tail from the first one down to 1e-6 h_max."""
    linear = np.linspace(h_max / n, h_max, n)
    tail = np.geomspace(h_max * SMALLEST_H_FRACTION, h_max / n, 8, endpoint=False)
    return np.concatenate([tail, linear])


def _scan_one_d(ok: Callable[[float], bool], hs: np.ndarray,
                tol: float) -> list[tuple[float, float, bool, bool]]:
    """Open intervals (lo, hi, from_zero, truncated) where ``ok`` holds, edges refined by bisection."""
    signs = [ok(float(h)) for h in hs]
    out: list[tuple[float, float, bool, bool]] = []
    start: float | None = None
    from_zero = False
    for i, s in enumerate(signs):
        if s and start is None:
            if i == 0:
                start, from_zero = 0.0, True
            else:
                start, from_zero = _edge(ok, float(hs[i - 1]), float(hs[i]), tol), False
        elif not s and start is not None:
            out.append((start, _edge(ok, float(hs[i - 1]), float(hs[i]), tol), from_zero, False))
            start = None
    if start is not None:
        out.append((start, float(hs[-1]), from_zero, True))
    return out


def _edge(ok: Callable[[float], bool], a: float, b: float, tol: float) -> float:
    """Bisection between a and b, where ``ok`` differs; returns the midpoint of the final bracket."""
    sa = ok(a)
    for _ in range(200):
        if b - a <= tol:
            break
        mid = 0.5 * (a + b)
        if mid in (a, b):
            break
        if ok(mid) == sa:
            a = mid
        else:
            b = mid
    return 0.5 * (a + b)


def _merge(by_d: dict[int, list[tuple[float, float]]], hs: np.ndarray, h_max: float) -> list[HInterval]:
    """Union of the per-d open intervals (touching ends stay apart: the shared point is not in either)."""
    pieces = sorted((lo, hi, d) for d, ivs in by_d.items() for lo, hi in ivs)
    merged: list[list] = []
    for lo, hi, d in pieces:
        if merged and lo < merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], hi)
            merged[-1][2].add(d)
        else:
            merged.append([lo, hi, {d}])
    return [HInterval(lo, hi, sorted(ds), from_zero=(lo == 0.0), truncated=(hi >= float(hs[-1])))
            for lo, hi, ds in merged]
