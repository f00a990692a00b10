"""Impairments beyond i.i.d.: correlated delays and bursty loss on a flow, in netem's terms.

    delay   d_k = G^{-1}(Phi(z_k)),   z_k = rho z_{k-1} + sqrt(1 - rho^2) e_k,   e_k ~ N(0, 1)
    loss    s_k = a Markov chain (Gilbert-Elliott, or netem's 4-state model); copy k lost w.p. l(s_k)

The paper's model (Section II) has i.i.d. delays; real paths are bursty. A flow may add:

- ``correlation = rho`` (0 <= rho < 1): consecutive copies' delays are dependent through a Gaussian
  copula, so each delay keeps its law ``G`` exactly (netem's ``delay ... CORR%`` correlates by
  blending draws, which changes the law); Spearman's rank correlation of ``d_k, d_{k+j}`` is
  ``(6/pi) arcsin(rho^j / 2)``.
- ``loss_model``: ``gemodel:p=P,r=R[,bad=B][,good=G]`` (netem ``loss gemodel p r 1-h 1-k``: the chain
  goes Good -> Bad w.p. ``p``, Bad -> Good w.p. ``r``; a copy is lost w.p. ``bad`` = 1-h in Bad (1 by
  default) and ``good`` = 1-k in Good (0)), or ``state:p13=..,p31=..[,p32=..][,p23=..][,p14=..]``
  (netem ``loss state``: states 1 gap reception, 2 burst reception, 3 burst loss, 4 isolated
  loss; a copy is lost when the chain enters 3 or 4). The delay spec's own ``loss`` must then be 0.

Every flow stays a law for the design: its marginal ``F_i(t) = (1 - pi_loss) G(t)``, ``pi_loss`` the
chain's stationary loss, so ``p = prod_i (1 - F_i(dh))`` is the marginal dropout rate; what changes is
the dependence across ``k``, which ``check`` takes into account (:func:`dependence_time`).
A flow's draws come in blocks (:mod:`pathsim.draws`); each block starts the chain and the copula from
their stationary laws, so the dependence is cut at block edges (every 256 copies), never the law.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from scipy import special

from sdnloop.distributions import DelayDistribution
from sdnloop.errors import InputError
from sdnloop.matrices import parse_number


@dataclass(frozen=True)
class MarkovLoss:
    """A loss chain: ``transition[s]`` the next-state probabilities, ``lost[s]`` the loss probability
    of a copy whose chain is in ``s`` after its step; ``spec`` the canonical text."""

    transition: np.ndarray
    lost: np.ndarray
    spec: str

    @property
    def stationary(self) -> np.ndarray:
        """The chain's stationary law ``pi = pi P`` on the states reachable from state 0 (Good, or
        netem's state 1, where netem starts): a state the chain cannot reach gets no mass."""
        n = self.transition.shape[0]
        reach, todo = {0}, [0]
        while todo:
            s = todo.pop()
            for nxt in np.flatnonzero(self.transition[s] > 0):
                if int(nxt) not in reach:
                    reach.add(int(nxt))
                    todo.append(int(nxt))
        r = sorted(reach)
        sub = self.transition[np.ix_(r, r)]
        a = np.vstack([sub.T - np.eye(len(r)), np.ones(len(r))])
        b = np.zeros(len(r) + 1)
        b[-1] = 1.0
        pi = np.zeros(n)
        pi[r] = np.clip(np.linalg.lstsq(a, b, rcond=None)[0], 0.0, None)
        return pi / pi.sum()

    @property
    def loss_rate(self) -> float:
        """The stationary probability that a copy is lost."""
        return float(np.clip(self.stationary @ self.lost, 0.0, 1.0))

    def sample_lost(self, rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
        """Loss indicators of ``shape[0]`` consecutive copies (axis 0), independent chains along the
        other axes, each started from the stationary law."""
        n_states = self.transition.shape[0]
        rest = shape[1:]
        cum = np.cumsum(self.transition, axis=1)
        cum[:, -1] = 1.0
        state = np.minimum(np.searchsorted(np.cumsum(self.stationary), rng.random(rest), side="right"),
                           n_states - 1)
        lost = np.empty(shape, dtype=bool)
        for k in range(shape[0]):
            u = rng.random(rest)
            state = np.minimum((u[..., None] > cum[state]).sum(axis=-1), n_states - 1)
            lost[k] = rng.random(rest) < self.lost[state]
        return lost


def gilbert_elliott(p: float, r: float, bad: float = 1.0, good: float = 0.0) -> MarkovLoss:
    """netem ``loss gemodel p r 1-h 1-k``: states Good (0) and Bad (1)."""
    spec = f"gemodel:p={_fmt(p)},r={_fmt(r)}" + (f",bad={_fmt(bad)}" if bad != 1 else "") + (
        f",good={_fmt(good)}" if good != 0 else "")
    return MarkovLoss(np.array([[1 - p, p], [r, 1 - r]]), np.array([good, bad]), spec)


def four_state(p13: float, p31: float, p32: float = 0.0, p23: float = 0.0, p14: float = 0.0) -> MarkovLoss:
    """netem ``loss state p13 p31 p32 p23 p14``: 1 gap reception, 2 burst reception, 3 burst loss,
    4 isolated loss (entered from 1, left to 1 at the next copy)."""
    t = np.array([[1 - p13 - p14, 0.0, p13, p14],
                  [0.0, 1 - p23, p23, 0.0],
                  [p31, p32, 1 - p31 - p32, 0.0],
                  [1.0, 0.0, 0.0, 0.0]])
    spec = "state:" + ",".join(f"{n}={_fmt(v)}" for n, v in
                               (("p13", p13), ("p31", p31), ("p32", p32), ("p23", p23), ("p14", p14)) if v)
    return MarkovLoss(t, np.array([0.0, 0.0, 1.0, 1.0]), spec)


_LOSS_FORMS = {"gemodel": ("gemodel:p=P,r=R[,bad=B][,good=G]", ("p", "r"), ("bad", "good")),
               "state": ("state:p13=P,p31=P[,p32=P][,p23=P][,p14=P]", ("p13", "p31"), ("p32", "p23", "p14"))}


def parse_loss_model(spec: str, where: str = "loss_model") -> MarkovLoss:
    """``gemodel:...`` or ``state:...`` (see the module's docstring), or one line naming what is wrong."""
    kind, _, rest = str(spec).strip().partition(":")
    if kind not in _LOSS_FORMS:
        raise InputError(f"{where}: unknown loss model {kind[:40]!r}; expected "
                         f"{' or '.join(form for form, _, _ in _LOSS_FORMS.values())}")
    form, required, optional = _LOSS_FORMS[kind]
    values: dict[str, float] = {}
    for item in filter(None, (s.strip() for s in rest.split(","))):
        name, eq, text = item.partition("=")
        name = name.strip()
        if not eq or name not in (*required, *optional):
            raise InputError(f"{where}: unexpected {item[:40]!r}; expected {form}")
        value = parse_number(text, f"{where}: {name}")
        if not 0.0 <= value <= 1.0:
            raise InputError(f"{where}: {name}: expected a probability in [0, 1], got {text.strip()[:40]}")
        values[name] = value
    missing = [n for n in required if n not in values]
    if missing:
        raise InputError(f"{where}: missing {', '.join(missing)}; expected {form}")
    model = gilbert_elliott(**values) if kind == "gemodel" else four_state(**values)
    rows = model.transition.sum(axis=1)
    if np.any(model.transition < 0) or not np.allclose(rows, 1.0):
        raise InputError(f"{where}: the probabilities out of one state add up to more than 1 ({spec[:60]!r})")
    if model.loss_rate >= 1.0:
        raise InputError(f"{where}: every copy would be lost ({spec[:60]!r})")
    return model


@dataclass(frozen=True)
class FlowProcess:
    """The delays of one flow over consecutive copies: the delivered law ``base`` (its own ``loss``
    0 when ``loss_model`` is set), the copula correlation ``rho`` and the loss chain."""

    base: DelayDistribution
    rho: float = 0.0
    loss_model: MarkovLoss | None = None

    @property
    def marginal(self) -> DelayDistribution:
        """One copy's law: the delivered law with the stationary loss (what the design uses)."""
        if self.loss_model is None:
            return self.base
        return replace(self.base, loss=self.loss_model.loss_rate)

    @property
    def iid(self) -> bool:
        return self.rho == 0 and self.loss_model is None

    @property
    def spec(self) -> str:
        """The delay law's spec, with the impairments (for reports)."""
        extra = ([f"correlation={_fmt(self.rho)}"] if self.rho else []) + (
            [f"loss_model={self.loss_model.spec}"] if self.loss_model is not None else [])
        return self.base.spec + ("; " + "; ".join(extra) if extra else "")

    def lag(self, threshold: float = 0.01) -> int:
        """Copies apart after which two copies' delays and losses are as good as independent: the
        copula's ``rho^j`` and the chain's second eigenvalue ``|lambda_2|^j`` below ``threshold``.
        A test that assumes independent copies uses every ``lag``-th copy."""
        lags = [1]
        if self.rho > 0:
            lags.append(math.ceil(math.log(threshold) / math.log(self.rho)))
        if self.loss_model is not None:
            lam = np.sort(np.abs(np.linalg.eigvals(self.loss_model.transition)))[-2]
            if lam > 0:
                lags.append(math.ceil(math.log(threshold) / math.log(min(float(lam), 1 - 1e-12))))
        return max(lags)

    def sample(self, rng: np.random.Generator, size: int | tuple[int, ...] = 1) -> np.ndarray:
        """Delays of consecutive copies along axis 0 (``inf``: lost), independent along the others."""
        if self.iid:
            return self.base.sample(rng, size)
        shape = (size,) if isinstance(size, int) else tuple(size)
        if self.rho > 0:
            z = np.empty(shape)
            z[0] = rng.standard_normal(shape[1:])
            s = math.sqrt(1.0 - self.rho * self.rho)
            for k in range(1, shape[0]):
                z[k] = self.rho * z[k - 1] + s * rng.standard_normal(shape[1:])
            delays = self.base.delivered_quantile(special.ndtr(z))
        else:
            delays = replace(self.base, loss=0.0).sample(rng, shape)
        delays = np.minimum(np.asarray(delays, dtype=float), np.finfo(float).max)
        if self.loss_model is not None:
            delays[self.loss_model.sample_lost(rng, shape)] = np.inf
        elif self.base.loss > 0:
            delays[rng.random(shape) < self.base.loss] = np.inf
        return delays


def flow_process(dist: DelayDistribution, correlation: float = 0.0, loss_model: str | None = None,
                 where: str = "flow") -> FlowProcess:
    """The process of a flow from its scenario fields (validated, one line on a bad one)."""
    if not 0.0 <= correlation < 1.0:
        raise InputError(f"{where}: correlation: expected a number in [0, 1), got {correlation!r}")
    chain = None
    if loss_model is not None:
        chain = parse_loss_model(loss_model, f"{where}: loss_model")
        if dist.loss > 0:
            raise InputError(f"{where}: give the loss either in the delay spec (loss=...) or as a "
                             "loss_model, not both")
    return FlowProcess(dist, float(correlation), chain)


def dependence_time(processes: list[FlowProcess], deadline: float, seed: int = 0,
                    steps: int = 4096, chains: int = 64) -> float:
    """``tau = 1 + 2 sum_j corr(I_k, I_{k+j})`` of the dropout indicator ``I_k`` (no copy of ``k``
    delivered by ``deadline``), from ``chains`` runs of ``steps`` copies of the flows' own model
    (fixed seed; Geyer's initial positive sequence ends the sum): the variance of a run's dropout
    rate is ``tau`` times the Bernoulli one. 1 for i.i.d. flows."""
    if all(pr.iid for pr in processes):
        return 1.0
    rng = np.random.default_rng([seed, 4242])
    drop = np.ones((steps, chains), dtype=bool)
    for pr in processes:
        drop &= ~(pr.sample(rng, (steps, chains)) <= deadline)
    x = drop.astype(float) - drop.mean()
    if not x.any():
        return 1.0
    f = np.fft.rfft(x, 2 * steps, axis=0)
    acf = np.fft.irfft(f * np.conj(f), axis=0)[:steps].sum(axis=1)
    rho = acf / acf[0]
    tau = -1.0
    for m in range(steps // 2 - 1):  # Gamma_m = rho_2m + rho_2m+1, summed while positive
        gamma = rho[2 * m] + rho[2 * m + 1]
        if gamma <= 0:
            break
        tau += 2.0 * gamma
    return max(float(tau), 1.0)


def _fmt(x: float) -> str:
    return f"{x:.10g}"


def describe(process: Any) -> str:
    """A flow's impairments in words, for reports."""
    if not isinstance(process, FlowProcess) or process.iid:
        return "i.i.d."
    parts = []
    if process.rho:
        parts.append(f"delay correlation {process.rho:g}")
    if process.loss_model is not None:
        parts.append(f"loss {process.loss_model.spec} (stationary {process.loss_model.loss_rate:.4g})")
    return ", ".join(parts)
