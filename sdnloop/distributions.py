"""Delay distributions of the flows, and the dropout probability p = prod_i (1 - F_i(d h)).

The paper (Section II) lets copy i of every command suffer an i.i.d. delay d_k^i with CDF
F_i(x) = P(d_k^i <= x); Theorem 1's proof gives the dropout rate of the deadline rule as
p = P(min_i d_k^i > dbar) = prod_i (1 - F_i(dbar)), dbar = d h, and H5 specialises to the
exponential F_i(x) = 1 - e^{-r_i x}, so that p = e^{-rbar dbar} with rbar = sum_i r_i (Appendix).

Beyond H5, a copy may also be lost outright with probability ``loss``; then
F(t) = (1 - loss) G(t), where G is the CDF of the delay of a *delivered* copy. A lost copy
samples as ``np.inf`` (it never arrives, so it is never on time).

One compact text form serves TOML files and the command line::

    exp:rate=0.5                    G(t) = 1 - e^{-rate t}                        (the paper's H5)
    shifted_exp:shift=0.1,rate=2    G(t) = 1 - e^{-rate (t - shift)}, t >= shift
    const:value=0.3                 G(t) = 1[t >= value]
    uniform:low=0,high=1            G(t) = (t - low) / (high - low) on [low, high]
    gamma:shape=2,rate=3            G(t) = P(shape, rate t)  (regularised lower incomplete gamma)
    erlang:k=2,rate=3               = gamma:shape=2,rate=3 with an integer shape
    lognormal:mu=-3,sigma=0.5       G(t) = Phi((ln t - mu) / sigma)
    pareto:scale=0.01,shape=2.5     G(t) = 1 - (scale / t)^shape, t >= scale      (Pareto type I)
    normal:mean=0.2,std=0.05        normal(mean, std) conditioned on t >= 0 (truncated, not clipped)
    empirical:file=PATH             step ECDF of the samples in PATH (one per line, or CSV column 1)

Any of them takes ``,loss=L`` with 0 <= L < 1. ``exponential`` is an alias of ``exp``.
Parameters may come in any order; :attr:`DelayDistribution.spec` is the canonical form
(fixed parameter order, shortest number form, ``loss`` last and only when non-zero), so
``parse_delay(d.spec).spec == d.spec``.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np
from scipy import special

from sdnloop.errors import InputError
from sdnloop.matrices import parse_number

ArrayLike = float | Sequence[float] | np.ndarray


def _fmt(x: float) -> str:
    """Shortest text that parses back to the same float (``2`` rather than ``2.0``)."""
    x = float(x)
    if x.is_integer() and abs(x) < 1e15:
        return str(int(x))
    return repr(x)


def _as_array(t: ArrayLike) -> np.ndarray:
    return np.asarray(t, dtype=float)


def _like_input(t: ArrayLike, values: np.ndarray) -> float | np.ndarray:
    """Scalars in, a float out; arrays in, an array of the same shape out."""
    return float(values) if np.ndim(t) == 0 else values


@dataclass(frozen=True, kw_only=True)
class DelayDistribution(ABC):
    """The delay of one copy on one flow: delivered with delay ~ G, or lost with prob. ``loss``."""

    loss: float = 0.0
    kind: ClassVar[str]
    params: ClassVar[tuple[str, ...]]  # canonical parameter order, ``loss`` excluded

    # -- what each distribution defines -------------------------------------------------------
    @abstractmethod
    def _g(self, t: np.ndarray) -> np.ndarray:
        """CDF of the delay of a delivered copy, for t as a float array (any sign)."""

    @abstractmethod
    def _density(self, t: np.ndarray) -> np.ndarray | None:
        """Density of a delivered copy's delay (None where there is none to speak of)."""

    @abstractmethod
    def _draw(self, rng: np.random.Generator, size: int | tuple[int, ...]) -> np.ndarray:
        """Delays of delivered copies."""

    @abstractmethod
    def mean(self) -> float:
        """Mean delay of a delivered copy (``inf`` when it does not exist)."""

    def _param_text(self) -> list[str]:
        return [f"{name}={_fmt(getattr(self, name))}" for name in self.params]

    # -- the shared interface -----------------------------------------------------------------
    @property
    def spec(self) -> str:
        parts = self._param_text()
        if self.loss > 0:
            parts.append(f"loss={_fmt(self.loss)}")
        return f"{self.kind}:{','.join(parts)}"

    def delivered_cdf(self, t: ArrayLike) -> float | np.ndarray:
        """G(t) = P(delay <= t | delivered): the law to test recorded delays of delivered copies."""
        arr = _as_array(t)
        return _like_input(t, self._g(arr))

    def cdf(self, t: ArrayLike) -> float | np.ndarray:
        """F(t) = P(copy delivered with delay <= t) = (1 - loss) G(t)."""
        arr = _as_array(t)
        return _like_input(t, (1.0 - self.loss) * self._g(arr))

    def pdf(self, t: ArrayLike) -> float | np.ndarray | None:
        """(1 - loss) times the density of a delivered copy's delay; for plots. May be None."""
        arr = _as_array(t)
        dens = self._density(arr)
        if dens is None:
            return None
        return _like_input(t, (1.0 - self.loss) * dens)

    def delivered_quantile(self, u: ArrayLike) -> np.ndarray:
        """``G^{-1}(u) = inf {t : G(t) >= u}`` for ``u`` in (0, 1), by bisection on ``G`` (monotone):
        what a copula turns correlated uniforms into delays of this law."""
        uu = np.clip(np.asarray(u, dtype=float), 1e-300, 1.0 - 1e-16)
        lo = np.zeros_like(uu)
        hi = np.full_like(uu, max(1.0, self.mean() if math.isfinite(self.mean()) else 1.0))
        for _ in range(2000):  # grow the bracket until G(hi) >= u everywhere
            short = self._g(hi) < uu
            if not short.any():
                break
            hi = np.where(short, hi * 2.0, hi)
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            below = self._g(mid) < uu
            lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
            if np.all(hi - lo <= 1e-15 * np.maximum(hi, 1e-300)):
                break
        return hi

    def sample(self, rng: np.random.Generator, size: int | tuple[int, ...] = 1) -> np.ndarray:
        """``size`` copies' delays; ``np.inf`` marks a lost copy. Deterministic for a seeded rng."""
        # clamp overflowed draws (tiny rates, heavy tails) so that inf only ever means "lost"
        delays = np.minimum(np.array(self._draw(rng, size), dtype=float), np.finfo(float).max)
        if self.loss > 0:
            delays[rng.random(size) < self.loss] = np.inf
        return delays

    def __str__(self) -> str:
        return self.spec


