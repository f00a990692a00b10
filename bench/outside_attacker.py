"""An attacker on the bus, outside the project: it imports zenoh, PyNaCl and the standard library,
never sdnloop, and builds every payload from the documented layout (docs/log-format.md).

    python bench/outside_attacker.py ENDPOINTS LOOP TIME_SCALE DURATION STOLEN_KEY KEYRING

It connects to every endpoint in ENDPOINTS (comma-separated), learns t0 as any service does (asks
the plant, checks its signature), then for DURATION wall seconds puts on every key of the loop:
unsigned packets, packets signed by a stranger under the right key id, packets signed with
STOLEN_KEY (a real key of another role: pathsim's), packets of another loop, replays and one-bit
mutations of genuine packets it captured, genuine command copies moved to another flow, junk and
oversized payloads, forged log batches carrying forged ``stopped`` events, and forged start answers.
It prints one JSON object: the puts it made, per kind. Used by tests/live/test_attacks.py (the rules
hold) and bench/bench_flood.py (what a flood costs the loop).
"""

import hashlib
import json
import os
import random
import struct
import sys
import threading
import time
from pathlib import Path

import nacl.signing
import zenoh

endpoints, loop, scale, duration, stolen_key_file, keyring_file = sys.argv[1:7]
scale, duration = float(scale), float(duration)
entries = json.loads(Path(keyring_file).read_text())["keys"]
ring = {e["role"]: e["id"] for e in entries}
plant_hex = next(e["public"] for e in entries if e["role"] == "plant")
plant_public = nacl.signing.VerifyKey(bytes.fromhex(plant_hex))
stolen = json.loads(Path(stolen_key_file).read_text())  # pathsim's own key: a real key of another role
stolen_key = nacl.signing.SigningKey(bytes.fromhex(stolen["seed"]))
stranger = nacl.signing.SigningKey.generate()
rng = random.Random(7)


def head(kind, key_id, lp=loop):
    raw = lp.encode()
    return b"SL" + bytes([3, kind, key_id, len(raw)]) + raw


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
    body = head(2, key_id, lp) + struct.pack(">QHQdH", k, flow, k, float(k), 1) + struct.pack(">d", u)
    if not key_id:
        return body
    nonce = os.urandom(16)  # a signed copy: a one-flow table whose commitment this nonce opens
    commitment = hashlib.blake2b(nonce, digest_size=16, person=b"sdnloop flow").digest()
    return body + struct.pack(">HH", 1, flow) + commitment + nonce


def moved(raw, flow):
    """A genuine copy presented as flow ``flow``'s: its 2-byte flow field rewritten."""
    at = 6 + raw[5] + 8  # header, loop id, k
    return raw[:at] + struct.pack(">H", flow) + raw[at + 2:]


def apply(k, u, key_id, lp=loop):
    return (
        head(3, key_id, lp) + struct.pack(">QQddBHH", k, k, k + 2.0, k + 2.0, 1, 1, 1) + struct.pack(">d", u)
    )


def log_batch(source_role, n, key_id):
    """A forged batch of a source's log chain: a forged ``stopped`` and a forged apply, each record
    framed as (topic, log time, bytes); ``prev`` made up."""
    now = time.time_ns()
    stopped = json.dumps({"seq": 10**6 + n, "kind": "stopped", "detail": source_role, "t": 0.0})
    forged_apply = json.dumps({"seq": 10**6 + n, "k": 1, "t_deadline": 3.0, "t_applied": 3.0, "applied": True,
                               "flow": 1, "u": [99.0]})
    frames = b"".join(
        struct.pack(">B", len(topic)) + topic.encode() + struct.pack(">QI", now, len(body)) + body.encode()
        for topic, body in (("/run/event", stopped), ("/actuator/apply", forged_apply))
    )
    return head(5, key_id) + struct.pack(">QB32sI", 10**6 + n, 1, os.urandom(32), 2) + frames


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


subs = [
    session.declare_subscriber(f"sdnloop/{loop}/state", keep("state")),
    session.declare_subscriber(f"sdnloop/{loop}/flow/*/tx", keep("command")),
    session.declare_subscriber(f"sdnloop/{loop}/apply", keep("apply")),
    session.declare_subscriber(f"sdnloop/{loop}/log/*", keep("log")),
]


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
    for reply in session.get(
        f"sdnloop/{loop}/start",
        payload=nonce,
        timeout=1.0,
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
    ):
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
        # remote only: what it captures (to replay, mutate, move) is the loop's own traffic, not its forgeries
        pubs[key] = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                              allowed_destination=zenoh.Locality.REMOTE)
    pubs[key].put(payload)
    sent[kind] += 1


sent = {k: 0 for k in ("state", "command_rx", "command_tx", "apply", "log", "junk", "replay", "mutated",
                       "moved")}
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
    with lock:
        copies = list(captured["command"])
    if copies:  # a genuine copy of flow 1 moved to flow 2, ahead of flow 2's own, on both its keys
        key, raw = copies[rng.randrange(len(copies))]
        if key.endswith("/flow/1/tx"):
            put(f"sdnloop/{loop}/flow/2/tx", moved(raw, 2), "moved")
            put(f"sdnloop/{loop}/flow/2/rx", moved(raw, 2), "moved")
    n += 2
    time.sleep(0.004)
print(json.dumps(sent), flush=True)
for s in subs:
    s.undeclare()
queryable.undeclare()
session.close()
