"""Signatures, identities and tags: every signed packet kind signed by its role under the run's
context, every way a check fails (unsigned, unknown key, another role's key, tampering, another run
or loop), which link keys each role holds, a tagged copy's tags, the key
directory (new, rotate, retire, permissions, one-line errors) and the ``sdnloop keys`` command."""

from __future__ import annotations

import json
import os
import shutil
import struct

import nacl.signing
import pytest
from helpers import PAPER_TOML, agreed_macs, sdnloop

from sdnloop.errors import InputError
from sdnloop.wire import (
    SIGNING_ROLES,
    load_keys,
    log_context,
    new_keys,
    pack_command,
    pack_log,
    retire_key,
    rotate_key,
    run_context,
    signature_failure,
    unpack_command,
    unpack_log,
)
from sdnloop.wire.packets import pack_announcement, unpack_announcement
from sdnloop.wire.run_keys import keys_context

T0 = 1_700_000_000.25


@pytest.fixture(scope="module")
def keydir(tmp_path_factory):
    d = tmp_path_factory.mktemp("keys")
    new_keys(d)
    return d


def _packets(keydir):
    """(role that must sign it, bytes signed by that role, unpack, context) for each signed kind."""
    log = load_keys(keydir, "plant").identity.signer(log_context("loop1", T0, "plant"))
    controller = load_keys(keydir, "controller").identity.signer(keys_context("loop1", T0))
    return [
        ("plant", pack_log("loop1", 0, [("/run/event", 1, b"{}")], log), unpack_log,
         log_context("loop1", T0, "plant")),
        ("controller", pack_announcement("loop1", T0, bytes(16), 1, "controller", bytes(range(32)),
                                         controller), unpack_announcement, keys_context("loop1", T0)),
    ]


def test_each_signed_packet_carries_its_roles_ed25519_signature_of_context_and_bytes(keydir):
    ring = json.loads((keydir / "keyring.json").read_text())["keys"]
    public = {e["id"]: (e["role"], bytes.fromhex(e["public"])) for e in ring}
    documented = {unpack_log: b"sdnloop run\0loop1\0" + struct.pack(">d", T0) + b"log\0plant",
                  unpack_announcement: b"sdnloop run\0loop1\0" + struct.pack(">d", T0) + b"keys\0"}
    for role, raw, unpack, _ in _packets(keydir):
        *_, sig, signed = unpack(raw)
        assert len(sig) == 64 and sig == raw[-64:] and signed == raw[:-64]
        key_role, pk = public[raw[4]]  # the key id is the header's fifth byte
        assert key_role == role
        # checked independently of the project's verifier: libsodium's own, over the documented message
        nacl.signing.VerifyKey(pk).verify(documented[unpack] + signed, sig)


def test_the_right_role_passes_and_every_other_role_is_refused(keydir):
    ring = load_keys(keydir, None).keyring
    for role, raw, unpack, context in _packets(keydir):
        *_, sig, signed = unpack(raw)
        for expected in SIGNING_ROLES:
            got = signature_failure(signed, sig, ring.verifier(expected, context))
            assert got == (None if expected == role else "wrong_role"), (role, expected)


def test_another_run_another_loop_unsigned_unknown_key_and_tampering_fail(keydir):
    ring = load_keys(keydir, None).keyring
    signer = load_keys(keydir, "controller").identity.signer(keys_context("loop1", T0))
    raw = pack_announcement("loop1", T0, bytes(16), 1, "controller", bytes(range(32)), signer)
    *_, sig, signed = unpack_announcement(raw)
    check = ring.verifier("controller", keys_context("loop1", T0))
    assert signature_failure(signed, sig, check) is None
    for other in (keys_context("loop1", T0 + 1e-6), keys_context("loop2", T0), run_context("loop1", T0)):
        assert signature_failure(signed, sig, ring.verifier("controller", other)) == "bad_signature"
    assert signature_failure(signed, None, check) == "unsigned"
    assert signature_failure(signed, None, None) is None  # authentication off: anything passes
    stranger = nacl.signing.SigningKey.generate()  # a key id the ring does not hold
    forged = bytearray(signed)
    forged[4] = 200
    fsig = stranger.sign(keys_context("loop1", T0) + bytes(forged)).signature
    assert signature_failure(bytes(forged), fsig, check) == "unknown_key"
    for i in range(len(raw)):  # a flipped bit anywhere: refused, or no longer a packet at all
        b = bytearray(raw)
        b[i] ^= 0x10
        try:
            *_, s2, signed2 = unpack_announcement(bytes(b))
        except ValueError:
            continue
        assert signature_failure(signed2, s2, check) is not None, i


