"""Time values and a log's timebase: the windows of ``sdnloop convert`` and ``sdnloop replay`` read in
model seconds, periods ``k`` or wall seconds (``sdnloop.log.selection.TimeValue``, ``LogTimebase``)."""

from __future__ import annotations

import pytest

from sdnloop.errors import InputError
from sdnloop.log.contract import make_meta
from sdnloop.log.selection import LogTimebase, LogWindow, TimeValue

S = 1_000_000_000
FIRST = 1_700_000_000_000_000_000  # the log's first record (a realistic Unix-ns time)
T0 = FIRST + 2 * S  # model time 0, 2 wall seconds of start-up after the first record
SCALE = 0.01  # a demo's time scale: 10 ms of wall time per model second
LAST = T0 + round(403.9 * SCALE * S)  # the log's last record: model second 403.9


def demo_timebase(h: float | None = 1.0) -> LogTimebase:
    """A demo's log: 400 periods of h = 1 at 10 ms each, begun 2 wall seconds before t0."""
    return LogTimebase(FIRST, LAST, T0, SCALE, h)


def at_model(seconds: float) -> int:
    return T0 + round(seconds * SCALE * S)


# -- TimeValue ---------------------------------------------------------------------------------------

@pytest.mark.parametrize(("text", "value", "unit"), [
    ("10", 10.0, "s"), ("10s", 10.0, "s"), ("2.5", 2.5, "s"), ("100k", 100.0, "k"), ("3w", 3.0, "w"),
    (" 1e2 ", 100.0, "s"), ("0.5w", 0.5, "w"), (".5", 0.5, "s"), ("-5", -5.0, "s"), ("10K", 10.0, "k"),
    (7, 7.0, "s"), (2.5, 2.5, "s"),  # a JSON number (a seek's "t"): model seconds
])
def test_time_values_parse(text, value, unit):
    v = TimeValue.parse(text, "--start")
    assert (v.value, v.unit) == (value, unit)


@pytest.mark.parametrize("text", ["ten", "10 m", "10ks", "k", "", "10h", "inf", "nan", "1e400", True, None])
def test_a_bad_time_value_is_one_line_naming_the_flag_and_the_forms(text):
    with pytest.raises(InputError) as err:
        TimeValue.parse(text, "--start-offset")
    msg = str(err.value)
    assert msg.startswith("--start-offset: expected model seconds (10 or 10s), a period index (10k) or wall "
                          "seconds from the log's first record (10w)"), msg
    assert "\n" not in msg


def test_a_period_index_is_whole():
    with pytest.raises(InputError, match=r"^--start: expected a whole period index such as 10k, got '1.5k'$"):
        TimeValue.parse("1.5k", "--start")


def test_a_time_value_is_echoed_as_it_was_typed():
    assert str(TimeValue.parse("1e6", "--start")) == "1e6"
    assert str(TimeValue(30.0, "k")) == "30k" and str(TimeValue(2.5)) == "2.5"
    assert TimeValue.parse("10s", "t") == TimeValue.parse("10", "t") == TimeValue(10.0)


# -- LogTimebase: positions --------------------------------------------------------------------------

def test_model_seconds_count_from_t0_at_the_time_scale():
    tb = demo_timebase()
    assert tb.position_ns(TimeValue(10.0), "--start") == at_model(10)
    assert tb.position_ns(TimeValue(100.0, "k"), "--start") == at_model(100)
    assert tb.position_ns(TimeValue(3.0, "w"), "--start") == FIRST + 3 * S  # wall: from the first record
    assert tb.length_ns(TimeValue(10.0), "--duration") == round(10 * SCALE * S)
    assert tb.length_ns(TimeValue(1.0, "w"), "--duration") == S
    assert tb.model_s(at_model(20.5)) == pytest.approx(20.5)
    assert tb.model_s(FIRST) == pytest.approx(-200.0)  # the start-up: negative model seconds


def test_periods_follow_h():
    tb = LogTimebase(FIRST, LAST, T0, SCALE, 0.5)
    assert tb.position_ns(TimeValue(10.0, "k"), "--start") == at_model(5.0)
    assert tb.k_at(at_model(5.0)) == 10 and tb.k_at(at_model(5.49)) == 10 and tb.k_at(at_model(5.5)) == 11
    assert tb.k_at(at_model(-0.1)) is None  # before t0: no period yet


def test_k_on_a_log_without_h_names_the_flag_and_the_other_forms():
    with pytest.raises(InputError, match=r"^--start: 30k counts periods, .*no h; give model seconds \(30\)"):
        demo_timebase(h=None).window("30k")


def test_of_log_reads_t0_time_scale_and_h_from_the_meta():
    meta = make_meta({"h": 0.5, "A": 0.25}, loop="loop1", seed=1, t0=T0 / 1e9, time_scale=SCALE)
    tb = LogTimebase.of_log(meta, FIRST, LAST)
    assert (tb.first_ns, tb.last_ns, tb.time_scale, tb.h) == (FIRST, LAST, SCALE, 0.5)
    assert abs(tb.t0_ns - T0) < 1000  # t0 is a float of Unix seconds: exact to well under a microsecond


