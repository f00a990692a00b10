"""sdnloop.plant_core: every rule for an apply and a sample, fed hand-made events (no Zenoh, no sleep)."""

import numpy as np
import pytest
from helpers import agreed_macs

from sdnloop.plant import Plant
from sdnloop.plant_core import Done, Fault, PlantCore, PublishSample, RecordSample, Wake
from sdnloop.wire import ApplyPacket, LinkMacs, pack_apply, unpack_state

A_H = np.array([[1.0, 0.1], [0.0, 0.9]])
B_H = np.array([[0.005], [0.1]])
X0 = [1.0, -0.5]
H, D, STEPS = 0.5, 2, 4  # samples j = 0..STEPS+D, intervals 0..STEPS+D-1
LOOP = "loop1"


def make(**kw) -> PlantCore:
    args = dict(d=D, h=H, steps=STEPS)
    args.update(kw)
    return PlantCore(LOOP, Plant(A_H, B_H, X0), **args)


def apply(k, u=(1.0,), loop=LOOP, macs=None, t_applied=None) -> bytes:
    t_d = (k + D) * H
    return pack_apply(loop, k, k, t_d, t_d if t_applied is None else t_applied, True, 1, list(u), macs)


def reference(inputs) -> list[list[float]]:
    """x_0, x_1, ... of the bare integrator holding ``inputs`` (None: zero) in order."""
    plant = Plant(A_H, B_H, X0)
    xs = [list(plant.x)]
    for v in inputs:
        xs.append(list(plant.step(v)))
    return xs


def tick(core: PlantCore, j: int, now: float | None = None) -> list:
    return core.on_tick(j, j * H if now is None else now)


def sample_x(effects) -> list[float]:
    (rec,) = [e for e in effects if isinstance(e, RecordSample)]
    return rec.x


def faults(effects) -> list[Fault]:
    return [e for e in effects if isinstance(e, Fault)]


def test_the_periods_before_d_integrate_zero_at_the_start():
    core = make()
    assert core.integrated == D and core.plant.k == D  # before any tick or apply
    ref = reference([None] * D)
    for j in range(D + 1):
        effects = tick(core, j)
        assert sample_x(effects) == ref[j] and not faults(effects)


def test_an_apply_in_time_is_held_over_its_interval_k_plus_d():
    core = make()
    assert core.on_apply(apply(0, [2.0]), 0.9) == []
    assert core.integrated == D + 1
    xs = [sample_x(tick(core, j)) for j in range(D + 2)]
    assert xs == reference([None] * D + [[2.0]])
    assert core.counts == {"bad_apply": 0, "apply_missing": 0, "apply_late": 0}


def test_a_tick_publishes_the_prepared_sample_then_records_it_then_wakes_at_the_next_instant():
    core = make()
    effects = tick(core, 0)
    assert [type(e) for e in effects] == [PublishSample, RecordSample, Wake]
    pub, rec, wake = effects
    (_, k, seq, t, x), _, _ = unpack_state(pub.payload)
    assert (k, seq, t, list(x)) == (0, 0, 0.0, X0)
    assert (rec.j, rec.t, rec.x) == (0, 0.0, X0)
    assert wake == Wake(1, H) == core.next_wake


def test_an_apply_missing_at_the_next_instant_integrates_zero_and_records_apply_missing():
    core = make()
    for j in range(D + 1):
        tick(core, j)
    effects = tick(core, D + 1, now=(D + 1) * H + 0.01)  # no apply for k = 0 came in
    assert [type(e) for e in effects] == [PublishSample, Fault, RecordSample, Wake]  # the put first
    (f,) = faults(effects)
    assert (f.kind, f.detail, f.t) == ("apply_missing", {"k": 0, "t": (D + 1) * H + 0.01}, (D + 1) * H + 0.01)
    assert sample_x(effects) == reference([None] * (D + 1))[-1]
    assert core.counts["apply_missing"] == 1


def test_an_apply_for_an_interval_already_integrated_is_late_and_changes_nothing():
    core = make()
    for j in range(D + 2):
        tick(core, j)  # k = 0 was missing: zero held
    x_before, integrated = list(core.plant.x), core.integrated
    effects = core.on_apply(apply(0, [5.0], t_applied=D * H + 0.3), (D + 1) * H + 0.2)
    assert effects == [Fault("apply_late", {"k": 0, "t_applied": D * H + 0.3}, (D + 1) * H + 0.2)]
    assert list(core.plant.x) == x_before and core.integrated == integrated
    assert core.counts["apply_late"] == 1


def test_a_repeat_of_an_integrated_apply_is_late():
    core = make()
    core.on_apply(apply(0, [2.0]), 0.9)
    assert faults(core.on_apply(apply(0, [2.0]), 0.95))[0].kind == "apply_late"
    assert [sample_x(tick(core, j)) for j in range(D + 2)] == reference([None] * D + [[2.0]])


def test_out_of_order_applies_are_held_and_integrated_in_order():
    core = make()
    assert core.on_apply(apply(2, [3.0]), 0.1) == []  # k = 2 ahead of k = 0 and 1: held
    assert core.on_apply(apply(1, [2.0]), 0.2) == []
    assert core.integrated == D  # still waiting for k = 0
    core.on_apply(apply(0, [1.0]), 0.3)
    assert core.integrated == D + 3
    xs = [sample_x(tick(core, j)) for j in range(D + 4)]
    assert xs == reference([None] * D + [[1.0], [2.0], [3.0]])


