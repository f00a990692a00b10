"""Kernel-level latency injection: each flow's copies cross their own veth pair whose egress has a
``tc netem`` qdisc drawing the delay d_k^i ~ F_i and the outright loss (the paper's Section II flows).

How a delay spec maps onto netem (``tc qdisc add dev f<i>tx root netem delay MU JITTER [distribution
D] loss random L%``). The kernel's ``tabledist`` draws ``MU + JITTER * T`` with T uniform over the
entries of table D divided by NETEM_DIST_SCALE = 8192, or uniform on [MU - JITTER, MU + JITTER) with
no table, and a negative draw is sent at once (so the law is clipped at 0, not truncated):

- ``const:value=V``            -> ``delay V``                                          exact
- ``uniform:low=L,high=H``     -> ``delay (L+H)/2 (H-L)/2``                            exact
- ``normal:mean=M,std=S``      -> ``delay M S distribution normal``                    table approximation
- ``pareto:scale=C,shape=3``   -> ``delay 1.5C 0.75C distribution pareto``             table approximation
  (iproute2's pareto table is T = (4/3)(X - 1.5), X ~ Pareto(1, 3), capped at T = 4, i.e. the law
  of C X with X capped at 4.5: only shape 3 is expressible, and the top 1.1 % of the tail sits at 4.5C)
- ``loss=L``                   -> ``loss random L%``                                   exact

A flow's other impairments (:class:`sdnloop.impairments.FlowProcess`, :func:`netem_plan_for`):

- ``duplicate = P``                 -> ``duplicate P%``        (netem gives the clone its own delay and
  loss draw, as here; a packet both duplicated and lost is sent once in netem, not once w.p. 1-L)
- ``reorder = P``, ``reorder_delay = "const:value=0"`` -> ``reorder P% gap 1`` (w.p. P sent at once);
  any other second law is refused: netem has no second delay distribution
- ``link_rate = R``, ``packet_bytes = B`` -> ``rate 8R/time_scale bit`` (netem's rate is in wall time
  and times a packet's real length, which ``B`` must be; it serialises after the delay,
  ``t = max(now + d, t_last) + B/R``, which also keeps the order: the same as here for a constant
  delay, otherwise not)
- ``loss_model = "gemodel:p=P,r=R,bad=B,good=G"`` -> ``loss gemodel P% R% B% G%`` and
  ``loss_model = "state:p13=..,p31=..,p32=..,p23=..,p14=.."`` -> ``loss state p13% p31% p32% p23% p14%``:
  the same chains (``bad`` is netem's 1-h, ``good`` its 1-k). netem draws a packet's loss from its
  state before the step and starts in state 1 (Good); here a copy's loss is drawn from the state
  after its step and the chain starts from its stationary law. For a stationary chain the two loss
  sequences have the same law, so only the first few packets after the qdisc is set differ
  (tests/unit/test_netem_loss_models.py runs netem's state machines, transcribed from
  ``sch_netem.c``, against the chain's exact loss rate and mean burst length)
- ``trace``: refused (netem replays no trace)
- ``correlation``: refused. netem's delay correlation mixes each uniform draw with the last one
  (``next = (1 - c) U + c last``), which narrows the delay law itself (a correlated uniform is no
  longer uniform), while ``correlation`` here is a Gaussian copula that keeps ``F_i`` exact

For the table cases the plan computes netem's actual law from the installed table and its
Kolmogorov distance to the spec, and refuses the mapping when that exceeds ``max_ks``. Everything
else (exponential, gamma, lognormal, shifted exponential, empirical) is refused with a clear
message: use the software shaper for those. Jitter must stay below 2^31 ns (netem's s32).
"""

from __future__ import annotations

import os
import secrets
import shutil
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path

import numpy as np

from pathsim.netns import (
    FlowLinks,
    NetnsError,
    VethLink,
    in_namespace,
    netns_unavailable_reason,
    round_trips,
    run,
)
from sdnloop.distributions import Constant, DelayDistribution, Pareto, TruncatedNormal, Uniform
from sdnloop.errors import InputError, SdnloopError
from sdnloop.impairments import FlowProcess, MarkovLoss

NETEM_DIST_SCALE = 8192
MAX_JITTER_S = (2**31 - 1) * 1e-9
DEFAULT_MAX_KS = 0.02
QUEUE_LIMIT = 10000  # packets netem may hold at once (its default, 1000, would drop under long delays)