def test_a_tagged_copy_fails_its_tags_wherever_a_bit_flips():
    macs = agreed_macs("loop1", 2)
    raw = pack_command("loop1", 3, 2, 7, 3.001, [-0.5], macs["controller"])
    pathsim, actuator = macs["pathsim"], macs["actuator"]
    for i in range(len(raw)):
        b = bytearray(raw)
        b[i] ^= 0x10
        try:
            copy, tags, body = unpack_command(bytes(b))
        except ValueError:
            continue
        assert tags is not None
        bad_end = actuator.failure("command", body, tags[:16]) is not None
        bad_hop = pathsim.failure(f"tx/{copy.flow}", body + tags[:16], tags[16:]) is not None
        assert bad_hop and (bad_end or i >= len(raw) - 16), i  # the hop tag's bits: only the shaper sees


def test_holding_the_actuators_keys_tags_applies_only():
    """The property a shared key lacks: the actuator's link keys forge no sample, and no command
    to the shaper; the shaper's forge no command to the actuator."""
    macs = agreed_macs("loop1", 2)
    actuator, pathsim = macs["actuator"], macs["pathsim"]
    assert set(actuator.keys) == {"command", "apply", "rx/1", "rx/2"}  # no state, no tx key
    assert set(pathsim.keys) == {"tx/1", "tx/2", "rx/1", "rx/2"}  # no command key
    assert set(macs["plant"].keys) == {"state", "apply"}
    assert set(macs["controller"].keys) == {"state", "command", "tx/1", "tx/2"}
    for link in ("state", "command", "apply", "tx/1", "rx/1"):  # both ends hold the same key
        holders = {role for role, m in macs.items() if link in m.keys}
        assert len(holders) == 2 and len({macs[r].keys[link] for r in holders}) == 1, link
    keys = [k for m in macs.values() for k in m.keys.values()]
    assert len(set(keys)) == 7  # one key per link: 3 + 2 flows x (tx, rx)


def test_key_files_are_private_and_the_keyring_holds_no_secret(keydir):
    for role in SIGNING_ROLES:
        assert (keydir / f"{role}.key").stat().st_mode & 0o777 == 0o600
    ring_text = (keydir / "keyring.json").read_text()
    for role in SIGNING_ROLES:
        seed = json.loads((keydir / f"{role}.key").read_text())["seed"]
        assert seed not in ring_text
    ids = [e["id"] for e in json.loads(ring_text)["keys"]]
    assert len(set(ids)) == len(SIGNING_ROLES)


def test_a_host_with_only_its_own_key_file_runs_that_role_only(keydir, tmp_path):
    host = tmp_path / "actuator-host"
    host.mkdir()
    for name in ("keyring.json", "actuator.key"):
        shutil.copy(keydir / name, host / name)  # with its mode: a key file must stay 0600
    assert load_keys(host, "actuator").identity.role == "actuator"
    assert load_keys(host, None).identity is None  # the recorder needs only the ring
    with pytest.raises(InputError, match="no controller key file"):
        load_keys(host, "controller")


def test_rotation_keeps_the_old_key_accepted_until_it_is_retired(tmp_path):
    new_keys(tmp_path)
    context = keys_context("loop1", T0)
    old = load_keys(tmp_path, "controller").identity
    old_raw = pack_announcement("loop1", T0, bytes(16), 1, "controller", bytes(32), old.signer(context))
    new_id = rotate_key(tmp_path, "controller")
    new = load_keys(tmp_path, "controller").identity
    assert new.key_id == new_id != old.key_id
    ring = load_keys(tmp_path, None).keyring
    check = ring.verifier("controller", context)
    new_raw = pack_announcement("loop1", T0, bytes(16), 1, "controller", bytes(32), new.signer(context))
    for raw in (old_raw, new_raw):
        *_, sig, signed = unpack_announcement(raw)
        assert signature_failure(signed, sig, check) is None
    with pytest.raises(InputError, match="current key"):
        retire_key(tmp_path, new_id)
    assert retire_key(tmp_path, old.key_id) == "controller"
    check = load_keys(tmp_path, None).keyring.verifier("controller", context)
    *_, sig, signed = unpack_announcement(old_raw)
    assert signature_failure(signed, sig, check) == "unknown_key"
    with pytest.raises(InputError, match="exists"):
        new_keys(tmp_path)  # never overwritten by accident


def test_key_writes_never_follow_a_symlink(tmp_path):
    """Symlinks planted where the key directory's writes go (the fixed temporary names a writer could
    use, and the key file and keyring themselves) are never written through: the files they point
    at keep their bytes, and the key directory ends with regular files of the right modes."""
    d = tmp_path / "keys"
    new_keys(d)
    victims = {name: tmp_path / f"victim-{name}" for name in ("keyring.json", "pathsim.key", "tmp")}
    for name, victim in victims.items():
        shutil.copy(d / name if name != "tmp" else d / "keyring.json", victim)
    before = {name: victim.read_bytes() for name, victim in victims.items()}
    planted = [d / "keyring.json.tmp", *(d / f"{role}.tmp" for role in SIGNING_ROLES)]
    for link in planted:
        link.symlink_to(victims["tmp"])
    for name in ("keyring.json", "pathsim.key"):
        (d / name).unlink()
        (d / name).symlink_to(victims[name])
    new_id = rotate_key(d, "pathsim")  # writes pathsim.key and keyring.json
    assert {name: victim.read_bytes() for name, victim in victims.items()} == before
    for name, mode in (("keyring.json", 0o644), ("pathsim.key", 0o600)):
        assert not (d / name).is_symlink() and (d / name).stat().st_mode & 0o777 == mode, name
    assert load_keys(d, "pathsim").identity.key_id == new_id
    new_keys(d, force=True)
    assert {name: victim.read_bytes() for name, victim in victims.items()} == before
    left = {p.name for p in d.iterdir()} - {link.name for link in planted}
    assert left == {"keyring.json", *(f"{role}.key" for role in SIGNING_ROLES)}  # no temporary left


