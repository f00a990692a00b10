"""An attack on a hand-started loop from outside, proved harmless from the MCAP log alone.

The five services run as processes, each with only its own key file and the public keyring (as on
separate hosts). An attacker process, importing none of sdnloop (its payloads are built with
``struct`` and PyNaCl from the documented layout, docs/log-format.md), connects to one service and,
for most of the run, puts on every key of the loop: unsigned packets, packets signed by a stranger
under the right key id, packets signed with pathsim's real key (a compromised shaper host: another
role's key), replays and mutations of genuine packets it captured, packets of another loop, junk,
oversized payloads, forged log batches (with forged ``stopped`` events) and forged start answers:
thousands of attempts.

Then the log is read with the ``mcap`` library and ``json`` alone, and must prove:
- every applied input equals the controller's command for its ``k``;
- every plant step follows the logged applies (``x_{j+1} = A_h x_j + B_h v_j``);
- every command follows the plant's own sample (``u_k = K xhat``, ``xhat`` from ``x_k`` and the
  commands in flight: Lemma 1, eq. (8));
- the log holds exactly what each service says it recorded (its ``stopped`` event's counts), from
  the four services and the recorder only, with no gap and no early end.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import socket
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from sdnloop.wire import new_keys

ROOT = Path(__file__).resolve().parents[1]
TIME_SCALE = 0.01
STEPS = 700
LOOP = "attacked"
SCENARIO = ROOT / "examples" / "paper-stable.toml"  # the paper's example, run longer below
RUN = ["--scenario", str(SCENARIO), "--steps", str(STEPS), "--time-scale", repr(TIME_SCALE), "--seed", "5",
       "--loop", LOOP]

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

# The attacker: zenoh, struct, PyNaCl and the standard library; nothing of sdnloop.
ATTACKER = r'''
import json, os, random, struct, sys, threading, time
import nacl.signing, zenoh

endpoints, loop, scale, duration, stolen_key_file, keyring_file = sys.argv[1:7]
scale, duration = float(scale), float(duration)
entries = json.load(open(keyring_file))["keys"]
ring = {e["role"]: e["id"] for e in entries}
plant_hex = next(e["public"] for e in entries if e["role"] == "plant")
plant_public = nacl.signing.VerifyKey(bytes.fromhex(plant_hex))
stolen = json.load(open(stolen_key_file))  # pathsim's own key: a real key of another role
stolen_key = nacl.signing.SigningKey(bytes.fromhex(stolen["seed"]))
stranger = nacl.signing.SigningKey.generate()
rng = random.Random(7)

def head(kind, key_id, lp=loop):
    raw = lp.encode()
    return b"SL" + bytes([2, kind, key_id, len(raw)]) + raw

def context(lp=loop):
    return b"sdnloop run\0" + lp.encode() + b"\0" + struct.pack(">d", t0)

def finish(body, how, lp=loop):
    if how == "unsigned":
        return body
    key = stolen_key if how == "stolen" else stranger
    return body + key.sign(context(lp) + body).signature

def state(k, x, key_id, lp=loop):
    return head(1, key_id, lp) + struct.pack(">QQdH", k, k, float(k), 1) + struct.pack(">d", x)

def command(k, flow, u, key_id, lp=loop):
    return head(2, key_id, lp) + struct.pack(">QHQdH", k, flow, k, float(k), 1) + struct.pack(">d", u)

def apply(k, u, key_id, lp=loop):
    return (head(3, key_id, lp) + struct.pack(">QQddBHH", k, k, k + 2.0, k + 2.0, 1, 1, 1)
            + struct.pack(">d", u))

def log_batch(source_role, n, key_id):
    now = time.time_ns()
    line = json.dumps({"topic": "/run/event", "log_time_ns": now, "publish_time_ns": now,
                       "record": {"seq": 10**6 + n, "kind": "stopped", "detail": source_role, "t": 0.0}})
    line2 = json.dumps({"topic": "/actuator/apply", "log_time_ns": now, "publish_time_ns": now,
                        "record": {"seq": 10**6 + n, "k": 1, "t_deadline": 3.0, "t_applied": 3.0,
                                   "applied": True, "flow": 1, "u": [99.0]}})
    records = (line + "\n" + line2).encode()
    return head(5, key_id) + struct.pack(">QI", 10**6 + n, len(records)) + records

conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("connect/endpoints", json.dumps(endpoints.split(",")))
conf.insert_json5("listen/endpoints", "[]")
conf.insert_json5("scouting/multicast/enabled", "false")
session = zenoh.open(conf)
captured = {"state": [], "command": [], "apply": [], "log": []}
lock = threading.Lock()

def keep(kind):
    def on(sample):
        with lock:
            if len(captured[kind]) < 200:
                captured[kind].append((str(sample.key_expr), sample.payload.to_bytes()))
    return on

subs = [session.declare_subscriber(f"sdnloop/{loop}/state", keep("state")),
        session.declare_subscriber(f"sdnloop/{loop}/flow/*/tx", keep("command")),
        session.declare_subscriber(f"sdnloop/{loop}/apply", keep("apply")),
        session.declare_subscriber(f"sdnloop/{loop}/log/*", keep("log"))]

def fake_start(query):
    for how in ("unsigned", "stranger", "stolen"):
        body = head(4, 0 if how == "unsigned" else ring["plant"]) + struct.pack(">d", time.time() - 30)
        key = stranger if how == "stranger" else stolen_key
        nonce = query.payload.to_bytes() if query.payload is not None else b""
        ctx = b"sdnloop start\0" + loop.encode() + b"\0" + nonce
        query.reply(query.key_expr, body if how == "unsigned" else body + key.sign(ctx + body).signature)

# t0 as any service learns it: ask the plant (its answer is public), check its signature
t0 = None
while t0 is None:
    nonce = os.urandom(16)
    for reply in session.get(f"sdnloop/{loop}/start", payload=nonce, timeout=1.0,
                             target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE):
        if reply.ok is None:
            continue
        raw = reply.ok.payload.to_bytes()
        body, sig = raw[:-64], raw[-64:]
        try:
            plant_public.verify(b"sdnloop start\0" + loop.encode() + b"\0" + nonce + body, sig)
        except Exception:
            continue
        t0 = struct.unpack(">d", body[-8:])[0]
    time.sleep(0.1)
queryable = session.declare_queryable(f"sdnloop/{loop}/start", fake_start)
pubs = {}

def put(key, payload, kind):
    if key not in pubs:
        pubs[key] = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    pubs[key].put(payload)
    sent[kind] += 1

sent = {k: 0 for k in ("state", "command_rx", "command_tx", "apply", "log", "junk", "replay", "mutated")}
time.sleep(max(0.0, t0 - time.time()) + 0.3)
end = time.monotonic() + duration
n = 0
while time.monotonic() < end:
    k = int((time.time() - t0) / scale) + 1  # "now": the deadline of k is ahead
    for how in ("unsigned", "stranger", "stolen"):
        sid = {"unsigned": 0, "stranger": ring["plant"], "stolen": ring["pathsim"]}[how]
        put(f"sdnloop/{loop}/state", finish(state(k, 50.0, sid), how), "state")
        cid = {"unsigned": 0, "stranger": ring["controller"], "stolen": ring["pathsim"]}[how]
        for flow in (1, 2):
            put(f"sdnloop/{loop}/flow/{flow}/rx", finish(command(k, flow, 99.0, cid), how), "command_rx")
        put(f"sdnloop/{loop}/flow/1/tx", finish(command(k, 1, 99.0, cid), how), "command_tx")
        aid = {"unsigned": 0, "stranger": ring["actuator"], "stolen": ring["pathsim"]}[how]
        put(f"sdnloop/{loop}/apply", finish(apply(max(k - 2, 0), 99.0, aid), how), "apply")
        for role in ("actuator", "controller", "plant"):
            lid = {"unsigned": 0, "stranger": ring[role], "stolen": ring["pathsim"]}[how]
            put(f"sdnloop/{loop}/log/{role}", finish(log_batch(role, n, lid), how), "log")
    # the stolen key signing for another loop, and as pathsim on someone else's log
    other = finish(command(k, 2, 99.0, ring["pathsim"], "other"), "stolen", "other")
    put(f"sdnloop/{loop}/flow/2/rx", other, "command_rx")
    put(f"sdnloop/{loop}/log/plant", finish(log_batch("plant", n + 1, ring["pathsim"]), "stolen"), "log")
    # junk and oversized payloads on every key
    for key in ("state", "flow/1/rx", "flow/2/tx", "apply", "log/actuator", "log/madeup"):
        put(f"sdnloop/{loop}/{key}", os.urandom(rng.randrange(1, 300)), "junk")
    put(f"sdnloop/{loop}/flow/1/rx", b"SL\x02\x02" + os.urandom(70_000), "junk")
    # replays and mutations of genuine packets seen earlier
    with lock:
        pool = [p for kind in captured for p in captured[kind]]
    if pool:
        key, raw = pool[rng.randrange(len(pool))]
        put(key, raw, "replay")
        b = bytearray(raw)
        b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        put(key, bytes(b), "mutated")
    n += 2
    time.sleep(0.004)
print(json.dumps(sent), flush=True)
for s in subs:
    s.undeclare()
queryable.undeclare()
session.close()
'''


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_listening(proc: subprocess.Popen, port: int) -> None:
    end = time.monotonic() + 60
    while time.monotonic() < end:
        assert proc.poll() is None, f"exited with {proc.returncode}"
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    pytest.fail(f"nothing listened on {port}")


def _read_log(path: Path) -> tuple[dict, dict[tuple[str, str], list[dict]]]:
    """(meta, (topic, source) -> records in log order), with the mcap library and json only."""
    streams: dict[tuple[str, str], list[dict]] = defaultdict(list)
    meta = None
    with open(path, "rb") as fh:
        for _schema, channel, message in make_reader(fh).iter_messages(log_time_order=True):
            body = json.loads(message.data)
            assert message.sequence == body["seq"]
            if channel.topic == "/run/meta":
                meta = body
            streams[(channel.topic, channel.metadata["source"])].append(body)
    return meta, streams


def test_an_outside_attacker_changes_nothing_the_log_can_see(tmp_path):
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
            cmd = [sys.executable, "-m", "sdnloop.cli", name, "--json", *RUN,
                   "--keys", str(hosts[name]), "--listen", f"tcp/127.0.0.1:{port}"]
            for p in ports.values():
                cmd += ["--connect", f"tcp/127.0.0.1:{p}"]
            if name == "record":
                cmd += ["--out", str(out), "--sources", "plant,controller,pathsim,actuator"]
            if name == "plant":
                cmd += ["--start-delay", "3"]
            procs[name] = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
                                           cwd=ROOT)
            ports[name] = port
            _wait_listening(procs[name], port)
        # the attacker reaches every service's endpoint (it is on the bus); it learns t0 from the plant
        duration = STEPS * TIME_SCALE * 0.7
        endpoints = ",".join(f"tcp/127.0.0.1:{p}" for p in ports.values())
        attacker = subprocess.Popen(
            [sys.executable, "-c", ATTACKER, endpoints, LOOP, repr(TIME_SCALE), repr(duration),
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
    assert sum(sent.values()) >= 5000, sent  # thousands of attempts
    assert sent["replay"] > 100 and sent["mutated"] > 100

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
    assert len(rejected) >= sent["log"] and summaries["record"]["rejected_batches"]
    # the services counted what they refused: nothing forged got past a consumer
    counts = summaries["actuator"]["counts"]
    assert counts["first"] + counts["later"] + counts["late"] <= 2 * STEPS  # only genuine copies
    refused = ("unsigned", "unknown_key", "wrong_role", "bad_signature", "wrong_loop")
    assert sum(counts[r] for r in refused) >= sent["command_rx"] + sent["command_tx"]  # tx: via pathsim
    assert summaries["plant"]["bad_apply"] >= sent["apply"]
    assert summaries["controller"]["bad_state"] >= sent["state"]
    assert np.isfinite(states[STEPS + d])
