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
- ``reorder = P`` with ``reorder_delay = "SPEC"``: a copy takes the second law ``G2`` w.p. ``P``
  (netem ``reorder P% gap 1`` is the case ``G2 = const:value=0``), so its law is the mixture
  ``(1 - P) G + P G2``, still i.i.d.; later copies overtake earlier ones.
- ``duplicate = P``: a copy is delivered twice w.p. ``P`` (netem ``duplicate P%``), the duplicate
  with its own independent delay of the copy's law ``F`` (its own loss too); the actuator takes
  the first arrival and refuses the second as a repeat. The flow's first arrival by ``t`` has
  probability ``1 - (1 - F(t))(1 - P F(t))``.
- ``link_rate = R`` bytes per model second with ``packet_bytes = B`` (netem ``rate``): a copy (lost
  on the path or not) is serialised before its delay, ``dep_k = max(t_in, dep_prev) + T``, ``T = B /
  R``, and arrives at ``dep_k + d_k`` (:class:`pathsim.shaper.Shaper`). With one copy per period the
  link is idle at every ``t_in = kh`` when ``T <= h`` (``2T <= h`` with duplication, the duplicate
  sent second), the only case a scenario accepts: then the queue adds exactly ``T`` (``2T`` to a
  duplicate).
- ``trace``: the delays replayed from a recording (:mod:`sdnloop.traces`), no law drawn at all.

Every flow stays a law for the design: its marginal ``F_i(t) = (1 - pi_loss) G(t)``, ``pi_loss`` the
chain's stationary loss (with the mixture for ``G``, the shift ``T`` and the duplicate's second
chance as above; a trace's empirical fraction), so ``p = prod_i (1 - F_i(dh))`` is the marginal
dropout rate; what changes is the dependence across ``k``, which ``check`` takes into account
(:func:`dependence_time`).
A flow's draws come in blocks (:mod:`pathsim.draws`); each block starts the chain and the copula from
their stationary laws, so the dependence is cut at block edges (every 256 copies), never the law.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, ClassVar

import numpy as np
from scipy import special

from sdnloop.distributions import DelayDistribution, parse_delay
from sdnloop.errors import InputError
from sdnloop.matrices import parse_number
from sdnloop.traces import DelayTrace

#: Fewest copies a trace needs for its own autocorrelation to say how dependent its dropouts are.
MIN_TRACE_FOR_DEPENDENCE = 200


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


@dataclass(frozen=True, kw_only=True)
class ReorderMixture(DelayDistribution):
    """netem's reordering as a second delay: ``G(t) = (1 - weight) G1(t) + weight G2(t)`` of two
    delivered laws; ``loss`` the copy's own."""

    first: DelayDistribution
    second: DelayDistribution
    weight: float
    kind: ClassVar[str] = "mixture"
    params: ClassVar[tuple[str, ...]] = ()

    @property
    def spec(self) -> str:
        loss = f", loss={_fmt(self.loss)}" if self.loss > 0 else ""  # its own kind first: no base spec's
        return f"mixture[{self.first.spec}; reorder={_fmt(self.weight)} to {self.second.spec}{loss}]"

    def _g(self, t):
        return (1 - self.weight) * self.first._g(t) + self.weight * self.second._g(t)

    def _density(self, t):
        a, b = self.first._density(t), self.second._density(t)
        return None if a is None or b is None else (1 - self.weight) * a + self.weight * b

    def _draw(self, rng, size):
        a, b = self.first._draw(rng, size), self.second._draw(rng, size)
        return np.where(rng.random(size) < self.weight, b, a)

    def mean(self):
        return (1 - self.weight) * self.first.mean() + self.weight * self.second.mean()