def test_a_second_apply_for_a_held_interval_replaces_the_first():
    core = make()
    core.on_apply(apply(1, [2.0]), 0.1)
    core.on_apply(apply(1, [4.0]), 0.2)
    core.on_apply(apply(0, [1.0]), 0.3)
    assert [sample_x(tick(core, j)) for j in range(D + 3)] == reference([None] * D + [[1.0], [4.0]])
    assert core.counts == {"bad_apply": 0, "apply_missing": 0, "apply_late": 0}


def test_a_missing_apply_lets_the_held_ones_after_it_through():
    core = make()
    core.on_apply(apply(1, [2.0]), 0.1)  # k = 0 never comes
    for j in range(D + 1):
        tick(core, j)
    effects = tick(core, D + 1)
    assert [f.detail["k"] for f in faults(effects)] == [0]
    assert core.integrated == D + 2  # zero for k = 0, then k = 1's input
    assert sample_x(tick(core, D + 2)) == reference([None] * (D + 1) + [[2.0]])[-1]


def test_an_apply_beyond_the_run_is_refused():
    core = make()
    effects = core.on_apply(apply(STEPS, [1.0]), 0.1)  # interval STEPS + D: no sample after it
    assert effects == [Fault("bad_apply", {"k": STEPS, "reason": "out_of_range"}, 0.1)]
    assert core.integrated == D and core.counts["bad_apply"] == 1
    assert core.on_apply(apply(STEPS - 1, [1.0]), 0.2) == []  # the last one that is in range


@pytest.mark.parametrize("payload, why", [
    (b"not an apply", "bad_magic"),
    (apply(0, [1.0, 2.0]), "wrong_length"),  # q = 1
])
def test_an_unreadable_apply_is_refused(payload, why):
    core = make()
    (f,) = core.on_apply(payload, 0.1)
    assert f.kind == "bad_apply" and isinstance(f.detail, str) and f.detail.startswith(why)
    assert core.integrated == D and core.counts["bad_apply"] == 1


def test_another_loops_apply_is_refused():
    core = make()
    assert core.on_apply(apply(0, loop="loop2"), 0.1) == [
        Fault("bad_apply", "loop 'loop2', expected 'loop1'", 0.1)]
    assert core.integrated == D


def test_only_the_actuators_tag_moves_the_plant():
    macs = agreed_macs(LOOP, 2)
    other_run = agreed_macs(LOOP, 2)
    core = make(macs=macs["plant"])
    controllers = LinkMacs({"apply": macs["controller"].keys["command"]})  # a key the controller holds
    refused = [
        apply(0),  # untagged
        apply(0, macs=controllers),  # another link's key
        apply(0, macs=other_run["actuator"]),  # the actuator's, another run's
    ]
    forged = bytearray(apply(0, [1.0], macs=macs["actuator"]))
    forged[-24:-16] = apply(0, [9.0])[-8:]  # u changed after tagging
    refused.append(bytes(forged))
    reasons = [f.detail["reason"] for p in refused for f in core.on_apply(p, 0.1)]
    assert reasons == ["unsigned", "bad_mac", "bad_mac", "bad_mac"]
    assert core.integrated == D and core.counts["bad_apply"] == 4
    assert core.on_apply(apply(0, [1.0], macs=macs["actuator"]), 0.2) == []
    assert core.integrated == D + 1
    # the samples the core publishes carry the plant's tag for the controller
    pub = next(e for e in tick(core, 0) if isinstance(e, PublishSample))
    _, tag, tagged = unpack_state(pub.payload)
    assert macs["controller"].failure("state", tagged, tag) is None


def test_a_sample_is_tagged_under_the_key_the_link_has_when_it_is_published():
    """The plant prepares x_j early; a controller's key that came (or changed) since is the one used."""
    macs = agreed_macs(LOOP, 2)
    plants = LinkMacs()  # no key yet when x_0 is prepared
    core = make(macs=plants)
    plants.keys.update(macs["plant"].keys)
    pub = next(e for e in tick(core, 0) if isinstance(e, PublishSample))
    _, tag, tagged = unpack_state(pub.payload)
    assert macs["controller"].failure("state", tagged, tag) is None


def test_an_apply_packet_model_is_taken_as_its_unsigned_bytes():
    core = make()
    model = ApplyPacket(loop=LOOP, k=0, seq=0, t_deadline=D * H, t_applied=D * H, applied=True, flow=1,
                        u=[2.0])
    assert core.on_apply(model, 0.1) == []
    assert core.integrated == D + 1


def test_the_last_sample_is_done_and_ticks_come_in_order():
    core = make()
    with pytest.raises(ValueError, match="j=0"):
        core.on_tick(1, H)
    for k in range(STEPS):
        core.on_apply(apply(k, [float(k)]), 0.1)
    effects = [tick(core, j) for j in range(STEPS + D + 1)]
    assert all(isinstance(e[-1], Wake) for e in effects[:-1])
    assert effects[-1][-1] == Done(STEPS + D + 1)
    assert core.next_j == STEPS + D + 1
    assert core.x_published == reference([None] * D + [[float(k)] for k in range(STEPS)])[-1]


@pytest.mark.parametrize("kw", [dict(d=0), dict(h=0.0), dict(steps=-1)])
def test_bad_parameters_are_refused(kw):
    with pytest.raises(ValueError):
        make(**kw)
