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

    python -m bench.chain_floor ROLE PORT T0 STEPS M PERIOD OUT.mcap LOG [CONNECT_PORT ...]

``LOG`` is 1 or 0: with 0 nothing is logged, which separates the transport's share of the floor
from the log's. Each role prints one JSON line (its CPU seconds and message counts) and exits at
the end of the run.
"""

from __future__ import annotations

import contextlib
import json
import os
import resource
import struct
import sys
import threading
import time

import zenoh

from sdnloop.realtime import LOG_THREAD, name_thread
from sdnloop.service.usage import Usage

ROLES = ("record", "controller", "pathsim", "actuator", "plant")
LOG_BATCH_S = 0.25  # as run.log_batch
_ENCODE = json.JSONEncoder(separators=(",", ":")).encode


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

    def __init__(self, s: zenoh.Session, role: str, enabled: bool) -> None:
        self.enabled = enabled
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
            self._pub.put(b"\n".join(lines))

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self._flush()


def main(argv: list[str]) -> None:
    role, port, t0, steps, m, period, out_path = (argv[0], int(argv[1]), float(argv[2]), int(argv[3]),
                                                  int(argv[4]), float(argv[5]), argv[6])
    logging_on = argv[7] == "1"
    connect = [int(p) for p in argv[8:]]
    if role != "record":
        with contextlib.suppress(PermissionError, AttributeError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))  # as run.rt_priority
    s = _session(port, connect)
    end = t0 + (steps + 2) * period + 0.5
    counts = {"in": 0, "out": 0}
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

        def on_log(sample: zenoh.Sample) -> None:
            src = str(sample.key_expr).rsplit("/", 1)[1]
            with lock:
                ch = channels.get(src)
                if ch is None:
                    ch = channels[src] = writer.register_channel(src, "json", schema)
                for line in sample.payload.to_bytes().split(b"\n"):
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
        log = _Log(s, role, logging_on)
        if role == "controller":
            pubs = [_publisher(s, f"bench/flow/{i}/tx") for i in range(1, m + 1)]

            def on_state(sample: zenoh.Sample) -> None:
                k, x = struct.unpack_from("<Id", sample.payload.to_bytes())
                counts["in"] += 1
                t = time.time() - t0
                for i, pub in enumerate(pubs, 1):
                    pub.put(struct.pack("<IId", k, i, t) + bytes(114))  # a signed copy's size
                    counts["out"] += 1
                log.emit("/controller/command", k=k, t_send=t, u=[-x], x_hat=[x])

            keep += [pubs, s.declare_subscriber("bench/state", on_state)]
        elif role == "pathsim":
            pubs = {i: _publisher(s, f"bench/flow/{i}/rx") for i in range(1, m + 1)}

            def on_copy(sample: zenoh.Sample) -> None:
                data = sample.payload.to_bytes()
                k, i, t = struct.unpack_from("<IId", data)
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

            def on_copy(sample: zenoh.Sample) -> None:
                k, i, _ = struct.unpack_from("<IId", sample.payload.to_bytes())
                counts["in"] += 1
                now = time.time() - t0
                if now > (k + 1) * period:
                    counts["late"] += 1
                log.emit("/actuator/arrival", k=k, flow=i, t_arrive=now, on_time=True)
                seen[k] = seen.get(k, 0) + 1
                if seen[k] == m:
                    del seen[k]
                    apply_pub.put(struct.pack("<Id", k, 0.0) + bytes(40))
                    counts["out"] += 1
                    log.emit("/actuator/apply", k=k, t_deadline=now, t_applied=now, applied=True, flow=1,
                             u=[0.0])

            keep += [apply_pub, s.declare_subscriber("bench/flow/*/rx", on_copy)]
        elif role == "plant":
            state_pub = _publisher(s, "bench/state")

            def on_apply(sample: zenoh.Sample) -> None:
                counts["in"] += 1

            keep += [state_pub, s.declare_subscriber("bench/apply", on_apply)]
            x = 2.0
            for k in range(steps):
                time.sleep(max(0.0, t0 + k * period - time.time()))
                state_pub.put(struct.pack("<Id", k, x) + bytes(24))
                counts["out"] += 1
                log.emit("/plant/state", k=k, t=float(k), x=[x])
        time.sleep(max(0.0, end - time.time()))
        usage.mark_run_end()
        log.close()
    ru = resource.getrusage(resource.RUSAGE_SELF)
    print(json.dumps({"role": role, "cpu_s": ru.ru_utime + ru.ru_stime, **counts, **usage.by_thread()}),
          flush=True)
    s.close()
    os._exit(0)


if __name__ == "__main__":
    main(sys.argv[1:])
