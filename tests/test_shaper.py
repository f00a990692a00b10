"""pathsim.shaper: independent delays per copy, heap release order, lost copies never released."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from pathsim.distributions import parse_delay
from pathsim.shaper import ShapeDecision, Shaper


def test_admit_draws_a_delay_and_holds_the_copy_until_t_out():
    s = Shaper(1, parse_delay("exp:rate=2"), np.random.default_rng(0))
    d = s.admit(0, 10.0)
    assert d.k == 0 and d.flow == 1 and d.t_in == 10.0 and not d.lost
    assert d.delay > 0 and d.t_out == pytest.approx(10.0 + d.delay)
    assert s.next_release() == d.t_out and len(s) == 1
    assert s.pop_due(d.t_out - 1e-9) == []
    assert s.pop_due(d.t_out) == [d]
    assert s.next_release() is None and s.pop_due(1e9) == []


def test_lost_copies_are_never_released():
    s = Shaper(2, parse_delay("const:value=0.1,loss=0.5"), np.random.default_rng(4))
    decisions = [s.admit(k, 0.01 * k) for k in range(400)]
    lost = [d for d in decisions if d.lost]
    assert lost and all(d.delay is None and d.t_out is None for d in lost)
    released = s.pop_due(1e9)
    assert {d.k for d in released} == {d.k for d in decisions if not d.lost}
    assert s.admitted == 400 and s.lost == len(lost) and s.released == 400 - len(lost)
    ci = stats.binomtest(len(lost), 400).proportion_ci(confidence_level=0.999)
    assert ci.low <= 0.5 <= ci.high


def test_a_later_copy_overtakes_an_earlier_one():
    """No queueing: release order follows t_out, not admission order."""
    s = Shaper(1, parse_delay("uniform:low=0,high=10"), np.random.default_rng(1))
    decisions = [s.admit(k, 0.1 * k) for k in range(50)]
    released = s.pop_due(1e9)
    assert [d.t_out for d in released] == sorted(d.t_out for d in decisions)
    assert [d.k for d in released] != sorted(d.k for d in released)  # some overtaking did happen


def test_ties_release_in_admission_order():
    s = Shaper(3, parse_delay("const:value=0.5"), np.random.default_rng(0))
    for k in (5, 2, 9, 1):
        s.admit(k, 1.0)
    assert [d.k for d in s.pop_due(1.5)] == [5, 2, 9, 1]


def test_same_seed_same_decisions_and_delays_follow_the_law():
    spec = "pareto:scale=0.01,shape=2.5,loss=0.02"
    runs = []
    for _ in range(2):
        s = Shaper(1, parse_delay(spec), np.random.default_rng(123))
        runs.append([s.admit(k, float(k)) for k in range(3000)])
    assert runs[0] == runs[1]
    delays = np.array([d.delay for d in runs[0] if not d.lost])
    assert stats.kstest(delays, parse_delay(spec).delivered_cdf).pvalue > 1e-3


def test_event_loop_driven_by_next_release_releases_each_copy_once_and_never_early():
    s = Shaper(1, parse_delay("gamma:shape=2,rate=4,loss=0.1"), np.random.default_rng(9))
    h, steps = 0.25, 200
    admitted = {}
    released: list[tuple[float, ShapeDecision]] = []
    now = 0.0
    for k in range(steps):  # bounded: one admission per period, then drain what is due
        t_k = k * h
        while (nxt := s.next_release()) is not None and nxt < t_k:
            now = nxt
            released += [(now, d) for d in s.pop_due(now)]
        now = t_k
        admitted[k] = s.admit(k, t_k)
    for _ in range(10 * steps):  # drain the rest, bounded
        nxt = s.next_release()
        if nxt is None:
            break
        released += [(nxt, d) for d in s.pop_due(nxt)]
    assert s.next_release() is None
    assert sorted(d.k for _, d in released) == sorted(k for k, d in admitted.items() if not d.lost)
    assert all(t >= d.t_out for t, d in released)


def test_decision_validates_itself():
    with pytest.raises(ValueError):
        ShapeDecision(0, 1, 0.0, 0.1, None)
    with pytest.raises(ValueError):
        ShapeDecision(0, 1, 0.0, -0.1, -0.1)
    with pytest.raises(ValueError):
        Shaper(0, parse_delay("exp:rate=1"), np.random.default_rng(0))