def _refused(keydir, role: str) -> str:
    """The one-line error loading ``role``'s key gives (the test fails if it loads)."""
    with pytest.raises(InputError) as info:
        load_keys(keydir, role)
    message = str(info.value)
    assert message.startswith("keys: ") and "\n" not in message, message
    return message


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o620])
def test_a_key_file_open_to_group_or_others_is_refused_with_the_chmod_that_fixes_it(tmp_path, mode):
    new_keys(tmp_path)
    key = tmp_path / "plant.key"
    key.chmod(mode)
    message = _refused(tmp_path, "plant")
    assert f"mode {mode:04o}" in message and message.endswith(f"chmod 600 {key}"), message
    key.chmod(0o600)
    assert load_keys(tmp_path, "plant").identity.role == "plant"
    assert load_keys(tmp_path, None).identity is None  # the public keyring is no secret: no check


@pytest.mark.skipif(os.geteuid() != 0, reason="chown to another user needs root")
def test_a_key_file_owned_by_another_user_is_refused_with_the_chown_that_fixes_it(tmp_path):
    new_keys(tmp_path)
    key = tmp_path / "actuator.key"
    other = 65534  # nobody
    os.chown(key, other, -1)
    message = _refused(tmp_path, "actuator")
    assert f"owned by uid {other}" in message and f"chown {os.geteuid()} {key}" in message, message
    os.chown(key, os.geteuid(), -1)
    assert load_keys(tmp_path, "actuator").identity.role == "actuator"


@pytest.mark.slow  # a child process
def test_a_service_given_an_open_key_file_exits_2_with_one_line_saying_how_to_fix_it(tmp_path):
    new_keys(tmp_path)
    (tmp_path / "plant.key").chmod(0o644)
    r = sdnloop("plant", "--scenario", str(PAPER_TOML), "--keys", str(tmp_path), "--wait-ready", "0",
                timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert f"chmod 600 {tmp_path / 'plant.key'}" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("case", ["no_dir", "bad_json", "bad_format", "bad_public", "mismatch", "dup_id"])
def test_bad_key_files_are_one_line_input_errors(tmp_path, case):
    new_keys(tmp_path)
    ring_path = tmp_path / "keyring.json"
    ring = json.loads(ring_path.read_text())
    if case == "bad_json":
        ring_path.write_text("{not json")
    elif case == "bad_format":
        ring_path.write_text(json.dumps({"format": "x", "keys": []}))
    elif case == "bad_public":
        ring["keys"][0]["public"] = "zz"
        ring_path.write_text(json.dumps(ring))
    elif case == "mismatch":  # the plant's key file no longer matches the ring's plant entry
        ring["keys"][0]["public"] = bytes(nacl.signing.SigningKey.generate().verify_key).hex()
        ring_path.write_text(json.dumps(ring))
    elif case == "dup_id":
        ring["keys"][1]["id"] = ring["keys"][0]["id"]
        ring_path.write_text(json.dumps(ring))
    where = tmp_path / "nowhere" if case == "no_dir" else tmp_path
    with pytest.raises(InputError) as info:
        load_keys(where, "plant")
    assert str(info.value).startswith("keys: ") and "\n" not in str(info.value)


@pytest.mark.slow  # the CLI as child processes (most of this file's time)
def test_the_keys_command(tmp_path):
    def cli(*args):
        return sdnloop("keys", *args, timeout=60)

    d = str(tmp_path / "k")
    made = cli("new", d, "--json")
    assert made.returncode == 0, made.stderr
    assert set(json.loads(made.stdout)["keys"]) == set(SIGNING_ROLES)
    again = cli("new", d)
    assert again.returncode == 2 and again.stderr.count("\n") == 1 and "exists" in again.stderr
    rotated = cli("rotate", d, "actuator", "--json")
    assert rotated.returncode == 0 and json.loads(rotated.stdout)["id"] == len(SIGNING_ROLES) + 1
    for args, names in ((("rotate", d, "recorder"), "ROLE"), (("retire", d, "x"), "ID"),
                        (("retire", d, "77"), "no key id 77")):
        bad = cli(*args)
        assert bad.returncode == 2 and names in bad.stderr and "Traceback" not in bad.stderr, args
