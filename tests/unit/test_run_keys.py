"""The run's key agreement (sdnloop.wire.run_keys), in memory: the link keys as documented, which
announcements are taken and which refused, the plant's run id, and a restarted peer's new key."""

from __future__ import annotations

import hashlib
import struct
from collections import Counter

import nacl.bindings
import pytest
from helpers import ROLE_KEYS, ROLE_RING, agreed_run

from sdnloop.wire import Identity, RunKeys, links_of
from sdnloop.wire.packets import pack_announcement, unpack_announcement
from sdnloop.wire.run_keys import keys_context

LOOP, T0 = "loop1", 1_700_000_000.5


def identity(role: str, key_of: str | None = None) -> Identity:
    owner = key_of or role
    return Identity(role, list(ROLE_KEYS).index(owner) + 1, ROLE_KEYS[owner])


def run_keys(role: str, names: list[str] | None = None, m: int = 2) -> RunKeys:
    return RunKeys(LOOP, T0, names or [role], m, identity(role), ROLE_RING)


def test_the_links_of_a_loop_are_the_papers_arrows():
    assert links_of(["pathsim-2"], 3) == {"tx/2": ("controller", "pathsim-2"),
                                          "rx/2": ("pathsim-2", "actuator")}
    assert set(links_of(["actuator"], 2)) == {"command", "apply", "rx/1", "rx/2"}
    assert set(links_of(["plant"], 2)) == {"state", "apply"}


def test_each_link_key_is_the_documented_derivation_from_x25519():
    """K = BLAKE2b-256(X25519(sk_a, pk_b) || "sdnloop link" 0 || run_id || loop 0 || f64 t0 || link 0 ||
    pk_producer || pk_receiver), recomputed here with libsodium's scalar multiplication."""
    runs = agreed_run(LOOP, 2, t0=T0)
    plant, controller = runs["plant"], runs["controller"]
    assert controller.run_id == plant.run_id and len(plant.run_id) == 16
    shared = nacl.bindings.crypto_scalarmult(controller._private.encode(), plant.public)
    assert shared == nacl.bindings.crypto_scalarmult(plant._private.encode(), controller.public)
    transcript = (b"sdnloop link\0" + plant.run_id + b"loop1\0" + struct.pack(">d", T0) + b"state\0"
                  + plant.public + controller.public)
    expected = hashlib.blake2b(shared + transcript, digest_size=32).digest()
    assert plant.macs.keys["state"] == controller.macs.keys["state"] == expected


def test_every_run_draws_its_own_id_and_keys():
    one, two = agreed_run(LOOP, 1, t0=T0), agreed_run(LOOP, 1, t0=T0)  # the same identities, loop and t0
    assert one["plant"].run_id != two["plant"].run_id
    assert not set(one["plant"].macs.keys.values()) & set(two["plant"].macs.keys.values())


def test_an_announcement_is_taken_only_from_its_roles_identity_for_this_run():
    plant, controller = run_keys("plant"), run_keys("controller")
    assert controller.needs_plant and controller.on_announcement(plant.announcement("plant")) is None
    assert controller.run_id == plant.run_id
    actuator = run_keys("actuator")
    actuator.on_announcement(plant.announcement("plant"))
    genuine = actuator.announcement("actuator")
    context = keys_context(LOOP, T0)
    refused = [
        ("malformed", b"junk"),
        ("wrong_loop", pack_announcement("loop2", T0, plant.run_id, 1, "actuator", actuator.public,
                                         identity("actuator").signer(keys_context("loop2", T0)))),
        ("wrong_run", pack_announcement(LOOP, T0 + 1, plant.run_id, 1, "actuator", actuator.public,
                                        identity("actuator").signer(keys_context(LOOP, T0 + 1)))),
        ("wrong_run", pack_announcement(LOOP, T0, bytes(16), 1, "actuator", actuator.public,
                                        identity("actuator").signer(context))),  # another run id
        # the pathsim key claiming the actuator's name: a valid key of another role
        ("wrong_role", pack_announcement(LOOP, T0, plant.run_id, 1, "actuator", bytes(32),
                                         identity("pathsim").signer(context))),
        ("bad_signature", genuine[:-1] + bytes([genuine[-1] ^ 1])),
        ("not_a_peer", pack_announcement(LOOP, T0, plant.run_id, 1, "pathsim-9", bytes(32),
                                         identity("pathsim").signer(context))),
        ("unsigned", genuine[:4] + b"\0" + genuine[5:-64]),
    ]
    for reason, payload in refused:
        assert controller.on_announcement(payload) == reason, reason
    assert controller.refused == dict(Counter(reason for reason, _ in refused))
    assert controller.missing() == ["actuator", "pathsim-1", "pathsim-2"]
    assert controller.on_announcement(genuine) is None
    assert "command" not in actuator.macs.keys  # the actuator has not taken the controller's yet
    assert actuator.on_announcement(controller.announcement("controller")) is None
    assert controller.macs.keys["command"] == actuator.macs.keys["command"]
    assert controller.missing() == ["pathsim-1", "pathsim-2"]