class NetemUnavailable(SdnloopError):
    """This machine cannot run the netem backend (not root, no ``ip netns``, no netem qdisc)."""


class NetemUnsupported(InputError):
    """A delay spec that netem cannot express."""


# --- detection -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class NetemStatus:
    available: bool
    reason: str  # why not, in one line ("" when available)

    def __bool__(self) -> bool:
        return self.available


@lru_cache(maxsize=1)
def netem_available() -> NetemStatus:
    """Probe once, in a throwaway namespace, whether ``tc qdisc add ... netem`` works here."""
    reason = netns_unavailable_reason()
    if reason is not None:
        return NetemStatus(False, f"netem backend needs network namespaces: {reason}")
    if shutil.which("tc") is None:
        return NetemStatus(False, "the 'tc' command (iproute2) is not installed")
    ns = f"sdnl-probe-{secrets.token_hex(4)}"
    try:
        run(["ip", "netns", "add", ns])
        proc = run(in_namespace(ns, ["tc", "qdisc", "add", "dev", "lo", "root", "netem", "delay", "1ms"]),
                   check=False)
    except NetnsError as exc:
        return NetemStatus(False, f"could not probe for netem: {exc}")
    finally:
        run(["ip", "netns", "del", ns], check=False)
    if proc.returncode == 0:
        return NetemStatus(True, "")
    answer = (proc.stderr or proc.stdout).strip().splitlines()
    answer_text = answer[0] if answer else f"exit code {proc.returncode}"
    if "unknown" in answer_text.lower():
        return NetemStatus(False, f"this kernel has no netem qdisc (sch_netem): "
                                  f"'tc qdisc add ... netem' answers {answer_text!r}")
    return NetemStatus(False, f"'tc qdisc add ... netem' failed: {answer_text!r}")


# --- distribution tables -------------------------------------------------------------------------


def tc_lib_dirs() -> list[Path]:
    """Where tc looks for ``<name>.dist`` tables: ``$TC_LIB_DIR``, then the usual install places."""
    dirs = [Path(os.environ["TC_LIB_DIR"])] if os.environ.get("TC_LIB_DIR") else []
    dirs += [Path("/usr/lib/tc"), Path("/usr/lib64/tc"), Path("/usr/local/lib/tc")]
    dirs += sorted(Path("/usr/lib").glob("*-linux-gnu*/tc"))
    return dirs


@lru_cache(maxsize=8)
def load_dist_table(name: str) -> np.ndarray:
    """The integer entries of netem's distribution table ``name`` (e.g. ``normal``, ``pareto``)."""
    for d in tc_lib_dirs():
        path = d / f"{name}.dist"
        if path.is_file():
            text = "\n".join(line.split("#", 1)[0] for line in path.read_text().splitlines())
            return np.array([int(x) for x in text.split()], dtype=np.int64)
    raise NetemUnavailable(f"netem distribution table {name!r} not found (looked in "
                           f"{', '.join(str(d) for d in tc_lib_dirs())}; set TC_LIB_DIR)")


# --- mapping a spec onto netem -------------------------------------------------------------------


def _us(seconds: float) -> str:
    return f"{seconds * 1e6:.3f}us"


@dataclass(frozen=True)
class NetemPlan:
    """netem's settings for one flow, with the law netem will actually apply."""

    flow: int
    spec: str
    latency_s: float
    jitter_s: float
    table: str | None  # distribution table name, None = uniform jitter (or none)
    loss: float
    ks_distance: float  # sup_t |F_netem(t) - F_spec(t)|; 0 for the exact mappings
    _values: np.ndarray | None = field(default=None, compare=False, repr=False)
    extra: tuple[str, ...] = ()  # duplicate / reorder / rate words (netem_plan_for)

    @property
    def args(self) -> list[str]:
        """The words after ``netem`` in ``tc qdisc add dev DEV root netem ...``."""
        out = ["delay", _us(self.latency_s)]
        if self.jitter_s > 0:
            out.append(_us(self.jitter_s))
            if self.table:
                out += ["distribution", self.table]
        if self.loss > 0:
            out += ["loss", "random", f"{self.loss * 100:.6g}%"]
        return [*out, *self.extra, "limit", str(QUEUE_LIMIT)]

    def delivered_cdf(self, t) -> np.ndarray:
        """CDF of the delay netem gives a delivered packet (the values its table can produce)."""
        t = np.asarray(t, dtype=float)
        if self.jitter_s == 0:
            return np.where(t >= self.latency_s, 1.0, 0.0)
        if self._values is None:
            lo = self.latency_s - self.jitter_s
            return np.clip((t - lo) / (2 * self.jitter_s), 0.0, 1.0)
        return np.searchsorted(self._values, t, side="right") / self._values.size

    def cdf(self, t) -> np.ndarray:
        return (1.0 - self.loss) * self.delivered_cdf(t)


