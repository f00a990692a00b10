"""The hot records in CDR: ``check`` and ``check --keyring`` of a signed ~100k-record log against the
``mcap`` library iterating it, and each record's encoding cost on a service, JSON against CDR.

The log is :mod:`bench.bench_chain`'s (the paper's loop, Section III-A, with m = 2 flows, 7 records
a step, in signed chained batches of 25 steps through the recorder's core and writer), each record
encoded as :class:`sdnloop.service.log_stream.ServiceLog` encodes it
(:func:`sdnloop.log.records_cdr.encode_fields`: CDR on the hot topics); the recorder's core admits
them, decoding each record once. Every figure is CPU seconds of a whole command as a fresh process
(what a busy machine moves least), best of ``--repeat``. The targets (issue 23, item 4): ``check
--keyring`` at most 3x the ``mcap`` iteration, and at least twice as fast as ``check`` of the JSON
records on a log of the same length (``--baseline OLD.mcap`` times this checkout's ``check`` of
such a log; the figure of the code before this contract must be measured with that code).

    python -m bench.bench_records [--records 100000] [--repeat 5] [--baseline OLD.mcap]

(bench_chain's options; ``--repeat`` defaults to 3 there.)

Measured (2026-12-25, 2 cores, load average 1.3; CPU seconds of whole commands, best of 5; the
baseline log is bench_chain's run written by the code before CDR, checked by that code): the
``mcap`` iteration 1.24 s, ``check --keyring`` 2.44 s (2.0x: met), ``check`` 2.31 s against 2.30 s
for the JSON records (1.0x: the 2x is not met). In process ``read_run`` takes 0.40 s either way
(a dict a record is the cost, whether pydantic validates JSON or the codec decodes CDR), the
imports before any rule 0.55 s (``check --help``), scipy.stats 0.6 s (the KS, binomial and
Theil-Sen tests of ``delays`` and ``stability``) and the rules 0.7 s: a 2x needs check's rules
without scipy.stats and on columns rather than dicts. Encoding a service's record: 1.85 us in
CDR against 4.13 us in JSON.
"""

from __future__ import annotations

import json
import os
import sys
import time
from typing import Any

from bench import bench_chain
from bench.bench_chain import ROLES, best_of
from sdnloop.log.records_cdr import encode_fields

#: The JSON encoder the services used for every record before this contract (the rare ones still).
_JSON = json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode


def step_records(source: str, k: int, t0_ns: int) -> list[tuple[str, int, dict[str, Any]]]:
    """What ``source`` logs in step ``k`` as ``(topic, log_ns, fields)`` (bench_chain's run: each
    copy's delay drawn from exp(0.5), seeded by ``k``; the first copy due by d h = 2 applied)."""
    return bench_chain.step_fields(source, k, t0_ns)


def encode_costs(steps: int = 20_000) -> dict[str, float]:
    """Microseconds of CPU per record to encode a step's mix of hot records, as a service does:
    JSON (the stdlib encoder the services used) against CDR (:func:`encode_fields`), best of 5."""
    records = [(topic, {**fields}) for k in range(steps // 10) for source in ROLES
               for topic, _, fields in step_records(source, k, 0)]
    out: dict[str, float] = {}
    for name, encode in (("json", lambda topic, fields: _JSON(fields).encode("utf-8")),
                         ("cdr", encode_fields)):
        best = float("inf")
        for _ in range(5):
            start = time.process_time()
            for _ in range(10):
                for topic, fields in records:
                    encode(topic, fields)
            best = min(best, time.process_time() - start)
        out[f"{name}_encode_us_per_record"] = round(best / (10 * len(records)) * 1e6, 3)
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """bench_chain's measurement of a log of this contract (its records CDR where they are hot),
    then ``check --help`` and the services' encoding cost; the machine's load before and after."""
    load = os.getloadavg()[0]
    result = bench_chain.main(argv)
    extra: dict[str, Any] = {
        "check_help_s": best_of([sys.executable, "-m", "sdnloop", "check", "--help"], 5),
        **encode_costs(), "cores": os.cpu_count(),
        "load_average_1m_before": round(load, 2), "load_average_1m_after": round(os.getloadavg()[0], 2)}
    print(json.dumps(extra, indent=1))
    return {**result, **extra}


if __name__ == "__main__":
    main()
