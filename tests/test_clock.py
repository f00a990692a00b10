"""sdnloop.clock: model time mapping, precise waits, the virtual clock."""

import time

import numpy as np
import pytest

from sdnloop.clock import VirtualClock, WallClock


def test_model_time_is_scaled_wall_time_since_t0():
    t0 = time.time() + 0.05
    clock = WallClock(t0, time_scale=0.01)
    assert clock.now() < 0  # before the run starts
    t = clock.sleep_until(2.0)  # 2 model seconds = 20 ms wall after t0
    wall = time.time()
    assert t >= 2.0
    assert abs((wall - t0) / 0.01 - t) < 0.2  # 2 ms wall tolerance, in model seconds
    assert clock.wall_of(2.0) == pytest.approx(t0 + 0.02)


def test_two_clocks_with_the_same_t0_agree():
    t0 = time.time()
    a, b = WallClock(t0, 0.5), WallClock(t0, 0.5)
    assert abs(a.now() - b.now()) < 1e-3


def test_sleep_until_wakes_never_early_and_close_to_the_target():
    clock = WallClock(time.time(), time_scale=1.0)
    errors = []
    start = clock.now()
    for i in range(200):  # 200 waits of 1 ms: bounded in count and time
        target = start + 0.005 + i * 0.001
        clock.sleep_until(target)
        errors.append(clock.now() - target)
    errors = np.array(errors)
    assert errors.min() >= 0.0
    # the spin phase makes the wake-up precise; generous bound for a shared 2-core machine
    assert np.median(errors) < 100e-6
    assert np.percentile(errors, 90) < 1e-3


def test_sleep_until_a_past_time_returns_at_once():
    clock = WallClock(time.time() - 10, time_scale=1.0)
    t_before = time.perf_counter()
    assert clock.sleep_until(1.0) >= 10
    assert time.perf_counter() - t_before < 0.01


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
