"""The playback rule of ``sdnloop replay`` under a virtual clock: pace, pause, step, seek, rate,
windows and passes (``sdnloop.live.playback``)."""

from __future__ import annotations

import pytest

from sdnloop.errors import InputError
from sdnloop.live.playback import MIN_PASS_S, Playback
from sdnloop.log.selection import LogTimebase, LogWindow

T0 = 1_700_000_000_000_000_000  # a realistic Unix-ns origin: positions must stay exact near it
S = 1_000_000_000
# ten records, one per log second: 0 s, 1 s, ..., 9 s after the first
TIMES = [T0 + i * S for i in range(10)]


def play(pb: Playback, until: float, dt: float = 0.01, start: float = 0.0) -> list[tuple[float, int]]:
    """Drive ``pb`` with a virtual clock from ``start`` to ``until``: ``[(clock, index)]`` sent."""
    sent = []
    steps = round((until - start) / dt)
    for n in range(steps + 1):
        now = start + n * dt
        sent += [(now, i) for i in pb.due(now)]
    return sent


def whole(offset: float = 0.0, end: float | None = None) -> LogWindow:
    return LogWindow.from_offsets(T0, offset, end)


def test_records_come_at_their_log_times_divided_by_the_rate():
    pb = Playback(TIMES, whole(), rate=2.0)
    sent = play(pb, 6.0)
    assert [i for _, i in sent] == list(range(10))
    for now, i in sent:  # record i is due at i / 2 s; the 10 ms tick sends it within one tick
        assert i / 2 <= now + 1e-9 < i / 2 + 0.01 + 1e-9
    assert pb.finished and pb.passes_done == 1 and pb.sent == 10
    assert pb.status(6.0).state == "done"


def test_next_wake_is_the_next_records_instant():
    pb = Playback(TIMES, whole(), rate=4.0)
    assert pb.due(0.0) == [0]
    assert pb.next_wake(0.0) == pytest.approx(0.25)
    assert pb.due(0.24) == []
    assert pb.due(0.25) == [1]
    pb.pause(0.3)
    assert pb.next_wake(0.3) is None


def test_pause_holds_the_playhead_and_resume_goes_on_from_it():
    pb = Playback(TIMES, whole())
    assert [i for _, i in play(pb, 2.5)] == [0, 1, 2]
    pb.pause(2.5)
    assert play(pb, 100.0, dt=0.5, start=2.5) == []  # a long pause sends nothing
    assert pb.status(100.0).position_s == pytest.approx(2.5)
    assert pb.status(100.0).state == "paused"
    pb.resume(100.0)
    sent = play(pb, 101.6, start=100.0)
    assert [i for _, i in sent] == [3, 4]
    assert sent[0][0] == pytest.approx(100.5, abs=0.011)  # 0.5 s of log time were left to record 3


def test_start_paused_sends_nothing_until_resumed():
    pb = Playback(TIMES, whole(), paused=True)
    assert play(pb, 20.0, dt=0.5) == []
    pb.resume(20.0)
    assert pb.due(20.0) == [0]


def test_step_sends_exactly_one_record_and_stays_paused():
    pb = Playback(TIMES, whole(), paused=True)
    assert pb.step(0.0) == [0]
    assert pb.step(0.0) == [1]
    assert play(pb, 5.0) == []  # still paused
    assert pb.status(5.0).position_s == pytest.approx(1.0)
    pb.resume(5.0)
    assert [i for _, i in play(pb, 6.0, start=5.0)] == [2]  # from 1 s: record 2 a second later


def test_step_while_playing_pauses_first():
    pb = Playback(TIMES, whole())
    play(pb, 0.5)
    assert pb.step(0.5) == [1]
    assert pb.paused and play(pb, 10.0, start=0.5) == []


def test_step_through_the_end_finishes_the_last_pass():
    pb = Playback(TIMES, whole(8.0), paused=True)
    assert pb.step(0.0) == [8] and pb.step(0.0) == [9]
    assert pb.step(0.0) == [] and pb.finished and pb.passes_done == 1


def test_seek_forward_skips_and_seek_backward_repeats():
    pb = Playback(TIMES, whole())
    play(pb, 1.0)
    pb.seek(1.0, 6.0)
    assert pb.due(1.0) == [6]  # a record exactly at the new position is sent
    assert [i for _, i in play(pb, 2.0, start=1.01)] == [7]
    pb.seek(2.0, 2.5)
    assert pb.status(2.0).position_s == pytest.approx(2.5)
    assert [i for _, i in play(pb, 3.6, start=2.0)] == [3, 4]


def test_seek_while_paused_moves_the_next_step():
    pb = Playback(TIMES, whole(), paused=True)
    pb.seek_by(0.0, 5.0)
    assert pb.step(0.0) == [5]
    pb.seek_by(0.0, -4.5)
    assert pb.step(0.0) == [1]


def test_seek_is_held_inside_the_window():
    pb = Playback(TIMES, whole(2.0, 5.0), paused=True)
    pb.seek(0.0, -100.0)
    assert pb.status(0.0).position_s == pytest.approx(2.0)
    assert pb.step(0.0) == [2]
    pb.seek(0.0, 100.0)
    assert pb.status(0.0).position_s == pytest.approx(5.0)
    assert pb.step(0.0) == [] and pb.finished


