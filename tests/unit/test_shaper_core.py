"""pathsim.shaper_core: every rule for a copy on a flow, fed hand-made events (no Zenoh, no sleep)."""

from __future__ import annotations

import math

import pytest
from helpers import agreed_macs

from pathsim.shaper import Shaper
from pathsim.shaper_core import (
    Arrival,
    Fault,
    Forward,
    Refused,
    Release,
    Shaped,
    ShaperCore,
    Unparsed,
    Wake,
)
from sdnloop.wire import LinkMacs, pack_command, pack_copies, unpack_command

H, LEAD, LOOP = 0.5, 0.01, "loop1"


class Draws:
    """Delays by ``k`` (missing: 0.2; ``inf``: lost), and a duplicate's when ``dup`` is given."""

    def __init__(self, delays: dict[int, float] | None = None, dup: dict[int, float] | None = None) -> None:
        self.delays, self.dup = delays or {}, dup
        self.duplicates = dup is not None

    def __call__(self, k: int) -> float:
        return self.delays.get(k, 0.2)

    def duplicate(self, k: int) -> float:
        return (self.dup or {}).get(k, math.inf)


def make(draws: dict[int, Draws] | None = None, macs=None, lead: float = LEAD) -> ShaperCore:
    draws = draws or {1: Draws(), 2: Draws()}
    return ShaperCore({i: Shaper(i, d, lead=lead) for i, d in draws.items()}, H, macs=macs)


def copy(k: int, flow: int = 1, u=(1.0,), macs=None) -> bytes:
    return pack_command(LOOP, k, flow, k, k * H, list(u), macs)


def feed(core: ShaperCore, k: int, now: float, flow: int = 1, payload: bytes | None = None) -> list:
    checked = core.check(flow, copy(k, flow) if payload is None else payload, now)
    assert checked is not None
    return core.on_copy(checked)


def test_a_copy_on_a_flow_not_served_or_no_flow_is_ignored():
    core = make({2: Draws()})
    assert core.check(1, copy(0), 0.0) is None
    assert core.check(None, copy(0), 0.0) is None
    assert core.counts["admitted"] == 0


def test_a_believed_copy_is_shaped_from_kh_and_held_until_t_out_minus_lead():
    core = make({1: Draws({3: 0.3})})
    payload = copy(3)
    checked = core.check(1, payload, 1.6)  # k = 3 sent at 1.5, came 0.1 later
    assert checked == Arrival(1, payload, 1.6, 3, 1.5, True)
    (wake,) = core.on_copy(checked)
    assert wake == Wake(pytest.approx(1.5 + 0.3 - LEAD))
    assert core.next_release() == wake.t
    assert core.on_tick(wake.t - 1e-9) == []
    (rel,) = core.on_tick(wake.t)
    assert isinstance(rel, Release) and rel.payload == payload and rel.flow == 1
    assert rel.t_due == wake.t and rel.t_recv == 1.6 and not rel.on_arrival
    assert rel.decision.t_in == 1.5 and rel.decision.delay == 0.3
    assert core.counts["admitted"] == 1 and core.counts["released"] == 1
    assert core.next_release() is None


def test_a_released_copy_is_recorded_with_the_time_stamped_before_its_put():
    core = make({1: Draws({0: 0.3})})
    feed(core, 0, 0.05)
    (rel,) = core.on_tick(1.0)
    shaped = rel.shaped(0.2901)
    assert shaped == Shaped(rel.decision, 0.05, 0.2901)
    assert shaped.topic == "/flow/1/shaped"
    assert shaped.fields() == dict(k=0, flow=1, t_in=0.0, delay=0.3, t_out=0.3, t_recv=0.05, t_release=0.2901)


def test_a_k_not_sent_yet_is_shaped_from_its_arrival_and_not_remembered():
    core = make({1: Draws({9: 0.3})})
    now = 1.0  # u_9 is sent at 4.5: more than one period ahead of now
    checked = core.check(1, copy(9), now)
    assert isinstance(checked, Arrival) and not checked.believed and checked.t_in == now
    assert core.on_copy(checked) == [Wake(pytest.approx(now + 0.3 - LEAD))]
    # not remembered: the genuine u_9, when it is sent, is not refused as a repeat
    effects = feed(core, 9, 4.6)
    assert effects == [Wake(pytest.approx(4.5 + 0.3 - LEAD))]
    assert core.counts["admitted"] == 2 and core.counts["refused"] == 0