# --- the distributions ---------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class Exponential(DelayDistribution):
    """H5: G(t) = 1 - e^{-rate t} for t >= 0."""

    rate: float
    kind: ClassVar[str] = "exp"
    params: ClassVar[tuple[str, ...]] = ("rate",)

    def _g(self, t):
        with np.errstate(over="ignore"):  # rate * t beyond the doubles is inf: G = 1, as it should be
            return np.where(t >= 0, -np.expm1(-self.rate * np.maximum(t, 0.0)), 0.0)

    def _density(self, t):
        with np.errstate(over="ignore"):
            return np.where(t >= 0, self.rate * np.exp(-self.rate * np.maximum(t, 0.0)), 0.0)

    def _draw(self, rng, size):
        return rng.exponential(1.0 / self.rate, size)

    def mean(self):
        return 1.0 / self.rate


@dataclass(frozen=True, kw_only=True)
class ShiftedExponential(DelayDistribution):
    """A fixed propagation delay plus an exponential queue: G(t) = 1 - e^{-rate (t - shift)}."""

    shift: float
    rate: float
    kind: ClassVar[str] = "shifted_exp"
    params: ClassVar[tuple[str, ...]] = ("shift", "rate")

    def _g(self, t):
        s = np.maximum(t - self.shift, 0.0)
        return np.where(t >= self.shift, -np.expm1(-self.rate * s), 0.0)

    def _density(self, t):
        s = np.maximum(t - self.shift, 0.0)
        return np.where(t >= self.shift, self.rate * np.exp(-self.rate * s), 0.0)

    def _draw(self, rng, size):
        return self.shift + rng.exponential(1.0 / self.rate, size)

    def mean(self):
        return self.shift + 1.0 / self.rate