@dataclass(frozen=True, kw_only=True)
class FirstArrival(DelayDistribution):
    """When the first copy of ``k`` of a flow arrives: the copy ``copy`` (law ``F``) after the link's
    transmission time ``transmit``, and w.p. ``duplicate`` a second copy of the same law ``2 T`` after
    ``t_in``, independent: ``P(by t) = 1 - (1 - F(t - T))(1 - P F(t - 2T))`` (exact while the link is
    idle at every ``t_in``, which the scenario requires)."""

    copy: DelayDistribution
    duplicate: float = 0.0
    transmit: float = 0.0
    kind: ClassVar[str] = "first_arrival"
    params: ClassVar[tuple[str, ...]] = ()

    @property
    def spec(self) -> str:
        extra = ([f"transmit={_fmt(self.transmit)}"] if self.transmit else []) + (
            [f"duplicate={_fmt(self.duplicate)}"] if self.duplicate else [])
        return f"first_arrival[{'; '.join([self.copy.spec, *extra])}]"

    def _arrived(self, t: np.ndarray) -> np.ndarray:
        f1 = np.asarray(self.copy.cdf(t - self.transmit), dtype=float)
        f2 = np.asarray(self.copy.cdf(t - 2 * self.transmit), dtype=float)
        return 1.0 - (1.0 - f1) * (1.0 - self.duplicate * f2)

    def _g(self, t):
        return self._arrived(t) / (1.0 - self.loss)

    def _density(self, t):
        dens = self.copy.pdf(t - self.transmit)
        if dens is None:
            return None
        f1 = np.asarray(self.copy.cdf(t - self.transmit), dtype=float)
        f2 = np.asarray(self.copy.cdf(t - 2 * self.transmit), dtype=float)
        d2 = np.asarray(self.copy.pdf(t - 2 * self.transmit), dtype=float)
        both = np.asarray(dens) * (1 - self.duplicate * f2) + self.duplicate * d2 * (1 - f1)
        return both / (1 - self.loss)

    def _draw(self, rng, size):
        return self.delivered_quantile(rng.random(size))

    def mean(self):
        base = self.copy.mean() + self.transmit
        if not self.duplicate or not math.isfinite(base):
            return base
        from scipy import integrate  # E T = int_0^inf (1 - G(t)) dt, G the delivered first arrival

        value, _ = integrate.quad(lambda t: 1.0 - float(self._g(np.array([t]))[0]), 0.0, math.inf, limit=200)
        return float(value)


@dataclass(frozen=True)
class FlowProcess:
    """The delays of one flow over consecutive copies: the delivered law ``base`` (its own ``loss``
    0 when ``loss_model`` is set), the copula correlation ``rho``, the loss chain, reordering by a
    second law ``reorder_law`` w.p. ``reorder``, duplication w.p. ``duplicate``, the link's
    transmission time ``transmit`` per copy, or a ``trace`` replayed instead of all of them."""

    base: DelayDistribution
    rho: float = 0.0
    loss_model: MarkovLoss | None = None
    reorder: float = 0.0
    reorder_law: DelayDistribution | None = None
    duplicate: float = 0.0
    transmit: float = 0.0
    trace: DelayTrace | None = None
    packet_bytes: int = 0  # with a rate limit: a copy's size, transmit = packet_bytes / rate

    @property
    def law(self) -> DelayDistribution:
        """One copy's own delay law, before the link: the base law (or its mixture with the second
        delay) with the copy's loss (the chain's stationary loss with a loss model)."""
        if self.trace is not None:
            return self.base  # the trace's law, built once with the process
        law = self.base
        if self.reorder and self.reorder_law is not None:
            law = ReorderMixture(first=replace(self.base, loss=0.0), second=self.reorder_law,
                                 weight=self.reorder, loss=self.base.loss)
        if self.loss_model is not None:
            law = replace(law, loss=self.loss_model.loss_rate)
        return law

    @property
    def copy_law(self) -> DelayDistribution:
        """The law of the delay a copy's ``/flow/<i>/shaped`` record shows (``t_out - t_in``,
        the link's transmission time included): what ``check`` tests recorded delays against."""
        return self.law if not self.transmit else first_arrival(self.law, 0.0, self.transmit)

    @property
    def marginal(self) -> DelayDistribution:
        """When the flow's first copy of ``k`` arrives (what the design uses): the copy's law,
        shifted by the link and given the duplicate's second chance (:class:`FirstArrival`)."""
        if not self.duplicate and not self.transmit:
            return self.law
        return first_arrival(self.law, self.duplicate, self.transmit)

    @property
    def iid(self) -> bool:
        """Dropouts independent across ``k``: reordering, duplication and an idle link keep them so."""
        return self.rho == 0 and self.loss_model is None and self.trace is None

    @property
    def spec(self) -> str:
        """The delay law's spec, with the impairments (for reports)."""
        if self.trace is not None:
            return f"trace:file={self.trace.source}" + ("" if self.trace.loop else "; trace_loop=false")
        extra = ([f"correlation={_fmt(self.rho)}"] if self.rho else []) + (
            [f"loss_model={self.loss_model.spec}"] if self.loss_model is not None else []) + (
            [f"reorder={_fmt(self.reorder)} to {self.reorder_law.spec}"] if self.reorder_law is not None
            and self.reorder else []) + (
            [f"duplicate={_fmt(self.duplicate)}"] if self.duplicate else []) + (
            [f"transmit={_fmt(self.transmit)}"] if self.transmit else [])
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

    def sample_copies(self, rng: np.random.Generator, size: int | tuple[int, ...] = 1) -> np.ndarray:
        """Each copy's own delay (before the link; ``inf``: lost), consecutive copies along axis 0,
        independent along the others: what the shaper draws for copy ``k``."""
        if self.iid:
            return self.law.sample(rng, size)
        shape = (size,) if isinstance(size, int) else tuple(size)
        delivered = replace(self.law, loss=0.0)
        if self.rho > 0:
            z = np.empty(shape)
            z[0] = rng.standard_normal(shape[1:])
            s = math.sqrt(1.0 - self.rho * self.rho)
            for k in range(1, shape[0]):
                z[k] = self.rho * z[k - 1] + s * rng.standard_normal(shape[1:])
            delays = delivered.delivered_quantile(special.ndtr(z))
        else:
            delays = delivered.sample(rng, shape)
        delays = np.minimum(np.asarray(delays, dtype=float), np.finfo(float).max)
        if self.loss_model is not None:
            delays[self.loss_model.sample_lost(rng, shape)] = np.inf
        elif self.base.loss > 0:
            delays[rng.random(shape) < self.base.loss] = np.inf
        return delays

    def sample_duplicates(self, rng: np.random.Generator, size: int | tuple[int, ...] = 1) -> np.ndarray:
        """Each copy's duplicate's own delay, ``inf`` where there is none (or it is lost): w.p.
        ``duplicate`` an independent draw of the copy's law."""
        dup = self.law.sample(rng, size)
        dup[rng.random(size) >= self.duplicate] = np.inf
        return dup

    def sample(self, rng: np.random.Generator, size: int | tuple[int, ...] = 1) -> np.ndarray:
        """When each ``k``'s first copy arrives, from ``t_in`` (``inf``: none does), consecutive ``k``
        along axis 0: the copy after the link, or its duplicate ``T`` later. A trace replays itself
        from ``k = 0`` along axis 0, the same in every column."""
        if self.trace is not None:
            shape = (size,) if isinstance(size, int) else tuple(size)
            col = self.trace.replay(shape[0])
            return np.broadcast_to(col.reshape((-1,) + (1,) * (len(shape) - 1)), shape).copy()
        first = self.sample_copies(rng, size) + self.transmit
        if self.duplicate:
            first = np.minimum(first, self.sample_duplicates(rng, size) + 2 * self.transmit)
        return first

    def check_period(self, h: float, where: str = "flow") -> None:
        """Refuse a link that would hold a copy back: ``T <= h`` (``2T <= h`` with duplication)."""
        per_period = self.transmit * (2 if self.duplicate else 1)
        if per_period > h * (1 + 1e-12):
            what = "a copy and its duplicate" if self.duplicate else "a copy"
            raise InputError(f"{where}: link_rate: sending {what} takes {per_period:.6g} s, more than "
                             f"h = {h:g}; expected packet_bytes / link_rate <= "
                             f"{'h / 2' if self.duplicate else 'h'}, so the link is idle at every kh")


