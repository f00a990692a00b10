"""sdnloop.clock: model time mapping, precise waits, the virtual clock."""

import threading
import time

import numpy as np
import pytest

from sdnloop.clock import SPIN_METER, SpinMeter, SpinTotals, VirtualClock, WallClock, sent_by


def test_model_time_is_scaled_wall_time_since_t0():
    t0 = time.time() + 0.05
    clock = WallClock(t0, time_scale=0.01)
    assert clock.now() < 0  # before the run starts
    t = clock.sleep_until(2.0)  # 2 model seconds = 20 ms wall after t0
    wall = time.time()
    assert t >= 2.0
    # read after the wake-up, so wall time is at least t; the bound only has to tell a scaled clock
    # (2 model s = 20 ms) from an unscaled one (2 s): 50 ms of wall slack for a loaded machine
    assert -1e-3 <= (wall - t0) / 0.01 - t < 5.0
    assert clock.wall_of(2.0) == pytest.approx(t0 + 0.02)


def test_two_clocks_with_the_same_t0_agree():
    t0 = time.time()
    a, b = WallClock(t0, 0.5), WallClock(t0, 0.5)
    # each maps perf_counter to Unix time with one pair of readings: they agree to far better than a
    # period; 5 ms wall allows a preemption between the readings on a loaded machine
    assert abs(a.now() - b.now()) < 1e-2


def test_sleep_until_never_wakes_early():
    """Behaviour, not precision: every wake-up is at or after its target, and not grossly late (a
    period of 1 ms missed every time would be a bug). The precision figures (median, p99 of the
    wake-up error) are measured by ``bench/bench_live.py`` on a quiet machine."""
    clock = WallClock(time.time(), time_scale=1.0)
    errors = []
    start = clock.now()
    for i in range(200):  # 200 waits of 1 ms: bounded in count and time
        target = start + 0.005 + i * 0.001
        woke = clock.sleep_until(target)
        assert woke >= target
        errors.append(clock.now() - target)
    errors = np.array(errors)
    assert errors.min() >= 0.0
    assert np.median(errors) < 5e-3  # a loaded 2-core machine meets this; a clock off by a scale does not


def test_sleep_until_reaches_a_scaled_target_not_the_model_seconds():
    clock = WallClock(time.time(), time_scale=0.001)  # 1 model second = 1 ms wall
    t_before = time.perf_counter()
    assert clock.sleep_until(clock.now() + 20.0) >= 0  # 20 model seconds = 20 ms wall
    waited = time.perf_counter() - t_before
    assert 0.02 <= waited < 1.0


def test_sleep_until_a_past_time_returns_at_once():
    clock = WallClock(time.time() - 10, time_scale=1.0)
    t_before = time.perf_counter()
    assert clock.sleep_until(1.0) >= 10
    # no sleep: far below the 9 s a sleep towards the (past) target's distance would take
    assert time.perf_counter() - t_before < 1.0


@pytest.mark.parametrize("kwargs", [{"time_scale": 0}, {"time_scale": -1}, {"spin_s": -1e-3}])
def test_wall_clock_rejects_bad_arguments(kwargs):
    with pytest.raises(ValueError):
        WallClock(time.time(), **kwargs)


def test_virtual_clock_jumps_and_never_goes_back():
    c = VirtualClock()
    assert c.now() == 0.0
    assert c.sleep_until(3.5) == 3.5
    assert c.sleep_until(1.0) == 3.5
    assert c.advance(0.5) == 4.0
    with pytest.raises(ValueError):
        c.advance(-1)


def test_a_command_is_sent_by_now_up_to_one_period_ahead_and_not_after():
    # the actuator's future rule and the shaper's belief in k: u_k is sent at t0 + kh
    assert sent_by(3, 0.5, now=1.0)  # kh = 1.5 = now + h: on the edge, believed
    assert not sent_by(4, 0.5, now=1.0)  # kh = 2.0 > now + h
    assert sent_by(4, 0.5, now=1.0, t0=-0.5) and not sent_by(3, 0.5, now=1.0, t0=0.1)


def test_each_wait_accounts_its_spin_phase_to_the_calling_thread():
    """The spin's CPU and wall time go to the clock's meter, per thread; a wait that starts past its
    target spins for no time and still counts as a wait. (What a spin costs is a benchmark's
    figure; here only what is accounted where.)"""
    meter = SpinMeter()
    clock = WallClock(time.time(), time_scale=1.0, spin_s=1e-3, meter=meter)
    assert meter.total() == SpinTotals()
    clock.sleep_until(clock.now() + 0.5e-3)  # within spin_s: the whole wait is the spin phase
    clock.sleep_until(clock.now() - 1.0)  # past: no spin
    totals = meter.total()
    assert totals.waits == 2
    assert totals.wall_s > 0
    assert 0 <= totals.cpu_s <= totals.wall_s + 0.01  # CPU time never above the wall's (+ a tick)
    assert meter.by_thread() == {threading.get_native_id(): totals}


def test_the_meter_keeps_each_thread_apart_and_outlives_it():
    meter = SpinMeter()
    meter.add(0.25, 1.0)
    ids: list[int] = []

    def other() -> None:
        ids.append(threading.get_native_id())
        meter.add(0.5, 2.0)
        meter.add(0.125, 0.5)

    t = threading.Thread(target=other)
    t.start()
    t.join()  # ended: its totals stay
    by = meter.by_thread()
    assert by[threading.get_native_id()] == SpinTotals(0.25, 1.0, 1)
    assert by[ids[0]] == SpinTotals(0.625, 2.5, 2)
    assert meter.total() == SpinTotals(0.875, 3.5, 3)
    assert meter.total() - by[ids[0]] == by[threading.get_native_id()]


def test_a_clock_accounts_to_the_process_meter_unless_given_its_own():
    assert WallClock(time.time()).meter is SPIN_METER
    own = SpinMeter()
    assert WallClock(time.time(), meter=own).meter is own