@dataclass(frozen=True, kw_only=True)
class Constant(DelayDistribution):
    """Every delivered copy takes exactly ``value``: G(t) = 1[t >= value]."""

    value: float
    kind: ClassVar[str] = "const"
    params: ClassVar[tuple[str, ...]] = ("value",)

    def _g(self, t):
        return np.where(t >= self.value, 1.0, 0.0)

    def _density(self, t):
        return None  # a point mass

    def _draw(self, rng, size):
        return np.full(size, self.value, dtype=float)

    def mean(self):
        return self.value


@dataclass(frozen=True, kw_only=True)
class Uniform(DelayDistribution):
    """G(t) = (t - low) / (high - low), clipped to [0, 1]."""

    low: float
    high: float
    kind: ClassVar[str] = "uniform"
    params: ClassVar[tuple[str, ...]] = ("low", "high")

    def _g(self, t):
        return np.clip((t - self.low) / (self.high - self.low), 0.0, 1.0)

    def _density(self, t):
        return np.where((t >= self.low) & (t <= self.high), 1.0 / (self.high - self.low), 0.0)

    def _draw(self, rng, size):
        return rng.uniform(self.low, self.high, size)

    def mean(self):
        return 0.5 * (self.low + self.high)


@dataclass(frozen=True, kw_only=True)
class Gamma(DelayDistribution):
    """G(t) = P(shape, rate t), the regularised lower incomplete gamma; Erlang when shape is whole."""

    shape: float
    rate: float
    kind: ClassVar[str] = "gamma"
    params: ClassVar[tuple[str, ...]] = ("shape", "rate")

    def _g(self, t):
        return np.where(t > 0, special.gammainc(self.shape, self.rate * np.maximum(t, 0.0)), 0.0)

    def _density(self, t):
        tp = np.maximum(t, np.finfo(float).tiny)
        log_f = (
            self.shape * math.log(self.rate) + (self.shape - 1) * np.log(tp)
            - self.rate * tp - special.gammaln(self.shape)
        )
        return np.where(t > 0, np.exp(log_f), 0.0)

    def _draw(self, rng, size):
        return rng.gamma(self.shape, 1.0 / self.rate, size)

    def mean(self):
        return self.shape / self.rate


@dataclass(frozen=True, kw_only=True)
class LogNormal(DelayDistribution):
    """ln(delay) ~ normal(mu, sigma): G(t) = Phi((ln t - mu) / sigma) for t > 0."""

    mu: float
    sigma: float
    kind: ClassVar[str] = "lognormal"
    params: ClassVar[tuple[str, ...]] = ("mu", "sigma")

    def _g(self, t):
        with np.errstate(divide="ignore"):
            z = (np.log(np.maximum(t, 0.0)) - self.mu) / self.sigma
        return np.where(t > 0, special.ndtr(z), 0.0)

    def _density(self, t):
        tp = np.maximum(t, np.finfo(float).tiny)
        z = (np.log(tp) - self.mu) / self.sigma
        return np.where(t > 0, np.exp(-0.5 * z * z) / (tp * self.sigma * math.sqrt(2 * math.pi)), 0.0)

    def _draw(self, rng, size):
        return rng.lognormal(self.mu, self.sigma, size)

    def mean(self):
        return math.exp(self.mu + 0.5 * self.sigma**2) if self.mu + 0.5 * self.sigma**2 < 709 else math.inf


@dataclass(frozen=True, kw_only=True)
class Pareto(DelayDistribution):
    """Pareto type I (heavy tail): G(t) = 1 - (scale / t)^shape for t >= scale."""

    scale: float
    shape: float
    kind: ClassVar[str] = "pareto"
    params: ClassVar[tuple[str, ...]] = ("scale", "shape")

    def _g(self, t):
        ratio = self.scale / np.maximum(t, self.scale)
        return np.where(t >= self.scale, 1.0 - ratio**self.shape, 0.0)

    def _density(self, t):
        tp = np.maximum(t, self.scale)
        return np.where(t >= self.scale, self.shape * self.scale**self.shape / tp ** (self.shape + 1), 0.0)

    def _draw(self, rng, size):
        # inverse CDF: t = scale * U^{-1/shape}, U in (0, 1]
        u = 1.0 - rng.random(size)
        with np.errstate(over="ignore"):  # a tiny shape overflows to inf; sample() clamps it
            return self.scale * u ** (-1.0 / self.shape)

    def mean(self):
        return self.shape * self.scale / (self.shape - 1) if self.shape > 1 else math.inf