def _table_law(name: str, latency_s: float, jitter_s: float) -> np.ndarray:
    """Sorted delays netem can draw with table ``name``: max(0, MU + JITTER * entry / 8192)."""
    entries = load_dist_table(name).astype(float) / NETEM_DIST_SCALE
    return np.sort(np.maximum(0.0, latency_s + jitter_s * entries))


def _kolmogorov_distance(values: np.ndarray, dist: DelayDistribution) -> float:
    """sup_t |ECDF(values)(t) - G(t)| for a continuous G: checked on both sides of every jump."""
    n = values.size
    g = np.asarray(dist.delivered_cdf(values))
    right = np.searchsorted(values, values, side="right") / n
    left = np.searchsorted(values, values, side="left") / n
    return float(max(np.max(np.abs(right - g)), np.max(np.abs(g - left))))


def netem_plan(dist: DelayDistribution, flow: int = 1, max_ks: float = DEFAULT_MAX_KS) -> NetemPlan:
    """Map ``dist`` onto netem, or raise :class:`NetemUnsupported` saying why it cannot be."""
    where = f"flow {flow}: netem cannot express {dist.spec!r}"
    if isinstance(dist, Constant):
        return NetemPlan(flow, dist.spec, dist.value, 0.0, None, dist.loss, 0.0)
    if isinstance(dist, Uniform):
        mid, half = (dist.low + dist.high) / 2, (dist.high - dist.low) / 2
        plan = NetemPlan(flow, dist.spec, mid, half, None, dist.loss, 0.0)
    elif isinstance(dist, TruncatedNormal):
        values = _table_law("normal", dist.loc, dist.std)
        plan = NetemPlan(flow, dist.spec, dist.loc, dist.std, "normal", dist.loss,
                         _kolmogorov_distance(values, dist), values)
    elif isinstance(dist, Pareto):
        if dist.shape != 3:
            raise NetemUnsupported(f"{where}: netem's pareto table has shape 3, got shape={dist.shape:g}")
        latency, jitter = 1.5 * dist.scale, 0.75 * dist.scale
        values = _table_law("pareto", latency, jitter)
        plan = NetemPlan(flow, dist.spec, latency, jitter, "pareto", dist.loss,
                         _kolmogorov_distance(values, dist), values)
    else:
        raise NetemUnsupported(f"{where}: netem delays are const, uniform, normal or pareto (shape 3); "
                               f"use the software shaper for {dist.kind}")
    if plan.jitter_s > MAX_JITTER_S:
        raise NetemUnsupported(f"{where}: jitter {plan.jitter_s:g} s exceeds netem's {MAX_JITTER_S:.3f} s")
    if plan.ks_distance > max_ks:
        raise NetemUnsupported(f"{where}: netem's law is {plan.ks_distance:.3f} off in Kolmogorov distance "
                               f"(limit {max_ks:g}; netem clips negative draws at 0 rather than truncating)")
    return plan


def netem_loss_words(chain: MarkovLoss) -> list[str]:
    """``loss gemodel p r 1-h 1-k`` or ``loss state p13 p31 p32 p23 p14`` for a loss chain built by
    :func:`sdnloop.impairments.gilbert_elliott` or :func:`sdnloop.impairments.four_state`."""
    t, lost = chain.transition, chain.lost

    def pct(x: float) -> str:
        return f"{float(x) * 100:.6g}%"

    if t.shape == (2, 2):  # Good 0, Bad 1: p = P(G -> B), r = P(B -> G), lost = (1-k, 1-h)
        return ["loss", "gemodel", pct(t[0, 1]), pct(t[1, 0]), pct(lost[1]), pct(lost[0])]
    # states 1..4 at indices 0..3: gap reception, burst reception, burst loss, isolated loss
    return ["loss", "state", pct(t[0, 2]), pct(t[2, 0]), pct(t[2, 1]), pct(t[1, 2]), pct(t[0, 3])]