def first_arrival(law: DelayDistribution, duplicate: float, transmit: float) -> FirstArrival:
    """:class:`FirstArrival` with its ``loss``: no copy at all, ``l (1 - P (1 - l))``."""
    lost = law.loss * (1.0 - duplicate * (1.0 - law.loss))
    return FirstArrival(copy=law, duplicate=duplicate, transmit=transmit, loss=lost)


def flow_process(dist: DelayDistribution | None, correlation: float = 0.0, loss_model: str | None = None,
                 where: str = "flow", *, reorder: float = 0.0, reorder_delay: str | None = None,
                 duplicate: float = 0.0, rate: float | None = None, packet_bytes: int | None = None,
                 trace: DelayTrace | None = None) -> FlowProcess:
    """The process of a flow from its scenario fields (validated, one line on a bad one)."""
    if not 0.0 <= correlation < 1.0:
        raise InputError(f"{where}: correlation: expected a number in [0, 1), got {correlation!r}")
    for name, value in (("reorder", reorder), ("duplicate", duplicate)):
        if not 0.0 <= value < 1.0:
            raise InputError(f"{where}: {name}: expected a probability in [0, 1), got {value!r}")
    if trace is not None:
        others = [n for n, v in (("delay", dist), ("correlation", correlation), ("loss_model", loss_model),
                                 ("reorder", reorder), ("reorder_delay", reorder_delay),
                                 ("duplicate", duplicate), ("link_rate", rate),
                                 ("packet_bytes", packet_bytes)) if v]
        if others:
            raise InputError(f"{where}: a trace flow replays its recorded delays; remove {', '.join(others)} "
                             "(expected trace = FILE [trace_flow, trace_loop] alone)")
        return FlowProcess(trace.law, trace=trace)
    if dist is None:
        raise InputError(f"{where}: delay: required field is missing (expected a spec like 'exp:rate=0.5', "
                         "or trace = FILE)")
    chain = None
    if loss_model is not None:
        chain = parse_loss_model(loss_model, f"{where}: loss_model")
        if dist.loss > 0:
            raise InputError(f"{where}: give the loss either in the delay spec (loss=...) or as a "
                             "loss_model, not both")
    second = None
    if (reorder > 0) != (reorder_delay is not None):
        raise InputError(f"{where}: reorder: expected reorder = P together with reorder_delay = 'SPEC' "
                         "(the second delay's law)")
    if reorder_delay is not None:
        second = parse_delay(reorder_delay)
        if second.loss > 0:
            raise InputError(f"{where}: reorder_delay: the second delay has no loss of its own "
                             f"(the copy's loss applies), got {second.spec!r}")
    transmit, size = 0.0, 0
    if (rate is None) != (packet_bytes is None):
        raise InputError(f"{where}: link_rate: expected link_rate = R (bytes per model second) together "
                         "with packet_bytes = B")
    if rate is not None and packet_bytes is not None:
        if not (math.isfinite(rate) and rate > 0) or packet_bytes < 1:
            raise InputError(f"{where}: link_rate: expected a rate > 0 bytes per model second and "
                             f"packet_bytes >= 1, got link_rate={rate!r}, packet_bytes={packet_bytes!r}")
        transmit, size = packet_bytes / rate, int(packet_bytes)
    return FlowProcess(dist, float(correlation), chain, float(reorder), second, float(duplicate), transmit,
                       packet_bytes=size)


