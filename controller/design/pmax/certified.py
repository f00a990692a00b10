"""One ``p`` instead of ``p_max``: decide ``p < p_max`` with a certificate either way.

Used by :mod:`controller.design.hset`. The pieces of :mod:`.boundary` and :mod:`.riccati_oracle`
decide it: Lemma 1's gain at ``p`` (radius < 1), or a Collatz-Wielandt bound at the eigenvector of
``T_p``; a boundary estimate only chooses which to look for.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import eigh

from controller.design.pmax.boundary import HomogeneousMap, boundaries, eigen_at, mode_starts, upper_bound_at
from controller.design.pmax.riccati_oracle import (
    compress_inputs,
    gain_at,
    p0_solution,
    radius_of,
    riccati_chain,
    stabilizable,
    unstable_part,
)
from controller.design.riccati import (
    check_loop_inputs,
)


@dataclass(frozen=True)
class TestHint:
    """What one :func:`certified_test` leaves for the next one on a nearby plant, in the plant's own
    coordinates (so a change of Schur basis between plants does not matter): the boundary eigenvector
    ``x`` and its ``p_star``, and Lemma 1's solution ``riccati`` at the last p tested (either may be
    None). Only starting points: every verdict is certified afresh."""

    x: np.ndarray | None = None
    p_star: float | None = None
    riccati: np.ndarray | None = None


@dataclass(frozen=True)
class StabilityTest:
    """Is the loop stabilizable at this one ``p``, with the evidence.

    ``stabilizable``: True (a gain with mean-square radius ``radius`` < 1), False (``bound``: every
    gain has mean-square radius >= bound, a Collatz-Wielandt bound > 1, or no input reaches an
    unstable mode), None (undecided: p within rounding of p_max, or budgets exhausted). ``boundary``:
    the estimate of p_max used (None if none was computed); ``gain``: with True, the certifying gain
    (q x n, on the predicted state of the whole plant, zero on the stable modes); ``hint``: starting
    points for the test of a nearby plant (:class:`TestHint`).
    """

    stabilizable: bool | None
    p: float
    method: str
    radius: float | None = None
    bound: float | None = None
    boundary: float | None = None
    gain: np.ndarray | None = None
    hint: TestHint | None = None


def certified_test(A_h, B_h, p: float, d: int, *, hint: TestHint | None = None) -> StabilityTest:
    """Decide ``p < p_max(A_h, B_h, d)`` with a certificate either way, without computing p_max.

    On the unstable part (``unstable_part``), certificates are looked for in this order:
    1. from ``hint`` (a nearby plant's test): Newton-Kleinman at p from its Riccati solution (a gain
       with mean-square radius < 1), and the eigenvector of T_p near its boundary eigenvector (a
       Collatz-Wielandt bound > 1);
    2. the boundary ``T_p*(X) = X`` by Newton (from the hint, else a quick start from the p = 0
       solution, else the thorough power-iteration start). Any PSD boundary eigenvector has
       p* >= p_max, so for p > p* a Collatz-Wielandt bound at p is looked for; for p < p*, Lemma 1's
       gain at p by continuation from p = 0 (if that fails, p* may be a non-dominant boundary, and the
       thorough start is tried);
    3. the plain Riccati test ``stabilizable`` at p (a gain, a Collatz-Wielandt bound on its iterate,
       or undecided).
    The estimate p* only chooses which certificate to look for; the verdict rests on the certificate.
    """
    a, b, p, d, _, _ = check_loop_inputs(A_h, B_h, p, d)
    t_u, b_u, z = unstable_part(a, b)
    n_u = t_u.shape[0]
    if n_u == 0:
        rho = float(np.max(np.abs(np.linalg.eigvals(a)))) if a.size else 0.0
        return StabilityTest(True, p, "trivial-stable", radius=rho * rho)
    rho_u = float(np.max(np.abs(np.linalg.eigvals(t_u))))
    b_r, _ = compress_inputs(b_u)
    if p >= 1.0 or b_r.shape[1] == 0:  # no input ever reaches the unstable modes: radius rho_u^2 >= 1
        return StabilityTest(False, p, "no input", bound=rho_u * rho_u)
    z_u = z[:, a.shape[0] - n_u:]
    if n_u > 20:
        return _riccati_test(t_u, b_u, z_u, p, d, "Riccati test")
    hom = HomogeneousMap(t_u, b_r, d)
    hint = hint or TestHint()

    def into(m):  # plant coordinates -> this unstable part's Schur coordinates
        return None if m is None else z_u.T @ np.asarray(m, dtype=float) @ z_u

    def out(m):
        return z_u @ m @ z_u.T

    def yes(radius, riccati, k_u, method, p_star=hint.p_star, x=hint.x):
        # the lifted gain [0, K_u] Z' gives the whole loop the radius max(radius, rho(T_s)^2)
        return StabilityTest(True, p, method, radius=radius, boundary=p_star, gain=k_u @ z_u.T,
                             hint=TestHint(x, p_star, out(riccati)))

    def no(bound, method, p_star=hint.p_star, x=hint.x):
        return StabilityTest(False, p, method, bound=bound, boundary=p_star,
                             hint=TestHint(x, p_star, hint.riccati))

    ric_hint, x_hint = into(hint.riccati), into(hint.x)
    if x_hint is not None and hint.x is not None \
            and not np.trace(x_hint) > 1e-9 * max(np.trace(hint.x), 1e-300):
        x_hint = None  # the hint's eigenvector lies (almost) in this plant's stable part
    if ric_hint is not None:
        found = gain_at(t_u, b_u, d, p, ric_hint)
        if found is not None:
            radius = radius_of(t_u, b_u, d, p, found[1])
            if radius < 1.0:
                return yes(radius, found[0], found[1], "Newton-Kleinman from a nearby solution")
    if x_hint is not None and hint.p_star is not None and p > hint.p_star:
        x_p = eigen_at(hom, x_hint, p)
        bound = -np.inf if x_p is None else hom.lower_bound(x_p, p)
        if bound > 1.0:
            return no(bound, "Collatz-Wielandt near a nearby boundary eigenvector")
    p0 = p0_solution(t_u, b_u, d)
    if p0 is None:
        return _riccati_test(t_u, b_u, z_u, p, d, "Riccati test")
    if rho_u <= 1.0 + 1e-12:  # marginal modes only: p_max = 1
        chain = riccati_chain(t_u, b_u, d, p, 1.0, p0)
        if chain is not None and chain[0] < 1.0:
            return yes(chain[0], chain[2], chain[1], "Riccati continuation", 1.0, None)
        return _riccati_test(t_u, b_u, z_u, p, d, "Riccati test")
    fallback = "Riccati test"
    tried: list[float] = []
    for found in boundaries(hom, p0, x_hint, hint.p_star):
        if found is None or any(abs(found[1] - q) <= 1e-13 for q in tried):
            continue
        x, p_star, _ = found
        tried.append(p_star)
        x_out = out(x)
        if p > p_star:  # p_star >= p_max for any PSD boundary eigenvector: look for a "no"
            bound = upper_bound_at(hom, x, p)
            if bound > 1.0:
                return no(bound, "Collatz-Wielandt at the boundary eigenvector", p_star, x_out)
        elif p < p_star:
            chain = riccati_chain(t_u, b_u, d, p, p_star, p0)
            if chain is not None and chain[0] < 1.0:
                return yes(chain[0], chain[2], chain[1], "Riccati continuation", p_star, x_out)
        # no certificate: p within rounding of p_star, or p_star is a non-dominant boundary
        estimates = ", ".join(f"{q:.12g}" for q in tried)
        fallback = f"Riccati test (boundary estimates {estimates} gave no certificate)"
    if not tried:  # no boundary found: the eigenvector of T_p itself, from the same quick starts
        for start in [p0 / np.trace(p0), *mode_starts(t_u)]:
            x_p = eigen_at(hom, start, p)
            bound = -np.inf if x_p is None else hom.lower_bound(x_p, p)
            if bound > 1.0:
                return no(bound, "Collatz-Wielandt at the eigenvector of T_p")
    return _riccati_test(t_u, b_u, z_u, p, d, fallback)


def _riccati_test(t_u, b_u, z_u, p: float, d: int, method: str) -> StabilityTest:
    ok, info, k_u, _ = stabilizable(t_u, b_u, p, d)
    if ok:
        return StabilityTest(True, p, method, radius=float(info), gain=k_u @ z_u.T)
    return StabilityTest(False if info is True else None, p, method)


def collatz_wielandt_lower_bound(A_h, B_h, p: float, d: int, X) -> float:
    """A lower bound on the mean-square radius of EVERY gain at ``p``: the largest ``lam`` with
    ``T(X) >= lam X`` for the PSD ``X > 0`` given, ``T(X) = min_K L_K(X)`` (the Riccati map with
    ``Q = R = 0``). If it exceeds 1, no gain stabilizes (``L_K^j(X) >= lam^j X`` for all K)."""
    a, b, p, d, _, _ = check_loop_inputs(A_h, B_h, p, d)
    x = np.asarray(X, dtype=float)
    bd = np.linalg.matrix_power(a, d) @ b
    c = p * (1.0 - p)
    phi = (1 - p) ** 2 * (b.T @ x @ b) + c * (bd.T @ x @ bd)
    k = -np.linalg.lstsq(phi, (1 - p) * (b.T @ x @ a), rcond=None)[0]
    acl, noise = a + (1 - p) * b @ k, bd @ k
    y = acl.T @ x @ acl + c * (noise.T @ x @ noise)
    return float(eigh(0.5 * (y + y.T), x, eigvals_only=True)[0])
