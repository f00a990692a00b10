"""sdnloop.service.stop.wait_until: one wake-up per wait, stoppable, and the clock spins the rest.

A recording stop flag and a clock whose time moves only when the wait sleeps: the waits asked
for are exactly what the rule says, whatever the machine's load.
"""

from __future__ import annotations

import pytest

from sdnloop.service.stop import StopRequested, wait_until


class FakeClock:
    """Model time = wall time (scale 1); ``sleep_until`` jumps there and records that it was asked."""

    time_scale = 1.0

    def __init__(self, spin_s: float) -> None:
        self.spin_s = spin_s
        self.t = 0.0
        self.spun_to: list[float] = []

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> float:
        self.spun_to.append(t)
        self.t = max(self.t, t)
        return self.t


class FakeStop:
    """Records each wait; a wait passes the clock's time by what was asked (the first ``early``
    waits by half of it: a wake-up before its time)."""

    def __init__(self, clock: FakeClock, early: int = 0, set_after: int | None = None) -> None:
        self.clock, self.early, self.set_after = clock, early, set_after
        self.waits: list[float] = []

    def is_set(self) -> bool:
        return self.set_after is not None and len(self.waits) >= self.set_after

    def wait(self, timeout: float) -> bool:
        self.waits.append(timeout)
        self.clock.t += timeout / 2 if len(self.waits) <= self.early else timeout
        return self.is_set()


@pytest.mark.parametrize("spin_s", [0.0, 100e-6])
def test_one_wait_on_the_stop_flag_to_the_spin_then_the_clock_spins_the_rest(spin_s):
    clock = FakeClock(spin_s)
    stop = FakeStop(clock)
    assert wait_until(clock, 0.05, stop) == pytest.approx(0.05)
    assert stop.waits == [pytest.approx(0.05 - spin_s)]  # one wake-up, not one near and one at it
    assert clock.spun_to == [0.05]


def test_a_long_wait_wakes_every_100_ms_to_check_the_flag():
    clock = FakeClock(100e-6)
    stop = FakeStop(clock)
    wait_until(clock, 0.35, stop)
    assert stop.waits[:3] == [0.1, 0.1, 0.1] and len(stop.waits) == 4
    assert stop.waits[3] == pytest.approx(0.05 - 100e-6)


def test_an_early_wake_waits_again_for_what_is_left():
    clock = FakeClock(100e-6)
    stop = FakeStop(clock, early=1)  # the first wait ends half way
    wait_until(clock, 0.03, stop)
    assert stop.waits == [pytest.approx(0.03 - 100e-6), pytest.approx((0.03 - 100e-6) / 2)]
    assert clock.spun_to == [0.03]


def test_a_time_already_past_is_not_waited_for():
    clock = FakeClock(100e-6)
    clock.t = 1.0
    stop = FakeStop(clock)
    wait_until(clock, 0.5, stop)
    assert stop.waits == [] and clock.spun_to == [0.5]


def test_a_stop_during_the_wait_raises():
    clock = FakeClock(100e-6)
    stop = FakeStop(clock, set_after=1)
    with pytest.raises(StopRequested):
        wait_until(clock, 1.0, stop)
    assert clock.spun_to == []
