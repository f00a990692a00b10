"""``sdnloop check --keyring`` on a real demo log signed with real keys (``sdnloop keys new``): the
log verifies offline; an edited value, and a cut end, are caught and named."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from helpers import demo, log_messages, rewrite_log, sdnloop

from sdnloop.log.records_cdr import decode_record, encode_fields

pytestmark = pytest.mark.slow


def authorship(keys: Path, log: Path, *flags: str) -> dict:
    r = sdnloop("check", "--json", "--keyring", str(keys), *flags, str(log))
    assert r.returncode in (0, 1), r.stderr
    first = json.loads(r.stdout)["checks"][0]
    assert first["name"] == "authorship"
    return first


def test_a_signed_demo_log_verifies_offline_and_a_tampered_copy_does_not(tmp_path):
    keys = tmp_path / "keys"
    assert sdnloop("keys", "new", str(keys)).returncode == 0
    log = tmp_path / "run.mcap"
    r = demo("--keys", str(keys), "--steps", "120", "--time-scale", "0.01", "--out", str(log), "--no-plot")
    assert r.returncode == 0, r.stderr.decode()[-2000:]
    good = authorship(keys, log)
    assert good["ok"], good
    assert good["sources"] == ["actuator", "controller", "pathsim", "plant"] and good["batches"] >= 4
    # the same log against another run's keys: nothing verifies
    other = tmp_path / "other-keys"
    assert sdnloop("keys", "new", str(other)).returncode == 0
    assert not authorship(other, log)["ok"]
    # one flipped value in a sample: the plant's batch that holds it is named
    msgs = log_messages(log)
    state = next(m for m in msgs if m.topic == "/plant/state" and decode_record(m.topic, m.data).k == 50)
    record = decode_record(state.topic, state.data)
    state.data = encode_fields(state.topic, {**record.__dict__, "x": [record.x[0] + 1.0]})
    edited = authorship(keys, rewrite_log(log, msgs))
    assert not edited["ok"]
    assert any(f["why"].startswith("plant batch ") and "signature fails (bad_signature)" in f["why"]
               for f in edited["records"]), edited
    # the end cut off (every message logged after the run's middle dropped): each stream's end is named
    msgs = log_messages(log)
    middle = sorted(m.log_time for m in msgs)[len(msgs) // 2]
    ended = authorship(keys, rewrite_log(log, [m for m in msgs if m.log_time <= middle]))
    assert not ended["ok"]
    assert {f["why"].split(":")[0] for f in ended["records"] if f["why"].endswith("(cut)")} == {
        "actuator", "controller", "pathsim", "plant"}, ended
