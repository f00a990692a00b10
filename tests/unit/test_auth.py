"""Signatures and identities: every packet kind signed by its role under the run's context, every
way a check fails (unsigned, unknown key, another role's key, tampering, another run or loop, an old
start answer), the key directory (new, rotate, retire, permissions, one-line errors) and the
``sdnloop keys`` command."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import struct

import nacl.signing
import pytest
from helpers import PAPER_TOML, sdnloop

from sdnloop.errors import InputError
from sdnloop.wire import (
    SIGNING_ROLES,
    WireError,
    decode_command,
    load_keys,
    new_keys,
    pack_apply,
    pack_command,
    pack_log,
    pack_start,
    pack_state,
    retire_key,
    rotate_key,
    run_context,
    signature_failure,
    start_context,
    unpack_apply,
    unpack_command,
    unpack_log,
    unpack_start,
    unpack_state,
)

T0 = 1_700_000_000.25


@pytest.fixture(scope="module")
def keydir(tmp_path_factory):
    d = tmp_path_factory.mktemp("keys")
    new_keys(d)
    return d


def _run(keydir, role):
    keys = load_keys(keydir, role)
    return keys, keys.identity.signer(run_context("loop1", T0))


def _packets(keydir):
    """(role that must sign it, bytes signed by that role, unpack) for each run-bound packet kind."""
    _, plant = _run(keydir, "plant")
    _, controller = _run(keydir, "controller")
    _, actuator = _run(keydir, "actuator")
    return [
        ("plant", pack_state("loop1", 3, 3, 3.0, [1.5, -2.0], plant), unpack_state),
        ("controller", pack_command("loop1", 3, 2, 7, 3.001, [-0.5], controller), unpack_command),
        ("actuator", pack_apply("loop1", 3, 3, 5.0, 5.0001, True, 2, [-0.5], actuator), unpack_apply),
        ("plant", pack_log("loop1", 0, [("/run/event", 1, b"{}")], plant), unpack_log),
    ]


def test_each_packet_carries_its_roles_ed25519_signature_of_context_and_bytes(keydir):
    ring = json.loads((keydir / "keyring.json").read_text())["keys"]
    public = {e["id"]: (e["role"], bytes.fromhex(e["public"])) for e in ring}
    for role, raw, unpack in _packets(keydir):
        *_, sig, signed = unpack(raw)
        expected = bytearray(raw[:-64])
        if unpack is unpack_command:  # a command's copies share one signature: flow and nonce zeroed
            expected[6 + 5 + 8:6 + 5 + 10] = b"\0\0"
            expected[-16:] = bytes(16)
        assert len(sig) == 64 and sig == raw[-64:] and signed == bytes(expected)
        key_role, pk = public[raw[4]]  # the key id is the header's fifth byte
        assert key_role == role
        # checked independently of the project's verifier: libsodium's own, over the documented message
        nacl.signing.VerifyKey(pk).verify(b"sdnloop run\0loop1\0" + struct.pack(">d", T0) + signed, sig)


def test_the_right_role_passes_and_every_other_role_is_refused(keydir):
    ring = load_keys(keydir, None).keyring
    for role, raw, unpack in _packets(keydir):
        *_, sig, signed = unpack(raw)
        for expected in SIGNING_ROLES:
            got = signature_failure(signed, sig, ring.verifier(expected, run_context("loop1", T0)))
            assert got == (None if expected == role else "wrong_role"), (role, expected)


def test_another_run_another_loop_unsigned_unknown_key_and_tampering_fail(keydir):
    ring = load_keys(keydir, None).keyring
    _, controller = _run(keydir, "controller")
    raw = pack_command("loop1", 3, 2, 7, 3.001, [-0.5], controller)
    *_, sig, signed = unpack_command(raw)
    check = ring.verifier("controller", run_context("loop1", T0))
    assert signature_failure(signed, sig, check) is None
    for other in (run_context("loop1", T0 + 1e-6), run_context("loop2", T0)):
        assert signature_failure(signed, sig, ring.verifier("controller", other)) == "bad_signature"
    *_, none, plain = unpack_command(pack_command("loop1", 3, 2, 7, 3.001, [-0.5]))
    assert signature_failure(plain, none, check) == "unsigned"
    assert signature_failure(plain, none, None) is None  # authentication off: anything passes
    stranger = nacl.signing.SigningKey.generate()  # a key id the ring does not hold
    forged = bytearray(signed)
    forged[4] = 200
    fsig = stranger.sign(run_context("loop1", T0) + bytes(forged)).signature
    assert signature_failure(bytes(forged), fsig, check) == "unknown_key"
    flow_field = range(6 + 5 + 8, 6 + 5 + 10)  # not signed: the copies share one signature
    for i in range(len(raw)):  # a flipped bit anywhere else: refused, or no longer a packet at all
        b = bytearray(raw)
        b[i] ^= 0x10
        try:
            *_, s2, signed2 = unpack_command(bytes(b))
        except ValueError:
            continue
        assert (signature_failure(signed2, s2, check) is None) == (i in flow_field), i


def test_a_verified_signature_is_not_verified_again_but_a_changed_byte_is(keydir, monkeypatch):
    ring = load_keys(keydir, None).keyring
    _, controller = _run(keydir, "controller")
    check = ring.verifier("controller", run_context("loop1", T0))
    raw = pack_command("loop1", 3, 1, 7, 3.0, [0.5], controller)
    *_, sig, signed = unpack_command(raw)
    assert signature_failure(signed, sig, check) is None
    calls = []
    key = ring.keys[raw[4]][1]
    monkeypatch.setattr(type(key), "verify", lambda self, *a: calls.append(a))  # count, accept
    assert signature_failure(signed, sig, check) is None and calls == []  # the second copy: a hit
    other = bytearray(signed)
    other[-1] ^= 1
    signature_failure(bytes(other), sig, check)
    assert len(calls) == 1  # same signature, other bytes: verified in full


def test_holding_the_actuators_key_signs_applies_only(keydir):
    """The property a shared HMAC key lacks: the actuator's key forges no sample or command."""
    ring = load_keys(keydir, None).keyring
    _, actuator = _run(keydir, "actuator")
    for role, raw, unpack in ((  # the actuator's key signing a sample and a command
            "plant", pack_state("loop1", 3, 3, 3.0, [1.5], actuator), unpack_state),
            ("controller", pack_command("loop1", 3, 1, 0, 3.0, [9.0], actuator), unpack_command)):
        *_, sig, signed = unpack(raw)
        assert signature_failure(signed, sig, ring.verifier(role, run_context("loop1", T0))) == "wrong_role"
    assert len(decode_command(pack_command("loop1", 3, 1, 0, 3.0, [9.0], actuator)).u) == 1


