"""``sdnloop check LOG``: the command line of the checks: read the log, judge it
(:func:`~sdnloop.check.run.judge_run`), print the table and the cost line, or the JSON; exit code
1 when a check fails.
"""

from __future__ import annotations

from sdnloop.check.cost import cost_line
from sdnloop.check.run import judge_run
from sdnloop.check.verdict import table
from sdnloop.errors import LogError
from sdnloop.result import Result, jsonable


def configure_check(parser) -> None:
    parser.add_argument("log", metavar="LOG.mcap", help="a run log")
    parser.add_argument("--max-software-late", type=float, default=0.02, metavar="FRACTION",
                        help="largest tolerated fraction of on-time copies made late by software (0.02)")
    parser.add_argument("--recovered", action="store_true",
                        help="accept a log whose writer was killed (read its completed chunks)")


def run_check(args) -> Result:
    from sdnloop.log.reader import read_run

    if not 0 <= args.max_software_late <= 1:
        raise LogError(f"--max-software-late: expected a fraction in [0, 1], got {args.max_software_late}")
    run = read_run(args.log, allow_incomplete=args.recovered)
    checks, cost = judge_run(run, args.max_software_late)
    ok = all(c.ok for c in checks)
    payload = {"ok": ok, "log": str(args.log), "checks": [c.as_dict() for c in checks], "cost": cost}
    return Result(payload=jsonable(payload), text=table(checks, ok) + "\n" + cost_line(cost),
                  code=0 if ok else 1)