def test_a_rate_change_keeps_the_position_and_changes_the_pace():
    pb = Playback(TIMES, whole())
    play(pb, 2.0)
    pb.set_rate(2.0, 4.0)
    assert pb.status(2.0).position_s == pytest.approx(2.0)
    sent = play(pb, 3.0, start=2.0)
    assert [i for _, i in sent] == [3, 4, 5, 6]  # 4 log seconds in one clock second
    with pytest.raises(InputError, match="rate"):
        pb.set_rate(3.0, 0.0)


def test_offset_and_duration_play_exactly_the_window():
    pb = Playback(TIMES, whole(2.5, 2.5 + 4.0))  # [2.5 s, 6.5 s): records 3..6
    sent = play(pb, 10.0)
    assert [i for _, i in sent] == [3, 4, 5, 6]
    assert sent[0][0] == pytest.approx(0.5, abs=0.011)  # the window starts 0.5 s before record 3
    assert pb.finished
    # the pass lasts the whole duration, not just to the last record
    pb2 = Playback(TIMES, whole(2.5, 6.5), passes=2)
    sent2 = play(pb2, 10.0)
    assert [i for _, i in sent2] == [3, 4, 5, 6] * 2
    assert sent2[4][0] == pytest.approx(4.0 + 0.5, abs=0.011)


def test_loop_wraps_to_the_window_start_and_counts_passes():
    pb = Playback(TIMES, whole(7.0), passes=None)  # records 7, 8, 9; a pass is 2 s long
    sent = play(pb, 6.99)
    assert [i for _, i in sent] == [7, 8, 9] * 3 + [7]  # the 4th pass began at 6 s
    assert pb.passes_done == 3 and not pb.finished
    wraps = [now for now, i in sent if i == 7]
    assert wraps == pytest.approx([0.0, 2.0, 4.0, 6.0], abs=0.011)


def test_passes_end_the_playback():
    pb = Playback(TIMES, whole(8.0), passes=3)
    sent = play(pb, 20.0)
    assert [i for _, i in sent] == [8, 9] * 3 and pb.finished and pb.passes_done == 3


def test_a_looped_instant_does_not_spin():
    pb = Playback(TIMES, whole(9.0), passes=None)  # one record: each pass lasts MIN_PASS_S
    sent = pb.due(1.0)
    assert len(sent) <= 1.0 / MIN_PASS_S + 1
    assert pb.next_wake(1.0) > 1.0 - 1e-12


def test_a_late_wake_sends_everything_due_at_once():
    pb = Playback(TIMES, whole())
    assert pb.due(4.5) == [0, 1, 2, 3, 4]


def test_bad_inputs_name_the_flag():
    with pytest.raises(InputError, match="--start"):
        LogWindow.from_offsets(T0, -1.0)
    with pytest.raises(InputError, match="--end"):
        LogWindow.from_offsets(T0, 2.0, 2.0)
    with pytest.raises(InputError, match="window"):
        Playback(TIMES, whole(20.0))
    with pytest.raises(InputError, match="rate"):
        Playback(TIMES, whole(), rate=-1.0)


def test_windows_that_meet_share_no_record():
    a, b = whole(0.0, 4.0), whole(4.0)
    lo_a, hi_a = a.slice(TIMES)
    lo_b, hi_b = b.slice(TIMES)
    assert (lo_a, hi_a, lo_b, hi_b) == (0, 4, 4, 10)
    assert a.contains(TIMES[3]) and not a.contains(TIMES[4]) and b.contains(TIMES[4])


def test_positions_count_from_the_logs_t0_when_only_some_topics_play():
    later = TIMES[3:]  # the topics chosen begin 3 s after the log's first record (here its t0)
    tb = LogTimebase(T0, TIMES[-1], T0)
    pb = Playback(later, LogWindow.from_offsets(T0, 4.0), timebase=tb, paused=True)
    assert pb.status(0.0).position_s == pytest.approx(4.0)
    pb.seek(0.0, 6.0)
    assert pb.step(0.0) == [3]  # index into `later`: the record at 6 s


# -- a real run's clocks: model seconds from t0, at the run's time scale -------------------------------

SCALE = 0.01  # 10 ms of log time per model second, as in a demo
RUN_T0 = T0 + 2 * S  # model time 0: 2 s of start-up after the log's first record
RUN = LogTimebase(T0, TIMES[-1], RUN_T0, SCALE, 1.0)  # record i is at model second (i - 2) * 100


def test_positions_are_model_seconds_of_the_run():
    window = RUN.window("300")  # model second 300: record 5
    pb = Playback(TIMES, window, timebase=RUN, paused=True)
    status = pb.status(0.0)
    assert status.position_s == pytest.approx(300.0) and status.end_s == pytest.approx(700.0)
    assert pb.step(0.0) == [5]
    pb.seek(0.0, 500.0)  # model second 500: record 7
    assert pb.step(0.0) == [7] and pb.status(0.0).position_s == pytest.approx(500.0)
    pb.seek_by(0.0, -150.0)  # back 150 model seconds, to 350: the next record is 6
    assert pb.status(0.0).position_s == pytest.approx(350.0) and pb.step(0.0) == [6]


def test_rate_1_plays_a_scaled_run_at_the_pace_it_was_logged():
    pb = Playback(TIMES, RUN.window("0"), timebase=RUN)  # from t0: records 2..9, one a log second
    sent = play(pb, 8.0)
    assert [i for _, i in sent] == list(range(2, 10))
    assert sent[1][0] == pytest.approx(1.0, abs=0.011)  # 1 s of log time = 100 model seconds
    assert pb.status(0.5).position_s == pytest.approx(700.0)  # done: held at the last record