def test_the_first_k_beyond_one_period_of_slack_is_not_believed():
    core = make()
    assert core.check(1, copy(3), 3 * H - H).believed  # t0 + kh <= now + h: sent by now
    assert not core.check(1, copy(3), 3 * H - H - 1e-9).believed


def test_a_repeat_of_a_k_carried_before_is_refused_not_shaped():
    core = make()
    feed(core, 0, 0.05)
    assert feed(core, 0, 0.06) == [Fault("refused_copy", {"flow": 1, "k": 0, "reason": "duplicate"}, 0.06)]
    assert core.counts["refused"] == 1 and core.counts["admitted"] == 1
    assert len(core.shapers[1]) == 1
    # the same k on another flow is that flow's copy, not a repeat
    assert feed(core, 0, 0.07, flow=2) == [Wake(pytest.approx(0.2 - LEAD))]


def test_a_copy_older_than_the_window_is_refused():
    core = ShaperCore({1: Shaper(1, Draws(), window=2)}, H)
    for k in (0, 5):
        feed(core, k, k * H)
    (fault,) = feed(core, 2, 5 * H)  # 2 < 5 - window
    assert fault.kind == "refused_copy" and fault.detail["reason"] == "duplicate"


def test_a_lost_copy_is_recorded_at_once_and_never_released():
    core = make({1: Draws({0: math.inf})})
    (rec,) = feed(core, 0, 0.05)
    assert isinstance(rec, Shaped) and rec.decision.lost and rec.t_recv == 0.05 and rec.t_release is None
    assert rec.fields() == dict(k=0, flow=1, t_in=0.0, delay=None, t_out=None, t_recv=0.05, t_release=None)
    assert core.counts["lost"] == 1 and core.counts["admitted"] == 1
    assert core.next_release() is None and core.on_tick(math.inf) == [] and core.on_stop() == []


def test_a_copy_due_when_it_comes_is_released_at_once_with_the_flows_other_due_copies():
    core = make({1: Draws({0: 0.3, 1: 0.05}), 2: Draws({0: 0.4})})
    feed(core, 0, 0.05)  # held on flow 1 until 0.29
    feed(core, 0, 0.05, flow=2)  # held on flow 2 until 0.39
    # u_1 (sent at 0.5) came late through software: due at 0.54, it comes at 0.6
    effects = feed(core, 1, 0.6)
    assert [type(e) for e in effects] == [Release, Release]
    assert [(e.decision.k, e.on_arrival) for e in effects] == [(0, True), (1, True)]
    assert effects[1].t_due == pytest.approx(0.5 + 0.05 - LEAD) and effects[1].t_recv == 0.6
    assert core.next_release() == pytest.approx(0.4 - LEAD)  # another flow's copy waits for a tick
    assert core.counts["released"] == 2


def test_a_zero_delay_copy_leaves_at_once():
    core = make({1: Draws({0: 0.0})}, lead=0.0)
    (rel,) = feed(core, 0, 0.0)
    assert isinstance(rel, Release) and rel.on_arrival and rel.t_due == 0.0


def test_a_duplicating_flow_releases_the_same_bytes_twice_the_duplicate_marked():
    core = make({1: Draws({0: 0.3}, dup={0: 0.1})})
    payload = copy(0)
    effects = feed(core, 0, 0.05, payload=payload)
    assert effects == [Wake(pytest.approx(0.1 - LEAD))]  # the earliest of the two
    first, second = core.on_tick(1.0)
    assert first.payload == second.payload == payload
    assert first.decision.duplicate and not second.decision.duplicate
    assert first.shaped(0.09).fields()["duplicate"] is True
    assert "duplicate" not in second.shaped(0.29).fields()
    assert core.counts["admitted"] == 1 and core.counts["released"] == 2


def test_a_lost_copy_whose_duplicate_gets_through_is_recorded_lost_then_the_duplicate_held():
    core = make({1: Draws({0: math.inf}, dup={0: 0.1})})
    lost, wake = feed(core, 0, 0.05)
    assert isinstance(lost, Shaped) and lost.decision.lost and wake == Wake(pytest.approx(0.1 - LEAD))
    (rel,) = core.on_tick(1.0)
    assert rel.decision.duplicate and core.counts["lost"] == 1