def test_describe_says_the_unit_asked_first():
    tb = demo_timebase()
    assert tb.describe(at_model(20.5)) == "model second 20.5 (k = 20)"
    assert tb.describe(at_model(20.5), "k") == "k = 20 (model second 20.5)"
    assert tb.describe(FIRST + S, "w") == "wall second 1 from the log's first record (model second -100)"
    assert tb.describe(at_model(20), "w") == ("wall second 2.2 from the log's first record (model second 20, "
                                              "k = 20)")


# -- LogTimebase: windows (the issue: a demo's log, cut in model seconds) -----------------------------

def test_a_window_in_model_seconds_of_a_demo_log():
    tb = demo_timebase()
    # the log is 6 wall seconds long: 10 and 20 are model seconds, not wall ones
    assert tb.window("10", "20") == LogWindow(at_model(10), at_model(20))
    assert tb.window("10s", "20s") == tb.window("10k", "20k") == tb.window("10", "20k")
    assert tb.window("30", duration="10", start_flag="--start-offset", end_flag="--duration") == \
        LogWindow(at_model(30), at_model(40))
    assert tb.window("100k") == LogWindow(at_model(100), None)
    assert tb.window("1w", "2w") == LogWindow(FIRST + S, FIRST + 2 * S)
    assert tb.window("30", duration="1w") == LogWindow(at_model(30), at_model(30) + S)


def test_no_start_is_the_logs_first_record_and_start_0_is_t0():
    tb = demo_timebase()
    assert tb.window() == LogWindow(FIRST, None)  # the start-up before t0 kept
    assert tb.window(end="5") == LogWindow(FIRST, at_model(5))
    assert tb.window("0") == LogWindow(T0, None)
    assert tb.window("0w") == LogWindow(FIRST, None)


@pytest.mark.parametrize(("start", "message"), [
    ("1e6", "--start: expected model seconds in [0, 403.9] (the log's last record is at k = 403), got 1e6"),
    ("-1", "--start: expected model seconds in [0, 403.9] (the log's last record is at k = 403), got -1"),
    ("404", "--start: expected model seconds in [0, 403.9] (the log's last record is at k = 403), got 404"),
    ("500k", "--start: expected a period index k in [0, 403] (the log's last record is at model second "
             "403.9), got 500k"),
    ("7w", "--start: expected wall seconds from the log's first record in [0, 6.039] (the log's last record "
           "is at model second 403.9, k = 403), got 7w"),
])
def test_a_start_outside_the_log_names_the_range_in_its_unit(start, message):
    with pytest.raises(InputError) as err:
        demo_timebase().window(start, None)
    assert str(err.value) == message


def test_a_log_that_ended_before_t0_is_cut_in_wall_seconds_only():
    tb = LogTimebase(FIRST, T0 - S, T0, SCALE, 1.0)  # it stopped in the start-up
    with pytest.raises(InputError, match=r"^--start: the log ends before t0 \(at model second -100\); "
                                         r"expected wall seconds from its first record \(such as 0.5w\), "
                                         r"got 0$"):
        tb.window("0")
    assert tb.window("0.5w") == LogWindow(FIRST + S // 2, None)


def test_the_named_bounds_are_accepted():
    tb = demo_timebase()
    assert tb.window("403.9").start_ns == LAST and tb.window("403k").start_ns == at_model(403)
    assert tb.window("0").start_ns == T0 and tb.window("6.039w").start_ns <= LAST


def test_a_bad_end_names_its_flag_and_where_the_window_begins():
    tb = demo_timebase()
    with pytest.raises(InputError, match=r"^--end: expected model seconds > 20 \(--start 20 is at k = 20\), "
                                         r"got 10$"):
        tb.window("20", "10")
    with pytest.raises(InputError, match=r"^--end: expected a period index k > 20 .*got 20k$"):
        tb.window("20", "20k")
    with pytest.raises(InputError, match=r"^--end: expected model seconds >= 0, got -3$"):
        tb.window(None, "-3")
    with pytest.raises(InputError, match=r"^--end: expected model seconds \(10 or 10s\)"):
        tb.window("10", "20x")


@pytest.mark.parametrize("duration", ["0", "-2", "0k", "0w"])
def test_a_duration_is_a_length_above_0(duration):
    with pytest.raises(InputError, match=r"^--duration: expected a length > 0 in model seconds"):
        demo_timebase().window("30", duration=duration, start_flag="--start-offset", end_flag="--duration")


def test_a_bad_start_offset_names_its_own_flag():
    with pytest.raises(InputError, match=r"^--start-offset: expected model seconds in \[0, 403.9\]"):
        demo_timebase().window("1000", start_flag="--start-offset")


def test_a_virtual_log_reads_model_seconds_as_its_log_seconds():
    """A simulated log has t0 = 0 and time scale 1 and begins at 0: all three forms agree."""
    tb = LogTimebase(0, 5 * S, 0, 1.0, 1.0)
    assert tb.window("1", "3") == tb.window("1w", "3w") == tb.window("1k", "3k") == LogWindow(S, 3 * S)
