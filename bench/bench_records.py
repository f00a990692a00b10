"""The hot records in CDR: ``check`` and ``check --keyring`` of a signed ~100k-record log against the
``mcap`` library iterating it, and each record's encoding cost on a service, JSON against CDR.

The log is :mod:`bench.bench_chain`'s (the paper's loop, Section III-A, with m = 2 flows, 7 records
a step, in signed chained batches of 25 steps through the recorder's core and writer), each record
encoded as :class:`sdnloop.service.log_stream.ServiceLog` encodes it
(:func:`sdnloop.log.records_cdr.encode_fields`: CDR on the hot topics); the recorder's core admits
them, decoding each record once. Every figure is CPU seconds of a whole command as a fresh process
(what a busy machine moves least), best of ``--repeat``. The targets (issue 23, item 4): ``check
--keyring`` at most 3x the ``mcap`` iteration, and at least twice as fast as ``check`` of the JSON
records on a log of the same length. That baseline is the code before this contract, so it is
measured with that code: ``--before-code OLD`` (a checkout of it, ``git worktree add OLD 0f917c2^``)
writes the same run with OLD's own ``bench_chain`` (its records JSON) and times OLD's ``check`` of it
in turn with this checkout's ``check --keyring``, round by round, both trees byte-compiled: the
median of the rounds' ratios (:func:`against_code_before`). ``--baseline OLD.mcap`` times this
checkout's ``check`` of another log.

    python -m bench.bench_records [--records 100000] [--repeat 5] [--before-code OLD] [--rounds 7]

(bench_chain's options; ``--repeat`` defaults to 3 there.)

Measured (2026-12-25 15:36-15:39 UTC, 2 cores, load average 4.3 falling to 2.9; a paired timer,
CPU seconds of whole commands in turn, medians; the baseline log written and checked by the code
before CDR): ``check --keyring`` 1.27x the ``mcap`` iteration (met), 0.68x ``check`` of the JSON
records before (2.02 s against 3.32 s, 15 rounds; the 2x is not met), 0.71x this code's own
``check --keyring`` before these changes. What is left, of about 1.3 s on a quiet core: 0.55 s
of start-up and imports (scipy.special and scipy.linalg 0.25 s of it: scipy clones numpy's
namespace, importing numpy.f2py, numpy.ma, numpy.testing), ``read_run`` 0.22 s, the authorship
check 0.15 s, the rules 0.36 s (the exact E J_N recursion over 14k steps 0.12 s). Encoding a
service's record (15:31 UTC, load average 7.4): 1.64 us in CDR against 3.53 us in JSON, best of 5.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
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


def cpu_of(argv: list[str], **kwargs: Any) -> float:
    """CPU seconds (user + system) of ``argv`` as a fresh process, run to its end."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run(argv, check=False, capture_output=True, **kwargs)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime


def against_code_before(code: Path, records: int, rounds: int) -> dict[str, Any]:
    """``check --keyring`` of a signed log of this checkout, paired round by round with ``check`` of
    the same run's records as the code in ``code`` writes and checks them (a checkout of the code
    before, e.g. ``git worktree add OLD 0f917c2^``: its records JSON): CPU seconds of each, in turn,
    after one round not counted, and the median of the rounds' ratios (pairs keep the ratio honest
    on a machine whose speed drifts)."""
    sdnloop = [sys.executable, "-m", "sdnloop", "check"]
    old_env = {**os.environ, "PYTHONPATH": str(code)}
    for tree in (code, Path(__file__).resolve().parents[1]):  # both byte-compiled, alike
        packages = [str(tree / p) for p in ("sdnloop", "controller", "pathsim", "actuator")
                    if (tree / p).is_dir()]
        subprocess.run([sys.executable, "-m", "compileall", "-q", *packages], check=True, capture_output=True)
    with tempfile.TemporaryDirectory(prefix="sdnloop-bench-records-") as tmp:
        new_log, new_keys = Path(tmp) / "new.mcap", Path(tmp) / "new-keys"
        old_log, old_keys = Path(tmp) / "old.mcap", Path(tmp) / "old-keys"
        bench_chain.write_signed_log(new_log, new_keys, records)
        write = ("import sys; from pathlib import Path; from bench.bench_chain import write_signed_log; "
                 "write_signed_log(Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]))")
        subprocess.run([sys.executable, "-c", write, str(old_log), str(old_keys), str(records)],
                       check=True, cwd=code, env=old_env)
        new = [*sdnloop, "--keyring", str(new_keys), str(new_log)]
        old = [*sdnloop, str(old_log)]
        pairs = []
        for i in range(rounds + 1):
            a = cpu_of(new)
            b = cpu_of(old, cwd=code, env=old_env)
            if i:
                pairs.append((a, b))
    ratios = sorted(a / b for a, b in pairs)
    return {"rounds": rounds, "check_keyring_cpu_s": round(statistics.median(a for a, _ in pairs), 3),
            "before_check_cpu_s": round(statistics.median(b for _, b in pairs), 3),
            "keyring_over_before_cpu_median": round(statistics.median(ratios), 3),
            "keyring_over_before_cpu_range": [round(ratios[0], 3), round(ratios[-1], 3)]}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """bench_chain's measurement of a log of this contract (its records CDR where they are hot),
    then ``check --help`` and the services' encoding cost; with ``--before-code OLD``, ``check
    --keyring`` paired with the code before (:func:`against_code_before`); the machine's load
    before and after."""
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--before-code", metavar="OLD", type=Path)
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--records", type=int, default=100_000)
    ours, rest = parser.parse_known_args(argv)
    load = os.getloadavg()[0]
    result = bench_chain.main([*rest, "--records", str(ours.records)])
    paired = {} if ours.before_code is None else {
        "paired_with_the_code_before": against_code_before(ours.before_code.resolve(), ours.records,
                                                           ours.rounds)}
    extra: dict[str, Any] = {**paired,
        "check_help_s": best_of([sys.executable, "-m", "sdnloop", "check", "--help"], 5),
        **encode_costs(), "cores": os.cpu_count(),
        "load_average_1m_before": round(load, 2), "load_average_1m_after": round(os.getloadavg()[0], 2)}
    print(json.dumps(extra, indent=1))
    return {**result, **extra}


if __name__ == "__main__":
    main()