def netem_plan_for(process: FlowProcess, flow: int = 1, time_scale: float = 1.0,
                   max_ks: float = DEFAULT_MAX_KS) -> NetemPlan:
    """:func:`netem_plan` of a flow's base law with its loss chain, duplication, reordering and rate limit
    (see the module's docstring), or :class:`NetemUnsupported` naming what netem cannot do."""
    where = f"flow {flow}: netem cannot express"
    if process.trace is not None:
        raise NetemUnsupported(f"{where} a trace flow: netem has no trace replay; use the software shaper")
    if process.rho:
        raise NetemUnsupported(f"{where} correlation={process.rho:g}: netem's delay correlation changes "
                               "the delay law itself (a Gaussian copula here keeps it); "
                               "use the software shaper")
    extra: list[str] = []
    if process.loss_model is not None:
        extra += netem_loss_words(process.loss_model)
    if process.duplicate:
        extra += ["duplicate", f"{process.duplicate * 100:.6g}%"]
    if process.reorder:
        second = process.reorder_law
        if not isinstance(second, Constant) or second.value != 0:
            shown = second.spec if second else None
            raise NetemUnsupported(f"{where} reorder_delay {shown!r}: netem's reorder "
                                   "sends at once (reorder_delay = 'const:value=0'); use the software shaper")
        extra += ["reorder", f"{process.reorder * 100:.6g}%", "gap", "1"]
    if process.transmit:
        # netem times the packet's real length: packet_bytes must be the copy's size on the wire
        extra += ["rate", f"{8.0 * process.packet_bytes / (process.transmit * time_scale):.6g}bit"]
    plan = netem_plan(process.base, flow, max_ks)
    if time_scale != 1.0:  # the law is in model seconds, netem's words in wall ones, as the rate's
        values = None if plan._values is None else plan._values * time_scale
        plan = replace(plan, latency_s=plan.latency_s * time_scale, jitter_s=plan.jitter_s * time_scale,
                       _values=values)
    return replace(plan, extra=tuple(extra))


# --- the backend ---------------------------------------------------------------------------------


class NetemFlows:
    """m veth flows between two fresh namespaces, flow i delayed by netem as ``dists[i-1]`` says
    (a delay law, or a flow's process with its other impairments at ``time_scale``).

    All specs are mapped before anything is created, so an inexpressible one fails early; a machine
    without netem gets :class:`NetemUnavailable` with the reason. Use as a context manager.
    """

    def __init__(self, dists: list[DelayDistribution | FlowProcess], prefix: str = "sdnl",
                 max_ks: float = DEFAULT_MAX_KS, time_scale: float = 1.0):
        # a flow's process brings its duplicate / reorder / rate words; a bare law is a process with
        # none, so its delays are scaled to wall time all the same
        processes = [d if isinstance(d, FlowProcess) else FlowProcess(d) for d in dists]
        self.plans = [netem_plan_for(p, i, time_scale, max_ks) for i, p in enumerate(processes, start=1)]
        self._links = FlowLinks(len(dists), prefix=prefix)

    @property
    def links(self) -> list[VethLink]:
        return self._links.links

    def create(self) -> NetemFlows:
        status = netem_available()
        if not status:
            raise NetemUnavailable(f"netem backend: {status.reason}")
        self._links.create()
        try:
            for link, plan in zip(self._links.links, self.plans, strict=True):
                run(in_namespace(link.ns_tx, ["tc", "qdisc", "add", "dev", link.dev_tx, "root", "netem",
                                              *plan.args]))
        except BaseException:
            self._links.close()
            raise
        return self

    def measure(self, flow: int, count: int = 200, interval_s: float = 0.002, timeout_s: float = 2.0
                ) -> np.ndarray:
        """Round trips over ``flow`` (netem on the way out only); ``np.inf`` for a lost datagram."""
        rtt = round_trips(self._links.link(flow), count, interval_s, timeout_s)
        return np.array([np.inf if r is None else r for r in rtt], dtype=float)

    def close(self) -> None:
        self._links.close()

    def __enter__(self) -> NetemFlows:
        return self.create()

    def __exit__(self, *exc) -> None:
        self.close()
