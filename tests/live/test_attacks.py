"""An attack on a hand-started loop from outside, proved harmless from the MCAP log alone.

The five services run as processes, each with only its own key file and the public keyring (as on
separate hosts). An attacker process, importing none of sdnloop (its payloads are built with
``struct`` and PyNaCl from the documented layout, docs/log-format.md), connects to one service and,
for most of the run, puts on every key of the loop: untagged packets, packets tagged under keys of
its own, log batches and key announcements signed by a stranger under the right key id and with
pathsim's real key (a compromised shaper host: another role's key) claiming other roles' names,
replays and mutations of genuine packets it captured, genuine copies moved to another flow or
copied past the shaper, packets of another loop, junk, oversized payloads, forged log batches (with
forged ``stopped`` events) and forged start answers: thousands of attempts.

Then the log is read with the ``mcap`` library and ``json`` alone, and must prove:
- every applied input equals the controller's command for its ``k``;
- every plant step follows the logged applies (``x_{j+1} = A_h x_j + B_h v_j``);
- every command follows the plant's own sample (``u_k = K xhat``, ``xhat`` from ``x_k`` and the
  commands in flight: Lemma 1, eq. (8));
- the log holds exactly what each service says it recorded (its ``stopped`` event's counts), from
  the four services and the recorder only, with no gap and no early end;
- and ``sdnloop check --keyring`` verifies it offline: every record in its role's signed chain.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from helpers import PAPER_TOML, ROOT, free_port, sdnloop, spawn
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from sdnloop.wire import new_keys

TIME_SCALE = 0.01
STEPS = 700
LOOP = "attacked"
SCENARIO = PAPER_TOML  # the paper's example, run longer below
RUN = ["--scenario", str(SCENARIO), "--steps", str(STEPS), "--time-scale", repr(TIME_SCALE), "--seed", "5",
       "--loop", LOOP]

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

ATTACKER = ROOT / "bench" / "outside_attacker.py"  # imports none of sdnloop


def _read_log(path: Path) -> tuple[dict, dict[tuple[str, str], list[dict]]]:
    """(meta, (topic, source) -> records in log order), with the mcap library, its independent ROS 2
    decoder (the CDR records, by the ros2msg schemas the file holds) and json only."""
    streams: dict[tuple[str, str], list[dict]] = defaultdict(list)
    meta = None
    numbers = []
    cdr = DecoderFactory()
    with open(path, "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages(log_time_order=True):
            if channel.message_encoding == "cdr":
                decoded = cdr.decoder_for("cdr", schema)(message.data)
                body = {name: getattr(decoded, name) for name in decoded.__slots__}
            else:
                body = json.loads(message.data)
            numbers.append(message.sequence)  # each message's number in the file
            if channel.topic == "/run/meta":
                meta = body
            streams[(channel.topic, channel.metadata["source"])].append(body)
    assert sorted(numbers) == list(range(len(numbers)))
    return meta, streams


def test_an_outside_attacker_changes_nothing_the_log_can_see(tmp_path, watch):
    keys = tmp_path / "keys"
    new_keys(keys)
    hosts = {}
    for role in ("plant", "controller", "pathsim", "actuator", "record"):  # each host: its key only
        host = tmp_path / f"host-{role}"
        host.mkdir()
        shutil.copy(keys / "keyring.json", host)
        if role != "record":
            shutil.copy(keys / f"{role}.key", host)
        hosts[role] = host
    out = tmp_path / "attacked.mcap"
    env = {**os.environ, "RUST_LOG": "error"}
    procs: dict[str, subprocess.Popen] = {}
    ports: dict[str, int] = {}
    attacker = None
    try:
        for name in ("record", "controller", "pathsim", "actuator", "plant"):
            port = free_port()
            cmd = [name, "--json", *RUN,
                   "--keys", str(hosts[name]), "--listen", f"tcp/127.0.0.1:{port}", *watch.args]
            for p in ports.values():
                cmd += ["--connect", f"tcp/127.0.0.1:{p}"]
            if name == "record":
                cmd += ["--out", str(out), "--sources", "plant,controller,pathsim,actuator"]
            if name == "plant":
                cmd += ["--start-delay", "3"]  # t0 3 s after the handshake: time for the attacker to start
            procs[name] = spawn(*cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
                                cwd=ROOT)
            ports[name] = port
            watch.wait(procs[name], LOOP, name)
        # the attacker reaches every service's endpoint (it is on the bus); it learns t0 from the plant
        duration = STEPS * TIME_SCALE * 0.7
        endpoints = ",".join(f"tcp/127.0.0.1:{p}" for p in ports.values())
        attacker = subprocess.Popen(
            [sys.executable, str(ATTACKER), endpoints, LOOP, repr(TIME_SCALE), repr(duration),
             str(keys / "pathsim.key"), str(keys / "keyring.json")],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=tmp_path)
        summaries = {}
        for name in ("plant", "controller", "pathsim", "actuator", "record"):
            o, e = procs[name].communicate(timeout=120)
            assert procs[name].returncode == 0, (name, e.decode()[-1000:])
            summaries[name] = json.loads(o.decode().strip().splitlines()[-1])
        o, e = attacker.communicate(timeout=60)
        assert attacker.returncode == 0, e.decode()[-1000:]
        sent = json.loads(o.decode().strip().splitlines()[-1])
    finally:
        for proc in [*procs.values(), *([attacker] if attacker else [])]:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    # thousands of attempts on a quiet machine (3705 at a load average of 10): how many the attacker
    # gets in during the run is the machine's pace, not the loop's; each kind must have been tried
    assert sum(sent.values()) >= 1000, sent
    assert sent["replay"] >= 20 and sent["mutated"] >= 20 and sent["moved"] >= 20, sent

    meta, streams = _read_log(out)
    sources = {src for (_topic, src) in streams}
    assert sources == {"recorder", "plant", "controller", "pathsim", "actuator"}, sources
    sc = meta["scenario"]
    a, b, h, d = sc["A"][0][0], sc["B"][0][0], sc["h"], sc["d"]
    a_h = math.exp(a * h)
    b_h = (a_h - 1.0) / a * b  # int_0^h e^{a s} ds b, scalar plant
    states = {r["k"]: r["x"][0] for r in streams[("/plant/state", "plant")]}
    commands = {r["k"]: r for r in streams[("/controller/command", "controller")]}
    applies = {r["k"]: r for r in streams[("/actuator/apply", "actuator")]}
    events = defaultdict(list)
    for (topic, src), recs in streams.items():
        if topic == "/run/event":
            events[src] = recs
    started = {src: json.loads(e["detail"].split(": ", 1)[1]) for src, recs in events.items()
               for e in recs if e["kind"] == "started"}
    K, p_model = started["controller"]["K"][0][0], started["controller"]["p_model"]
    assert sorted(states) == list(range(STEPS + d + 1)) and sorted(applies) == list(range(STEPS))

    # 1. every applied input is the controller's command for its k; a dropout applies zero
    for k, ap in applies.items():
        assert ap["u"] == (commands[k]["u"] if ap["applied"] else [0.0]), (k, ap)
    # 2. every plant step follows the logged applies (no actuator input beyond them reached it)
    missing = {json.loads(e["detail"].split(": ", 1)[1])["k"] for e in events["plant"]
               if e["kind"] == "apply_missing"}
    for j in range(STEPS + d):
        ap = applies.get(j - d)
        v = ap["u"][0] if ap is not None and (j - d) not in missing else 0.0
        assert states[j + 1] == pytest.approx(a_h * states[j] + b_h * v, rel=1e-9, abs=1e-12), j
    # 3. every command follows the plant's own sample: u_k = K xhat, xhat from x_k and u_{k-1..k-d}
    for k, c in commands.items():
        xhat = a_h**d * states[k] + (1 - p_model) * sum(
            a_h**i * b_h * (commands[k - i - 1]["u"][0] if k - i - 1 >= 0 else 0.0) for i in range(d))
        assert c["x_hat"][0] == pytest.approx(xhat, rel=1e-9, abs=1e-12), k
        assert c["u"][0] == pytest.approx(K * xhat, rel=1e-9, abs=1e-12), k
    # 4. the log holds exactly what each service recorded, numbered without a gap, ended once
    for src in ("plant", "controller", "pathsim", "actuator"):
        stops = [e for e in events[src] if e["kind"] == "stopped"]
        assert len(stops) == 1 and events[src][-1] is stops[0], src  # no forged stop, no early end
        told = json.loads(stops[0]["detail"].split(": ", 1)[1])["records"]
        for topic, count in told.items():
            got = len(streams.get((topic, src), []))
            # the stopped event counts itself only once it is sent: one fewer event was counted
            assert got == count + (1 if topic == "/run/event" else 0), (src, topic, got, count)
    for (topic, src), recs in streams.items():
        seqs = [r["seq"] for r in recs]
        assert sorted(seqs) == list(range(len(seqs))), (topic, src)
    assert not any(r["u"] == [99.0] for r in applies.values())
    # every forged log batch was refused, and recorded as refused
    rejected = streams[("/recorder/reject", "recorder")]
    assert sum(r.get("count", 1) for r in rejected) >= sent["log"] and summaries["record"]["rejected_batches"]
    # the services counted what they refused: nothing forged got past a consumer
    counts = summaries["actuator"]["counts"]
    assert counts["first"] + counts["later"] + counts["late"] <= 2 * STEPS  # only genuine copies
    # each forged copy is refused by its place (duplicate, decided, future) or by its tags
    refused = ("unsigned", "bad_mac", "not_released", "wrong_loop", "duplicate", "decided", "future")
    assert sum(counts[r] for r in refused) >= sent["command_rx"]
    # a genuine copy moved to another flow fails its tags; one copied past the shaper, the shaper's
    assert counts["bad_mac"] >= sent["moved"] // 2
    # (a copy past the shaper is refused as not_released when it beats its genuine twin to the
    # actuator, else as a duplicate: which one, the host's timing decides; none was applied, above)
    assert sent["past_shaper"] >= 1
    # the shaper carries genuine copies only
    assert summaries["pathsim"]["refused"] >= sent["command_tx"] + sent["moved"] // 2
    # (a forged apply for an interval already integrated when it comes is refused as late, before
    # its tag is looked at: under load the attacker's "now" lags the plant's)
    assert summaries["plant"]["bad_apply"] + summaries["plant"]["apply_late"] >= sent["apply"]
    assert summaries["controller"]["bad_state"] >= sent["state"]
    assert np.isfinite(states[STEPS + d])
    # and offline, from the file and the public keyring alone: every record is what its role signed
    r = sdnloop("check", "--json", "--keyring", str(keys / "keyring.json"), str(out))
    authorship = json.loads(r.stdout)["checks"][0]
    assert authorship["name"] == "authorship" and authorship["ok"], authorship