def test_a_tick_releases_flow_by_flow_each_in_release_order():
    core = make({1: Draws({0: 0.3, 1: 0.1}), 2: Draws({0: 0.2})})
    feed(core, 0, 0.05, flow=1)  # t_out 0.3
    feed(core, 1, 0.5, flow=1)  # t_out 0.6
    feed(core, 0, 0.05, flow=2)  # t_out 0.2: the earliest, released after flow 1's at a tick
    assert core.next_release() == pytest.approx(0.2 - LEAD)
    released = core.on_tick(1.0)
    assert [(r.flow, r.decision.k) for r in released] == [(1, 0), (1, 1), (2, 0)]


def test_copies_still_held_at_the_end_are_recorded_as_never_released():
    core = make({1: Draws({0: 5.0}), 2: Draws({0: 0.1})})
    feed(core, 0, 0.05)
    feed(core, 0, 0.07, flow=2)
    effects = core.on_stop()
    assert [(e.decision.flow, e.t_recv, e.t_release) for e in effects] == [(1, 0.05, None), (2, 0.07, None)]
    assert all(isinstance(e, Shaped) for e in effects)
    assert core.counts["unreleased_at_stop"] == 2 and core.counts["released"] == 0


def test_unparsed_payloads_are_forwarded_as_they_came_and_counted():
    core = make()
    checked = core.check(2, b"junk", 0.3)
    assert isinstance(checked, Unparsed) and checked.forward == Forward(2, b"junk")
    (fault,) = core.on_copy(checked)
    assert fault.kind == "forwarded_unparsed" and fault.detail["flow"] == 2 and fault.t == 0.3
    assert fault.detail["reason"] == checked.reason and checked.reason
    assert core.counts["forwarded_unparsed"] == 1 and core.counts["admitted"] == 0


def test_the_check_changes_nothing():
    core = make()
    for payload in (copy(0), b"junk"):
        core.check(1, payload, 0.05)
    assert core.counts == dict.fromkeys(core.counts, 0) and len(core.shapers[1]) == 0


def test_with_authentication_only_the_controllers_genuine_copy_of_this_flow_is_carried():
    macs = agreed_macs(LOOP, 2)
    other_run = agreed_macs(LOOP, 2)  # the same identities, another run: other link keys
    core = make(macs=macs["pathsim"])
    one, two = pack_copies(LOOP, 0, [1, 2], 0, 0.0, [1.0], macs["controller"])
    released = core.check(1, one, 0.05)
    # the actuator holds the command key and flow 1's rx key, not the controller's key to the shaper
    actuators = LinkMacs({"command": macs["actuator"].keys["command"], "tx/1": macs["actuator"].keys["rx/1"]})
    refused = [
        ("unsigned", copy(0)),
        ("bad_mac", copy(0, macs=other_run["controller"])),
        ("bad_mac", copy(0, macs=actuators)),
        ("bad_flow", two),  # flow 2's genuine copy presented on flow 1
        ("malformed", b"junk"),  # refused, not forwarded: the shaper carries genuine copies only
    ]
    for reason, payload in refused:
        checked = core.check(1, payload, 0.05)
        assert isinstance(checked, Refused) and checked.detail["reason"] == reason, reason
        (fault,) = core.on_copy(checked)
        assert fault.kind == "refused_copy" and fault.detail["flow"] == 1 and fault.t == 0.05
        assert fault.detail["reason"] == reason
    assert core.counts["refused"] == len(refused) and core.counts["admitted"] == 0
    assert isinstance(released, Arrival) and isinstance(core.check(2, two, 0.05), Arrival)
    # what it releases carries its own tag for the actuator in place of the controller's for it
    assert released.payload[:-16] == one[:-16] and released.payload[-16:] != one[-16:]
    _, tags, body = unpack_command(released.payload)
    assert macs["actuator"].failure("rx/1", body + tags[:16], tags[16:]) is None
    assert macs["actuator"].failure("command", body, tags[:16]) is None


def test_a_bad_period_is_refused():
    with pytest.raises(ValueError):
        ShaperCore({1: Shaper(1, Draws())}, 0.0)