@dataclass(frozen=True, kw_only=True)
class TruncatedNormal(DelayDistribution):
    """normal(mean, std) conditioned on t >= 0.

    With a = mean/std and Z = Phi(a) = P(X >= 0):
    G(t) = (Phi((t - mean)/std) - Phi(-a)) / Z = (Z - Phi((mean - t)/std)) / Z, written with upper
    tails so that it stays accurate when Z is small.
    """

    loc: float  # the spec's ``mean``: the mean of the normal before truncation
    std: float
    kind: ClassVar[str] = "normal"
    params: ClassVar[tuple[str, ...]] = ("mean", "std")

    @property
    def _z(self) -> float:
        return float(special.ndtr(self.loc / self.std))

    def _param_text(self):
        return [f"mean={_fmt(self.loc)}", f"std={_fmt(self.std)}"]

    def _g(self, t):
        z = self._z
        g = (z - special.ndtr((self.loc - np.maximum(t, 0.0)) / self.std)) / z
        return np.where(t >= 0, np.clip(g, 0.0, 1.0), 0.0)

    def _density(self, t):
        u = (t - self.loc) / self.std
        return np.where(t >= 0, np.exp(-0.5 * u * u) / (self.std * math.sqrt(2 * math.pi) * self._z), 0.0)

    def _draw(self, rng, size):
        # inverse of G: Phi((mean - t)/std) = Z (1 - U)  =>  t = mean - std * Phi^{-1}(Z (1 - U))
        u = rng.random(size)
        t = self.loc - self.std * special.ndtri(self._z * (1.0 - u))
        return np.maximum(t, 0.0)

    def mean(self):
        a = self.loc / self.std
        return self.loc + self.std * math.exp(-0.5 * a * a) / math.sqrt(2 * math.pi) / self._z


@dataclass(frozen=True, kw_only=True)
class Empirical(DelayDistribution):
    """Delays measured on a real path: G is the step ECDF of the samples; sampling resamples them."""

    file: str
    samples: np.ndarray = field(compare=False, repr=False)
    kind: ClassVar[str] = "empirical"
    params: ClassVar[tuple[str, ...]] = ("file",)

    def _param_text(self):
        return [f"file={self.file}"]

    def _g(self, t):
        return np.searchsorted(self.samples, t, side="right") / self.samples.size

    def _density(self, t):
        if self.samples.size < 2 or self.samples[0] == self.samples[-1]:
            return None
        dens, edges = np.histogram(self.samples, bins="auto", density=True)
        idx = np.searchsorted(edges, t, side="right") - 1
        inside = (idx >= 0) & (idx < dens.size) | (t == edges[-1])
        return np.where(inside, dens[np.clip(idx, 0, dens.size - 1)], 0.0)

    def _draw(self, rng, size):
        return rng.choice(self.samples, size=size, replace=True)

    def mean(self):
        return float(self.samples.mean())


# --- parsing -------------------------------------------------------------------------------------

_KINDS: dict[str, type[DelayDistribution]] = {
    cls.kind: cls
    for cls in (Exponential, ShiftedExponential, Constant, Uniform, Gamma, LogNormal, Pareto,
                TruncatedNormal, Empirical)
}
_ALIASES = {"exponential": "exp"}  # ``erlang`` has its own parameters and becomes a gamma
_FORMS = {
    "exp": "exp:rate=R",
    "shifted_exp": "shifted_exp:shift=S,rate=R",
    "const": "const:value=V",
    "uniform": "uniform:low=L,high=H",
    "gamma": "gamma:shape=K,rate=R",
    "erlang": "erlang:k=N,rate=R",
    "lognormal": "lognormal:mu=M,sigma=S",
    "pareto": "pareto:scale=S,shape=A",
    "normal": "normal:mean=M,std=S",
    "empirical": "empirical:file=PATH",
}
KNOWN_KINDS: tuple[str, ...] = (*_KINDS, "exponential", "erlang")