#: What the theory's verdict means when the dropouts are not i.i.d. (a flow that is not
#: :attr:`FlowProcess.iid`): ``design`` and ``check``'s stability rule say it.
NOT_IID_NOTE = ("the flows are correlated, bursty or replayed from a trace: p is the marginal dropout "
                "rate, while p_max, the mean-square radius and the exact cost J assume i.i.d. dropouts "
                "(Theorem 1), so they do not decide stability or cost here")


def dependence_time(processes: list[FlowProcess], deadline: float, seed: int = 0,
                    steps: int = 4096, chains: int = 64) -> float:
    """``tau = 1 + 2 sum_j corr(I_k, I_{k+j})`` of the dropout indicator ``I_k`` (no copy of ``k``
    delivered by ``deadline``), from ``chains`` runs of ``steps`` copies of the flows' own model
    (fixed seed; Geyer's initial positive sequence ends the sum): the variance of a run's dropout
    rate is ``tau`` times the Bernoulli one. 1 for i.i.d. flows. A trace replays itself in every
    run, so its part is the trace's own empirical autocorrelation (over at most ``steps`` of it);
    ``inf`` (no verdict possible) for a trace shorter than :data:`MIN_TRACE_FOR_DEPENDENCE`."""
    if all(pr.iid for pr in processes):
        return 1.0
    traces = [len(pr.trace) for pr in processes if pr.trace is not None]
    if traces and min(traces) < MIN_TRACE_FOR_DEPENDENCE:
        return math.inf
    if traces:
        steps = min(steps, max(traces))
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
    if not isinstance(process, FlowProcess):
        return "i.i.d."
    if process.trace is not None:
        end = "looped" if process.trace.loop else "lost past its end"
        return f"trace of {len(process.trace)} copies ({end})"
    parts = []
    if process.reorder:
        second = process.reorder_law.spec if process.reorder_law else "?"
        parts.append(f"reordered w.p. {process.reorder:g} by {second}")
    if process.duplicate:
        parts.append(f"duplicated w.p. {process.duplicate:g}")
    if process.transmit:
        parts.append(f"link transmission {process.transmit:.4g} s per copy")
    if process.rho:
        parts.append(f"delay correlation {process.rho:g}")
    if process.loss_model is not None:
        parts.append(f"loss {process.loss_model.spec} (stationary {process.loss_model.loss_rate:.4g})")
    return ", ".join(parts) or "i.i.d."


def marginal_basis(process: FlowProcess, deadline: float) -> str | None:
    """What the design's ``F_i(dh)`` of a flow beyond the paper's plain law rests on (None: plain)."""
    if process.trace is not None:
        on = int(np.sum(process.trace.delays <= deadline))
        end = "" if process.trace.loop else "; copies past its end are lost"
        n = len(process.trace)
        return f"the trace's empirical fraction: {on} of its {n} copies on time by {deadline:g}{end}"
    parts = []
    if process.loss_model is not None:
        parts.append("the loss chain's stationary loss")
    if process.reorder:
        parts.append(f"the mixture (1 - {process.reorder:g}) G + {process.reorder:g} G2")
    if process.duplicate or process.transmit:
        parts.append(f"the first arrival 1 - (1 - F(t - T))(1 - P F(t - 2T)) with P = {process.duplicate:g}, "
                     f"T = {process.transmit:.4g} (the link idle at every kh)")
    return "; ".join(parts) or None
