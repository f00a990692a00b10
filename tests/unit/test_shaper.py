"""pathsim.shaper and pathsim.draws: one delay per (seed, flow, k), release order, lost copies never leave."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from pathsim.draws import KeyedDelays, ReplayedDelays
from pathsim.shaper import ShapeDecision, Shaper
from sdnloop.distributions import parse_delay


def test_admit_draws_a_delay_and_holds_the_copy_until_t_out():
    s = Shaper(1, KeyedDelays(parse_delay("exp:rate=2"), 0, 1))
    d = s.admit(0, 10.0)
    assert d.k == 0 and d.flow == 1 and d.t_in == 10.0 and not d.lost
    assert d.delay > 0 and d.t_out == pytest.approx(10.0 + d.delay)
    assert s.next_release() == d.t_out and len(s) == 1
    assert s.pop_due(d.t_out - 1e-9) == []
    assert s.pop_due(d.t_out) == [d]
    assert s.next_release() is None and s.pop_due(1e9) == []


def test_lost_copies_are_never_released():
    s = Shaper(2, KeyedDelays(parse_delay("const:value=0.1,loss=0.5"), 4, 2))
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
    s = Shaper(1, KeyedDelays(parse_delay("uniform:low=0,high=10"), 1, 1))
    decisions = [s.admit(k, 0.1 * k) for k in range(50)]
    released = s.pop_due(1e9)
    assert [d.t_out for d in released] == sorted(d.t_out for d in decisions)
    assert [d.k for d in released] != sorted(d.k for d in released)  # some overtaking did happen


def test_ties_release_in_admission_order():
    s = Shaper(3, KeyedDelays(parse_delay("const:value=0.5"), 0, 3))
    for k in (5, 2, 9, 1):
        s.admit(k, 1.0)
    assert [d.k for d in s.pop_due(1.5)] == [5, 2, 9, 1]


def test_same_seed_same_decisions_and_delays_follow_the_law():
    spec = "pareto:scale=0.01,shape=2.5,loss=0.02"
    runs = []
    for _ in range(2):
        s = Shaper(1, KeyedDelays(parse_delay(spec), 123, 1))
        runs.append([s.admit(k, float(k)) for k in range(3000)])
    assert runs[0] == runs[1]
    delays = np.array([d.delay for d in runs[0] if not d.lost])
    assert stats.kstest(delays, parse_delay(spec).delivered_cdf).pvalue > 1e-3


def test_event_loop_driven_by_next_release_releases_each_copy_once_and_never_early():
    s = Shaper(1, KeyedDelays(parse_delay("gamma:shape=2,rate=4,loss=0.1"), 9, 1))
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
        Shaper(0, KeyedDelays(parse_delay("exp:rate=1"), 0, 1))


def test_a_copys_delay_depends_on_seed_flow_and_k_only():
    """Junk, duplicates and a restart draw nothing away from a genuine copy (issue: draws consumed)."""
    dist = parse_delay("exp:rate=0.5,loss=0.05")
    clean = KeyedDelays(dist, 7, 2).first(600)
    noisy = KeyedDelays(dist, 7, 2)
    rng = np.random.default_rng(0)
    for k in [*rng.integers(0, 2**53, size=500), *rng.integers(0, 2000, size=500), 2**53]:  # junk k
        noisy(int(k))
    assert [noisy(k) for k in range(600)] == clean.tolist()
    assert [noisy(k) for k in range(599, -1, -1)] == clean[::-1].tolist()  # any order
    restarted = KeyedDelays(dist, 7, 2)  # a restarted shaper joining at k = 300
    assert [restarted(k) for k in range(300, 600)] == clean[300:].tolist()
    s = Shaper(2, noisy)
    first, again = s.admit(42, 0.0), s.admit(42, 0.0)  # a duplicate gets the same delay
    assert (first.delay, first.lost) == (again.delay, again.lost)


def test_keyed_delays_are_independent_across_flows_seeds_and_blocks_and_follow_the_law():
    dist = parse_delay("exp:rate=2")
    a, b, c = (KeyedDelays(dist, 1, 1).first(4000), KeyedDelays(dist, 1, 2).first(4000),
               KeyedDelays(dist, 2, 1).first(4000))
    assert not np.array_equal(a, b) and not np.array_equal(a, c)
    for x in (a, b, c):
        assert stats.kstest(x, dist.delivered_cdf).pvalue > 1e-3
    # no correlation between flows, nor between consecutive blocks of one flow (|r| < 4.5 sigma)
    assert abs(stats.pearsonr(a, b).statistic) < 4.5 / np.sqrt(a.size)
    assert abs(stats.pearsonr(a[:256], a[256:512]).statistic) < 4.5 / np.sqrt(256)


def test_keyed_delays_refuse_what_the_wire_cannot_carry():
    d = KeyedDelays(parse_delay("exp:rate=1"), 0, 1)
    for bad in (-1, 2**53 + 1):
        with pytest.raises(ValueError, match="k: expected"):
            d(bad)
    with pytest.raises(ValueError, match="seed"):
        KeyedDelays(parse_delay("exp:rate=1"), -1, 1)


def test_replayed_delays_hand_back_a_recording_by_k():
    r = ReplayedDelays([0.1, np.inf, 0.3])
    assert [r(0), r(1), r(2), r(3)] == [0.1, np.inf, 0.3, np.inf]


def test_a_copy_is_carried_once_and_memory_stays_bounded():
    s = Shaper(1, ReplayedDelays([0.5] * 5000), window=100)
    assert not s.repeat(3)
    s.admit(3, 3.0)
    assert s.repeat(3) and not s.repeat(4)
    for k in range(4, 5000):
        s.admit(k, float(k))
    assert s.repeat(4999) and s.repeat(10)  # 10 is far behind the newest: too old to carry again
    assert not s.repeat(5000)
    assert len(s._seen) <= 2 * s.window + 1


def test_a_k_from_the_future_is_shaped_but_not_remembered():
    s = Shaper(1, ReplayedDelays([0.5] * 100), window=10)
    s.admit(2**53 - 1, 3.0, remember=False)  # a forged k far ahead (authentication off)
    s.admit(3, 3.0)
    assert not s.repeat(4)  # the genuine copies that follow are still carried
