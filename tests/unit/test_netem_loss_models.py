"""The bursty loss chains against netem's own: the kernel's Gilbert-Elliott and 4-state machines,
transcribed from ``net/sched/sch_netem.c`` (``loss_gilb_ell``, ``loss_4state``), run over 200 000
packets with a fixed seed, against the exact stationary loss rate and mean burst length of the
chain :mod:`sdnloop.impairments` builds from the same parameters; and the ``tc`` words the
scenario's ``loss_model`` maps to. This kernel has no netem, so the kernel's code is the reference."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from pathsim.netem import NetemUnsupported, netem_loss_words, netem_plan_for
from sdnloop.distributions import parse_delay
from sdnloop.impairments import MarkovLoss, flow_process, four_state, gilbert_elliott

PACKETS = 200_000


def kernel_gemodel(p: float, r: float, one_minus_h: float, one_minus_k: float, rng) -> np.ndarray:
    """``loss_gilb_ell``: the step, then the loss from the branch's (the old state's) probability."""
    good, out = True, np.empty(PACKETS, dtype=bool)
    for n in range(PACKETS):
        if good:
            if rng.random() < p:
                good = False
            out[n] = rng.random() < one_minus_k
        else:
            if rng.random() < r:
                good = True
            out[n] = rng.random() < one_minus_h
    return out


def kernel_4state(p13: float, p31: float, p32: float, p23: float, p14: float, rng) -> np.ndarray:
    """``loss_4state``: 1 TX_IN_GAP, 2 TX_IN_BURST, 3 LOST_IN_BURST, 4 LOST_IN_GAP; a packet is lost
    when the step enters 3 or 4 (or stays in 3)."""
    state, out = 1, np.empty(PACKETS, dtype=bool)
    for n in range(PACKETS):
        u = rng.random()
        lost = False
        if state == 1:
            if u < p14:
                state, lost = 4, True
            elif u < p14 + p13:
                state, lost = 3, True
        elif state == 2:
            if u < p23:
                state, lost = 3, True
        elif state == 3:
            if u < p32:
                state = 2
            elif u < p32 + p31:
                state = 1
            else:
                lost = True
        else:
            state = 1
        out[n] = lost
    return out


def exact_rate_and_burst(chain: MarkovLoss) -> tuple[float, float]:
    """Stationary ``P(lost)`` and mean burst length ``P(lost) / P(lost, then not lost)``."""
    pi, t, lost = chain.stationary, chain.transition, chain.lost
    ends = float(pi @ (lost * (t @ (1.0 - lost))))
    return chain.loss_rate, chain.loss_rate / ends


def bursts(lost: np.ndarray) -> int:
    return int(np.count_nonzero(lost[:-1] & ~lost[1:]))


CASES = [
    (gilbert_elliott(0.05, 0.3), lambda rng: kernel_gemodel(0.05, 0.3, 1.0, 0.0, rng)),
    (gilbert_elliott(0.02, 0.25, bad=0.8, good=0.01), lambda rng: kernel_gemodel(0.02, 0.25, 0.8, 0.01, rng)),
    (four_state(0.03, 0.4, 0.2, 0.1, 0.01), lambda rng: kernel_4state(0.03, 0.4, 0.2, 0.1, 0.01, rng)),
]


@pytest.mark.parametrize(("chain", "kernel"), CASES, ids=[c.spec for c, _ in CASES])
def test_netems_state_machine_has_the_chains_loss_rate_and_burst_length(chain, kernel):
    lost = kernel(np.random.default_rng(20261219))
    rate, burst = exact_rate_and_burst(chain)
    # the loss indicators are dependent: a 99.9 % interval on the rate from the batch means of 100
    # batches of 2000 packets (each far longer than the chain's memory), and likewise the burst rate
    batches = lost.reshape(100, -1)
    lo, hi = stats.t.interval(0.999, 99, loc=batches.mean(), scale=batches.mean(axis=1).std(ddof=1) / 10)
    assert lo <= rate <= hi, (chain.spec, rate, lo, hi)
    ends = np.array([bursts(b) for b in batches]) / batches.shape[1]
    lo_e, hi_e = stats.t.interval(0.999, 99, loc=ends.mean(), scale=ends.std(ddof=1) / 10)
    assert lo_e <= rate / burst <= hi_e, (chain.spec, burst, lost.mean() / ends.mean())


def test_the_tc_words_are_netems_parameters_in_percent():
    assert netem_loss_words(gilbert_elliott(0.05, 0.3)) == ["loss", "gemodel", "5%", "30%", "100%", "0%"]
    assert netem_loss_words(gilbert_elliott(0.02, 0.25, bad=0.8, good=0.01)) == \
        ["loss", "gemodel", "2%", "25%", "80%", "1%"]
    assert netem_loss_words(four_state(0.03, 0.4, 0.2, 0.1, 0.01)) == \
        ["loss", "state", "3%", "40%", "20%", "10%", "1%"]


def test_a_bursty_flow_maps_to_netem_and_a_copula_correlation_is_refused():
    process = flow_process(parse_delay("uniform:low=0.1,high=0.5"), loss_model="gemodel:p=0.05,r=0.3")
    args = netem_plan_for(process, 1).args
    assert args[:3] == ["delay", "300000.000us", "200000.000us"]
    assert args[3:9] == ["loss", "gemodel", "5%", "30%", "100%", "0%"]
    assert "random" not in args  # one loss model on the qdisc: the chain
    correlated = flow_process(parse_delay("uniform:low=0.1,high=0.5"), correlation=0.5)
    with pytest.raises(NetemUnsupported, match=r"correlation=0\.5"):
        netem_plan_for(correlated, 1)
