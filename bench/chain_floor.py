"""The live loop's architecture with its rules taken out: what five Python processes on Zenoh cost.

``bench_realtime``'s ``cpu_per_copy`` compares the whole loop with a bare relay. A bare relay is one
hop; the loop is five processes (plant, controller, pathsim, actuator, recorder) and, per sample,
one state, ``m`` command copies, ``m`` shaped copies and one apply, each packet and state logged
as a JSON record that the recorder writes into MCAP. This script runs exactly that traffic with
nothing else: no validation, no MAC, no delay draws, no deadline rule, no busy-wait, the log
records encoded once and written as they come. Its CPU per copy is the floor of this
architecture: what any implementation of the loop as these five processes would spend before
doing the paper's work. The same peer-mode Zenoh settings as the services (loopback endpoints,
reliable, ``CongestionControl.BLOCK``, real-time priority, ``SCHED_FIFO`` where permitted for
the four loop processes). Each role also reports its CPU by thread over the run
(:class:`sdnloop.service.usage.Usage`, as the services do), and the actuator the copies that came
after their deadline ``(k + 1) * PERIOD`` (``d = 1``): what the bare chain itself misses.

``LOG`` is 1 or 0: with 0 nothing is logged, which separates the transport's share of the floor
from the log's. ``AUTH`` is 1 or 0: with 1 the chain also does the loop's authentication work and
nothing else of its rules, with the loop's own :class:`sdnloop.wire.LinkMacs` (a key per link) and
:mod:`sdnloop.wire.auth` (an Ed25519 key per role): the plant tags each sample, the controller
checks it and tags each copy for the actuator and for its shaper, the shaper checks its tag and
replaces it with its own, the actuator checks both, tags its apply and the plant checks it, and
every log batch is signed and verified by the recorder. That is the floor of any loop laid out as
these five processes whose every channel is authenticated as the product's is: what
authentication adds, measured rather than added up. Each role prints one JSON line
(its CPU seconds, message counts and, at the actuator, each copy's latency from ``k * PERIOD``)
and exits at the end of the run.

    python -m bench.chain_floor ROLE PORT T0 STEPS M PERIOD OUT.mcap LOG AUTH [CONNECT_PORT ...]
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import resource
import struct
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import nacl.signing
import numpy as np
import zenoh

from sdnloop.realtime import LOG_THREAD, name_thread
from sdnloop.service.usage import Usage
from sdnloop.wire import TAG_BYTES, LinkMacs
from sdnloop.wire.auth import SIGNING_ROLES, Keyring, Signer, Verifier, run_context

ROLES = ("record", "controller", "pathsim", "actuator", "plant")
LOG_BATCH_S = 0.25  # as run.log_batch
_ENCODE = json.JSONEncoder(separators=(",", ":")).encode
_SIG = 64
#: The key id of each signing role's key (the loop's services number theirs the same way).
KEY_IDS = {role: i for i, role in enumerate(SIGNING_ROLES, 1)}


def _signing_key(role: str) -> nacl.signing.SigningKey:
    """Each role's key, the same in every process of the chain: a benchmark measures the work of
    signing and verifying, not who holds which key."""
    return nacl.signing.SigningKey(hashlib.blake2b(f"bench chain {role}".encode(), digest_size=32).digest())


class _Auth:
    """One role's signer and the verifiers of the roles it hears, under the run's context, and the
    tags of the run's links (every process holds every link's key here: a benchmark measures the
    work of tagging and checking, not who holds which key)."""

    def __init__(self, role: str, t0: float, m: int) -> None:
        context = run_context("bench", t0)
        ring = Keyring({KEY_IDS[r]: (r, _signing_key(r).verify_key) for r in SIGNING_ROLES})
        self._signer = Signer(KEY_IDS[role], _signing_key(role), context) if role in SIGNING_ROLES else None
        self._ring, self._context = ring, context
        links = ["state", "command", "apply", *(f"{d}/{i}" for i in range(1, m + 1) for d in ("tx", "rx"))]
        self.macs = LinkMacs({link: hashlib.blake2b(f"bench link {link}".encode(), digest_size=32).digest()
                              for link in links})

    def tagged(self, link: str, body: bytes) -> bytes:
        return body + self.macs.tag(link, body)

    def check_tag(self, link: str, data: bytes) -> None:
        """The loop refuses what fails; the chain never sees a forgery, so a failure is a bug here."""
        if self.macs.failure(link, data[:-TAG_BYTES], data[-TAG_BYTES:]) is not None:
            raise SystemExit(f"chain_floor: a {link} tag did not verify")

    def sign(self, body: bytes) -> bytes:
        assert self._signer is not None, "the recorder signs nothing"
        return self._signer(body)

    def verifier(self, role: str) -> Verifier:
        return self._ring.verifier(role, self._context)


def spread_us(seconds, unit: float = 1e6) -> dict[str, float]:
    """Count, median, p90, p99, p99.9 and max of ``|seconds|`` in microseconds (``unit`` per second)."""
    a = np.abs(np.asarray(seconds, dtype=float)) * unit
    if a.size == 0:
        return {"n": 0}
    return {"n": int(a.size), **{q: round(float(np.percentile(a, p)), 1) for q, p in
                                 (("median", 50), ("p90", 90), ("p99", 99), ("p99_9", 99.9), ("max", 100))}}


def _check(verifier: Verifier | None, role: str, signed: bytes, sig: bytes) -> None:
    """The loop refuses what fails; the chain never sees a forgery, so a failure is a bug here."""
    if verifier is not None and verifier.failure(KEY_IDS[role], signed, sig) is not None:
        raise SystemExit(f"chain_floor: a {role} signature did not verify")


def _session(port: int, connect: list[int]) -> zenoh.Session:
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{p}" for p in connect]))
    return zenoh.open(c)


def _publisher(s: zenoh.Session, key: str) -> zenoh.Publisher:
    return s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                               reliability=zenoh.Reliability.RELIABLE, priority=zenoh.Priority.REAL_TIME)


class _Log:
    """Records as JSON lines, one Zenoh message per ``LOG_BATCH_S``: the services' log stream, bare."""

    def __init__(self, s: zenoh.Session, role: str, enabled: bool,
                 signer: Callable[[bytes], bytes] | None = None) -> None:
        self.enabled = enabled
        self._signer = signer
        self._pub = s.declare_publisher(f"bench/log/{role}", congestion_control=zenoh.CongestionControl.BLOCK)
        self._lines: list[bytes] = []
        self._lock = threading.Lock()
        self._seq = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def emit(self, topic: str, **fields) -> None:
        if not self.enabled:
            return
        t = time.time_ns()
        with self._lock:
            self._seq += 1
            self._lines.append(_ENCODE({"topic": topic, "log_time_ns": t, "publish_time_ns": t,
                                        "record": {"seq": self._seq, **fields}}).encode())

    def _run(self) -> None:
        name_thread(LOG_THREAD)  # told apart in the CPU by thread, as the services' log thread
        while not self._stop.wait(LOG_BATCH_S):
            self._flush()

    def _flush(self) -> None:
        with self._lock:
            lines, self._lines = self._lines, []
        if lines:
            batch = b"\n".join(lines)
            self._pub.put(batch + self._signer(batch) if self._signer is not None else batch)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self._flush()