def _expected(kind: str) -> str:
    return f"expected {_FORMS[kind]}[,loss=P]"


def _show(spec: str) -> str:
    text = spec if len(spec) <= 80 else spec[:77] + "..."
    return repr(text)  # repr escapes newlines, so the message stays one line


def parse_delay(spec: str, base_dir: str | Path | None = None) -> DelayDistribution:
    """Parse a delay spec like ``exp:rate=0.5`` or ``pareto:scale=0.01,shape=2.5,loss=0.01``.

    ``base_dir`` resolves a relative ``empirical:file=`` path (default: the working directory);
    the spec keeps the path as written. Raises :class:`InputError` with one line naming the spec,
    the parameter and the expected form.
    """
    if not isinstance(spec, str):
        raise InputError(f"delay: expected a spec string like 'exp:rate=0.5', got {type(spec).__name__}")
    where = f"delay {_show(spec)}"
    kind_text, _, rest = spec.strip().partition(":")
    kind = _ALIASES.get(kind_text.strip().lower(), kind_text.strip().lower())
    if kind not in _FORMS:
        raise InputError(
            f"{where}: unknown distribution {kind_text.strip()[:40]!r}; expected KIND:NAME=VALUE,... "
            f"with KIND one of {', '.join(KNOWN_KINDS)}"
        )
    raw: dict[str, str] = {}
    if rest.strip():
        for item in rest.split(","):
            name, eq, value = item.partition("=")
            name = name.strip()
            if not eq or not name:
                raise InputError(f"{where}: {item.strip()[:40]!r} is not NAME=VALUE; {_expected(kind)}")
            if name in raw:
                raise InputError(f"{where}: parameter {name[:40]!r} given twice; {_expected(kind)}")
            raw[name] = value.strip()
    allowed = {"erlang": ("k", "rate"), "normal": ("mean", "std")}.get(kind) or _KINDS[kind].params
    for name in raw:
        if name not in (*allowed, "loss"):
            raise InputError(f"{where}: unknown parameter {name[:40]!r} for {kind}; {_expected(kind)}")
    for name in allowed:
        if name not in raw:
            raise InputError(f"{where}: missing parameter {name!r}; {_expected(kind)}")

    def number(name: str, check: Callable[[float], bool], need: str) -> float:
        text = raw[name]
        value = parse_number(text, f"{where}: {name}")
        if not check(value):
            raise InputError(f"{where}: {name}: expected {need}, got {text[:40]}")
        return value

    positive = (lambda v: v > 0), "a number > 0"
    nonneg = (lambda v: v >= 0), "a number >= 0"
    real = (lambda v: True), "a number"
    loss = number("loss", lambda v: 0 <= v < 1, "a probability in [0, 1)") if "loss" in raw else 0.0

    if kind == "exp":
        return Exponential(rate=number("rate", *positive), loss=loss)
    if kind == "shifted_exp":
        return ShiftedExponential(shift=number("shift", *nonneg), rate=number("rate", *positive), loss=loss)
    if kind == "const":
        return Constant(value=number("value", *nonneg), loss=loss)
    if kind == "uniform":
        low = number("low", *nonneg)
        high = number("high", lambda v: v > low, f"a number > low ({_fmt(low)})")
        return Uniform(low=low, high=high, loss=loss)
    if kind == "gamma":
        return Gamma(shape=number("shape", *positive), rate=number("rate", *positive), loss=loss)
    if kind == "erlang":
        k = number("k", lambda v: v >= 1 and v.is_integer(), "a whole number >= 1")
        return Gamma(shape=k, rate=number("rate", *positive), loss=loss)
    if kind == "lognormal":
        return LogNormal(mu=number("mu", *real), sigma=number("sigma", *positive), loss=loss)
    if kind == "pareto":
        return Pareto(scale=number("scale", *positive), shape=number("shape", *positive), loss=loss)
    if kind == "normal":
        mean, std = number("mean", *real), number("std", *positive)
        if special.ndtr(mean / std) < 1e-12:
            raise InputError(f"{where}: mean: too far below 0 for std (P(delay >= 0) < 1e-12)")
        return TruncatedNormal(loc=mean, std=std, loss=loss)
    # empirical
    file = raw["file"]
    if not file:
        raise InputError(f"{where}: file: expected a path to a samples file, got ''")
    samples = read_samples(file, base_dir, where)
    return Empirical(file=file, samples=samples, loss=loss)