def test_a_start_answer_verifies_only_for_the_query_it_answers(keydir):
    ring = load_keys(keydir, None).keyring
    plant = load_keys(keydir, "plant").identity
    nonce, other = os.urandom(16), os.urandom(16)
    (_, t0), sig, signed = unpack_start(pack_start("loop1", T0, plant.signer(start_context("loop1", nonce))))
    assert t0 == T0
    assert signature_failure(signed, sig, ring.verifier("plant", start_context("loop1", nonce))) is None
    assert signature_failure(signed, sig, ring.verifier("plant", start_context("loop1", other))) == \
        "bad_signature"  # a recorded answer replayed to a new query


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
    old = load_keys(tmp_path, "controller").identity
    old_raw = pack_command("loop1", 1, 1, 0, 1.0, [0.1], old.signer(run_context("loop1", T0)))
    new_id = rotate_key(tmp_path, "controller")
    new = load_keys(tmp_path, "controller").identity
    assert new.key_id == new_id != old.key_id
    ring = load_keys(tmp_path, None).keyring
    check = ring.verifier("controller", run_context("loop1", T0))
    new_raw = pack_command("loop1", 1, 1, 0, 1.0, [0.1], new.signer(run_context("loop1", T0)))
    for raw in (old_raw, new_raw):
        *_, sig, signed = unpack_command(raw)
        assert signature_failure(signed, sig, check) is None
    with pytest.raises(InputError, match="current key"):
        retire_key(tmp_path, new_id)
    assert retire_key(tmp_path, old.key_id) == "controller"
    check = load_keys(tmp_path, None).keyring.verifier("controller", run_context("loop1", T0))
    *_, sig, signed = unpack_command(old_raw)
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


def test_a_commands_copies_share_a_signature_and_each_is_bound_to_its_flow(keydir):
    """Per the documented layout, read by hand: after ``u`` a signed copy carries the flow table
    ``u16 m | m x (u16 flow | BLAKE2b-128 commitment)`` and its own 16-byte nonce, which opens its
    flow's commitment (hashlib's BLAKE2b, independently of the codec). A copy whose flow field is
    moved to another flow, or that carries another copy's nonce, is refused as ``bad_flow``."""
    from sdnloop.wire.packets import pack_copies

    _, controller = _run(keydir, "controller")
    copies = pack_copies("loop1", 3, [1, 2, 3], 7, 3.001, [-0.5], controller)
    assert len({c[-64:] for c in copies}) == 1  # one signing for the m copies
    table_at = 6 + 5 + 28 + 8  # header, loop id, k flow seq t_send q, one double
    for flow, raw in zip([1, 2, 3], copies, strict=True):
        (m,) = struct.unpack_from(">H", raw, table_at)
        table = dict(struct.unpack_from(">H16s", raw, table_at + 2 + 18 * j) for j in range(m))
        nonce = raw[-64 - 16:-64]
        assert m == 3 and sorted(table) == [1, 2, 3]
        assert hashlib.blake2b(nonce, digest_size=16, person=b"sdnloop flow").digest() == table[flow]
        assert len(raw) == table_at + 2 + 18 * 3 + 16 + 64
    moved = bytearray(copies[0])
    moved[6 + 5 + 8:6 + 5 + 10] = struct.pack(">H", 2)  # copy of flow 1 presented as flow 2's
    swapped = copies[0][:-80] + copies[1][-80:-64] + copies[0][-64:]  # flow 1 with flow 2's nonce
    for bad in (bytes(moved), swapped):
        with pytest.raises(WireError) as info:
            unpack_command(bad)
        assert info.value.reason == "bad_flow"
    ring = load_keys(keydir, None).keyring
    check = ring.verifier("controller", run_context("loop1", T0))
    for raw in copies:
        *_, sig, signed = unpack_command(raw)
        assert signature_failure(signed, sig, check) is None
