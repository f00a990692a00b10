"""Run-log throughput: RunLogWriter records/s and read_run records/s on a 200k-record log.

The log is a synthetic run of the paper's loop (Section III-A) with m = 2 flows: per step one
``/plant/state``, one ``/controller/command``, two ``/flow/<i>/shaped``, two ``/actuator/arrival``
and one ``/actuator/apply`` record (7 per step), the mix ``sdnloop check`` reads (goal: >= 100k
records/s). Also times the raw linear scan alone, ``recover`` of the same file, and the per-packet
costs on the live path: decoding a command copy (with its Ed25519 signature check) and a recorder envelope
round trip.

    python -m bench.bench_log [--records 200000] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import nacl.signing

from sdnloop.log import (
    TOPIC_APPLY,
    TOPIC_ARRIVAL,
    TOPIC_COMMAND,
    TOPIC_META,
    TOPIC_STATE,
    RunLogWriter,
    flow_topic,
    make_meta,
    read_run,
)
from sdnloop.log.contract import decode_envelope, encode_envelope, parse_record
from sdnloop.log.recover import recover
from sdnloop.log.scan import scan_file
from sdnloop.scenario import scenario_from_dict
from sdnloop.wire import (
    CommandCopy,
    Identity,
    Keyring,
    encode,
    run_context,
    signature_failure,
    unpack_command,
)

PER_STEP = 7
PAPER = {"A": 0.25, "B": 1, "h": 1, "d": 2, "x0": [2], "flows": [{"delay": "exp:rate=0.5"}] * 2}


def write_log(path: Path, records: int, flush_interval_s: float = 1.0) -> int:
    """Write about ``records`` records; return how many were written."""
    steps = max(1, (records - 1) // PER_STEP)
    t0 = time.time_ns()
    with RunLogWriter(path, flush_interval_s=flush_interval_s) as w:
        w.write(TOPIC_META, make_meta(scenario_from_dict(PAPER), loop="bench", seed=1, t0=t0 / 1e9,
                                      time_scale=0.01), t0)
        for k in range(steps):
            tk = t0 + k * 10_000_000
            x = 2.0 * 0.9**k
            w.write(TOPIC_STATE, {"seq": k, "k": k, "t": float(k), "x": [x]}, tk)
            w.write(TOPIC_COMMAND, {"seq": k, "k": k, "t_send": float(k), "u": [-0.72 * x], "x_hat": [x]},
                    tk + 1)
            for flow in (1, 2):
                delay = 0.37 * flow
                w.write(flow_topic(flow), {"seq": k, "k": k, "flow": flow, "t_in": float(k), "delay": delay,
                                           "t_out": k + delay}, tk + 2)
                w.write(TOPIC_ARRIVAL, {"seq": 2 * k + flow - 1, "k": k, "flow": flow, "t_arrive": k + delay,
                                        "on_time": True}, tk + 3)
            w.write(TOPIC_APPLY, {"seq": k, "k": k, "t_deadline": k + 2.0, "t_applied": k + 2.00001,
                                  "applied": True, "flow": 1, "u": [-0.72 * x]}, tk + 4)
    return 1 + steps * PER_STEP


def _rate(fn, n: int = 20_000) -> float:
    start = time.perf_counter()
    for _ in range(n):
        fn()
    return n / (time.perf_counter() - start)


def _packet_rates() -> dict[str, float]:
    key = nacl.signing.SigningKey(b"k" * 32)
    context = run_context("bench", 1.7e9)
    signer = Identity("controller", 1, key).signer(context)
    verifier = Keyring({1: ("controller", key.verify_key)}).verifier("controller", context)
    payload = encode(CommandCopy(loop="bench", k=7, flow=2, seq=30, t_send=7.0, u=[-0.72, 0.1]), signer)

    def decode_verify():
        *_, sig, signed = unpack_command(payload, q=2)
        return signature_failure(signed, sig, verifier)

    state = parse_record(TOPIC_STATE, {"seq": 7, "k": 7, "t": 7.0, "x": [1.5]})
    env = encode_envelope(TOPIC_STATE, state, time.time_ns())
    return {
        "command_decode_verify_per_s": _rate(decode_verify),
        "envelope_encode_per_s": _rate(lambda: encode_envelope(TOPIC_STATE, state, 1)),
        "envelope_decode_per_s": _rate(lambda: decode_envelope(env)),
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--records", type=int, default=200_000)
    parser.add_argument("--repeat", type=int, default=3, help="reads to time (the best is reported)")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        start = time.perf_counter()
        n = write_log(path, args.records)
        write_s = time.perf_counter() - start
        read_s, scan_s = [], []
        for _ in range(max(1, args.repeat)):
            start = time.perf_counter()
            log = read_run(path)
            read_s.append(time.perf_counter() - start)
            start = time.perf_counter()
            scan_file(str(path), strict=True)
            scan_s.append(time.perf_counter() - start)
        assert sum(log.counts.values()) == n
        start = time.perf_counter()
        recover(path, Path(tmp) / "fixed.mcap")
        recover_s = time.perf_counter() - start
        figures = {**_packet_rates(),
            "records": n,
            "file_bytes": path.stat().st_size,
            "bytes_per_record": path.stat().st_size / n,
            "write_records_per_s": n / write_s,
            "read_run_records_per_s": n / min(read_s),
            "scan_only_records_per_s": n / min(scan_s),
            "recover_records_per_s": n / recover_s,
            "read_goal_records_per_s": 100_000,
        }
    print(json.dumps(figures, indent=2))
    return figures


if __name__ == "__main__":
    main()