def test_announcements_before_the_plants_wait_for_its_run_id():
    plant, controller, actuator = run_keys("plant"), run_keys("controller"), run_keys("actuator")
    for other in (controller, actuator):
        other.on_announcement(plant.announcement("plant"))
    late = run_keys("actuator")  # knows no run id yet
    assert late.on_announcement(controller.announcement("controller")) is None  # held, not taken
    assert "command" not in late.macs.keys
    assert late.on_announcement(plant.announcement("plant")) is None
    assert late.macs.keys["command"]  # taken once the plant's came
    controller.on_announcement(late.announcement("actuator"))
    assert late.macs.keys["command"] == controller.macs.keys["command"]


def test_a_restarted_peer_announcing_again_replaces_the_links_key():
    runs = agreed_run(LOOP, 1, t0=T0)
    controller = runs["controller"]
    old = controller.macs.keys["command"]
    restarted = RunKeys(LOOP, T0, ["actuator"], 1, identity("actuator"), ROLE_RING)
    restarted.on_announcement(runs["plant"].announcement("plant"))
    assert controller.on_announcement(restarted.announcement("actuator")) is None
    restarted.on_announcement(controller.announcement("controller"))
    assert controller.macs.keys["command"] == restarted.macs.keys["command"] != old


def test_an_announcement_older_than_the_one_taken_is_refused_as_replayed():
    """A restarted actuator's new key is taken; its predecessor's announcement, replayed after, does
    not bring the old key back (the link would fail for good); the same one again changes nothing."""
    runs = agreed_run(LOOP, 1, t0=T0)
    controller, first = runs["controller"], runs["actuator"]
    old = first.announcement("actuator")
    restarted = RunKeys(LOOP, T0, ["actuator"], 1, identity("actuator"), ROLE_RING)
    restarted.on_announcement(runs["plant"].announcement("plant"))
    assert restarted.epoch > first.epoch
    assert controller.on_announcement(restarted.announcement("actuator")) is None
    key = controller.macs.keys["command"]
    assert controller.on_announcement(old) == "replayed"
    assert controller.on_announcement(restarted.announcement("actuator")) is None  # again: no news
    assert controller.macs.keys["command"] == key and controller.announced["actuator"] == restarted.public


def test_its_own_announcement_back_from_the_bus_is_ignored():
    plant = run_keys("plant")
    assert plant.on_announcement(plant.announcement("plant")) is None and plant.refused == {}


def test_an_announcement_names_one_of_the_processes_names_and_needs_the_run_id():
    controller = run_keys("controller")
    with pytest.raises(ValueError):
        controller.announcement("controller")  # no run id yet
    ann, sig, _ = unpack_announcement(run_keys("plant").announcement("plant"))
    assert ann.name == "plant" and len(ann.public) == 32 and len(sig) == 64


def test_a_service_learns_t0_from_the_plants_announcement_if_it_may_run_from_it():
    """Without --t0 a service takes t0 and the run id from the plant's signed announcement; one
    replayed from an earlier run (t0 long past) is refused, and so is one the plant's key did not
    sign."""
    now = 1_800_000_000.0
    old = RunKeys(LOOP, now - 600, ["plant"], 2, identity("plant"), ROLE_RING)
    plant = RunKeys(LOOP, now + 1, ["plant"], 2, identity("plant"), ROLE_RING)
    learner = RunKeys(LOOP, None, ["actuator"], 2, identity("actuator"), ROLE_RING,
                      accept_t0=lambda t0: t0 > now)
    context = keys_context(LOOP, now + 1)
    impostor = pack_announcement(LOOP, now + 1, bytes(16), 1, "plant", bytes(32),
                                 identity("plant", key_of="pathsim").signer(context))
    early = RunKeys(LOOP, now + 1, ["controller"], 2, identity("controller"), ROLE_RING)  # a peer's: held
    early.on_announcement(plant.announcement("plant"))
    assert learner.on_announcement(early.announcement("controller")) is None and learner.t0 is None
    assert learner.on_announcement(old.announcement("plant")) == "stale_t0"
    assert learner.on_announcement(impostor) == "wrong_role"
    assert learner.t0 is None and learner.needs_plant
    assert learner.on_announcement(plant.announcement("plant")) is None
    assert learner.t0 == now + 1 and learner.run_id == plant.run_id
    with pytest.raises(ValueError):
        RunKeys(LOOP, None, ["plant"], 2, identity("plant"), ROLE_RING)  # the plant fixes t0