def main(argv: list[str]) -> None:
    role, port, t0, steps, m, period, out_path = (argv[0], int(argv[1]), float(argv[2]), int(argv[3]),
                                                  int(argv[4]), float(argv[5]), argv[6])
    logging_on, auth_on = argv[7] == "1", argv[8] == "1"
    connect = [int(p) for p in argv[9:]]
    auth = _Auth(role, t0, m) if auth_on else None
    if role != "record":
        with contextlib.suppress(PermissionError, AttributeError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))  # as run.rt_priority
    s = _session(port, connect)
    end = t0 + (steps + 2) * period + 0.5
    counts: dict[str, Any] = {"in": 0, "out": 0}
    usage = Usage()  # the CPU by thread over the run, as the services report it
    threading.Timer(max(0.0, t0 - time.time()), usage.mark_run_start).start()
    keep: list = []  # subscribers and publishers live until the end
    if role == "record":
        from mcap.writer import Writer

        out = open(out_path, "wb")  # noqa: SIM115 (closed after finish, below)
        writer = Writer(out)
        writer.start()
        schema = writer.register_schema("bare", "jsonschema", b"{}")
        channels: dict[str, int] = {}
        lock = threading.Lock()

        verifiers = {r: auth.verifier(r) for r in SIGNING_ROLES} if auth else {}

        def on_log(sample: zenoh.Sample) -> None:
            src = str(sample.key_expr).rsplit("/", 1)[1]
            data = sample.payload.to_bytes()
            if auth is not None:
                _check(verifiers[src], src, data[:-_SIG], data[-_SIG:])
                data = data[:-_SIG]
            with lock:
                ch = channels.get(src)
                if ch is None:
                    ch = channels[src] = writer.register_channel(src, "json", schema)
                for line in data.split(b"\n"):
                    counts["in"] += 1
                    writer.add_message(channel_id=ch, log_time=time.time_ns(), data=line,
                                       publish_time=time.time_ns(), sequence=counts["in"])

        keep.append(s.declare_subscriber("bench/log/*", on_log))
        time.sleep(max(0.0, end + 0.5 - time.time()))
        usage.mark_run_end()
        with lock:
            writer.finish()
        out.close()
    else:
        log = _Log(s, role, logging_on, auth.sign if auth else None)
        if role == "controller":
            pubs = [_publisher(s, f"bench/flow/{i}/tx") for i in range(1, m + 1)]

            def on_state(sample: zenoh.Sample) -> None:
                data = sample.payload.to_bytes()
                k, x = struct.unpack_from("<Id", data)
                if auth is not None:
                    auth.check_tag("state", data)
                counts["in"] += 1
                t = time.time() - t0
                for i, pub in enumerate(pubs, 1):
                    body = struct.pack("<IId", k, i, t) + bytes(31)  # a copy's size (47 bytes, 79 tagged)
                    if auth is not None:  # its tag for the actuator, then its hop tag for the shaper
                        body = auth.tagged(f"tx/{i}", auth.tagged("command", body))
                    pub.put(body)
                    counts["out"] += 1
                log.emit("/controller/command", k=k, t_send=t, u=[-x], x_hat=[x])

            keep += [pubs, s.declare_subscriber("bench/state", on_state)]
        elif role == "pathsim":
            pubs = {i: _publisher(s, f"bench/flow/{i}/rx") for i in range(1, m + 1)}

            def on_copy(sample: zenoh.Sample) -> None:
                data = sample.payload.to_bytes()
                k, i, t = struct.unpack_from("<IId", data)
                if auth is not None:  # its hop tag checked, and replaced by the shaper's
                    auth.check_tag(f"tx/{i}", data)
                    data = auth.tagged(f"rx/{i}", data[:-TAG_BYTES])
                counts["in"] += 1
                pubs[i].put(data)
                counts["out"] += 1
                now = time.time() - t0
                log.emit(f"/flow/{i}/shaped", k=k, flow=i, t_in=t, delay=0.0, t_out=t, t_recv=now,
                         t_release=now)

            keep += [pubs, s.declare_subscriber("bench/flow/*/tx", on_copy)]
        elif role == "actuator":
            apply_pub = _publisher(s, "bench/apply")
            seen: dict[int, int] = {}
            counts["late"] = 0  # copies that came after their deadline (k + 1) * period, d = 1
            latency: list[float] = []  # each copy's arrival after k * period: the chain's whole path

            def on_copy(sample: zenoh.Sample) -> None:
                now = time.time() - t0
                data = sample.payload.to_bytes()
                k, i, _ = struct.unpack_from("<IId", data)
                if auth is not None:  # the shaper's tag, then the controller's
                    auth.check_tag(f"rx/{i}", data)
                    auth.check_tag("command", data[:-TAG_BYTES])
                counts["in"] += 1
                latency.append(now - k * period)
                if now > (k + 1) * period:
                    counts["late"] += 1
                log.emit("/actuator/arrival", k=k, flow=i, t_arrive=now, on_time=True)
                seen[k] = seen.get(k, 0) + 1
                if seen[k] == m:
                    del seen[k]
                    body = struct.pack("<Id", k, 0.0) + bytes(37)  # an apply's size (49 bytes, 65 tagged)
                    apply_pub.put(auth.tagged("apply", body) if auth else body)
                    counts["out"] += 1
                    log.emit("/actuator/apply", k=k, t_deadline=now, t_applied=now, applied=True, flow=1,
                             u=[0.0])

            keep += [apply_pub, s.declare_subscriber("bench/flow/*/rx", on_copy)]
        elif role == "plant":
            state_pub = _publisher(s, "bench/state")

            def on_apply(sample: zenoh.Sample) -> None:
                if auth is not None:
                    auth.check_tag("apply", sample.payload.to_bytes())
                counts["in"] += 1

            keep += [state_pub, s.declare_subscriber("bench/apply", on_apply)]
            x = 2.0

            def sample(k: int) -> bytes:
                return struct.pack("<Id", k, x) + bytes(31)  # a sample's size (43 bytes, 59 tagged)

            # each sample packed before its instant, so that only its tag and the put are on the
            # path: the least a loop can leave there (the plant knows x_k once the input held
            # over the period before it is in, well before kh)
            ready = sample(0)
            for k in range(steps):
                time.sleep(max(0.0, t0 + k * period - time.time()))
                state_pub.put(auth.tagged("state", ready) if auth else ready)
                counts["out"] += 1
                log.emit("/plant/state", k=k, t=float(k), x=[x])
                if k + 1 < steps:
                    ready = sample(k + 1)
        time.sleep(max(0.0, end - time.time()))
        usage.mark_run_end()
        log.close()
        if role == "actuator" and latency:
            counts["latency_us"] = spread_us(latency)
    ru = resource.getrusage(resource.RUSAGE_SELF)
    print(json.dumps({"role": role, "cpu_s": ru.ru_utime + ru.ru_stime, **counts, **usage.by_thread()}),
          flush=True)
    s.close()
    os._exit(0)


if __name__ == "__main__":
    main(sys.argv[1:])