def read_samples(file: str, base_dir: str | Path | None = None, where: str = "delay") -> np.ndarray:
    """Delay samples (sorted) from a text file: one number per line, or the first CSV column.

    Blank lines and ``#`` comments are skipped; a non-numeric first line is taken as a CSV header.
    """
    path = Path(file)
    if base_dir is not None and not path.is_absolute():
        path = Path(base_dir) / path
    try:
        if not path.is_file():  # also refuses devices and FIFOs, which could block or never end
            raise InputError(f"{where}: file: no such regular file {file[:80]!r}")
        text = path.read_text(encoding="utf-8")
    except InputError:
        raise
    except (OSError, ValueError) as exc:  # ValueError: embedded NUL, bad UTF-8
        raise InputError(f"{where}: file: cannot read {file[:80]!r} ({type(exc).__name__})") from None
    values: list[float] = []
    seen_line = False
    for lineno, line in enumerate(text.splitlines(), start=1):
        cell = line.split("#", 1)[0].split(",", 1)[0].strip()
        if not cell:
            continue
        try:
            v = float(cell)
        except ValueError:
            if not seen_line:  # a header
                seen_line = True
                continue
            raise InputError(f"{where}: file: line {lineno}: expected a number, got {cell[:40]!r}") from None
        seen_line = True
        if not math.isfinite(v) or v < 0:
            raise InputError(f"{where}: file: line {lineno}: expected a finite delay >= 0, got {cell[:40]}")
        values.append(v)
    if not values:
        raise InputError(f"{where}: file: {file[:80]!r} holds no samples")
    return np.sort(np.array(values, dtype=float))


def parse_delay_list(text: str, base_dir: str | Path | None = None) -> list[DelayDistribution]:
    """``SPEC;SPEC;...`` (the CLI's ``--delays``) -> one distribution per flow."""
    items = [s for s in text.split(";")]
    if not text.strip() or any(not s.strip() for s in items):
        raise InputError(f"--delays: expected SPEC;SPEC;... like 'exp:rate=0.5;exp:rate=0.5', got {text!r}")
    return [parse_delay(s, base_dir) for s in items]


def exponential_flows(rates: str | Iterable[float]) -> list[Exponential]:
    """H5 flows from rates (``[0.5, 0.5]`` or the CLI's ``"0.5,0.5"``), each rate finite and > 0."""
    if isinstance(rates, str):
        items: list = [r.strip() for r in rates.split(",")]
        shown = rates
    else:
        items = list(rates)
        shown = ",".join(str(r) for r in items)
    if not items or items == [""]:
        raise InputError(f"rates: expected positive rates like 0.5,0.5, got {shown!r}")
    flows = []
    for i, r in enumerate(items, start=1):
        try:
            value = float(r)
        except (TypeError, ValueError):
            raise InputError(f"rates: flow {i}: expected a number > 0, got {str(r)[:40]!r}") from None
        if not math.isfinite(value) or value <= 0:
            raise InputError(f"rates: flow {i}: expected a finite rate > 0, got {str(r)[:40]}")
        flows.append(Exponential(rate=value))
    return flows


def dropout_probability(dists: Iterable[DelayDistribution], t: ArrayLike) -> float | np.ndarray:
    """p(t) = prod_i (1 - F_i(t)): no copy delivered by t (Theorem 1's proof, eq. (packet))."""
    arr = _as_array(t)
    p = np.ones_like(arr)
    for dist in dists:
        p = p * (1.0 - _as_array(dist.cdf(arr)))
    return _like_input(t, p)
