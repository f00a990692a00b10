"""``sdnloop check [--keyring KEYS] LOG``: the command line of the checks: read the log, judge it
(:func:`~sdnloop.check.run.judge_run`; with a keyring, its authorship first:
:func:`~sdnloop.check.authorship.check_authorship`), print the table and the cost line, or the
JSON; exit code 1 when a check fails. Without a keyring the verdict says that authorship was not
verified.
"""

from __future__ import annotations

import os

from sdnloop.check.cost import cost_line
from sdnloop.check.run import check_log, load_keyring
from sdnloop.check.verdict import table
from sdnloop.collector import collector_paused
from sdnloop.errors import LogError
from sdnloop.result import Result, jsonable

#: What the verdict says of a log checked without a keyring.
NOT_VERIFIED = "authorship not verified (no --keyring: anyone who can write the file could have written it)"


def configure_check(parser) -> None:
    parser.add_argument("log", metavar="LOG.mcap", help="a run log")
    parser.add_argument("--max-software-late", type=float, default=0.02, metavar="FRACTION",
                        help="largest tolerated fraction of on-time copies made late by software (0.02)")
    parser.add_argument("--recovered", action="store_true",
                        help="accept a log whose writer was killed (read its completed chunks)")
    parser.add_argument("--loop", metavar="ID",
                        help="of a log of several loops (loops sharing links), judge this one "
                             "(default: each)")
    parser.add_argument("--keyring", metavar="KEYS",
                        help="verify offline that each record is in its source's signed chain of batches: "
                             "a key directory (or its keyring.json) with the run's public keys")


def run_check(args) -> Result:
    with collector_paused():  # the log's records live until the verdict: nothing for it to collect
        return _run_check(args)


def _run_check(args) -> Result:
    from sdnloop.log.loops import loops_in
    from sdnloop.log.reader import read_run
    from sdnloop.log.scan import scan_file

    if not 0 <= args.max_software_late <= 1:
        raise LogError(f"--max-software-late: expected a fraction in [0, 1], got {args.max_software_late}")
    keyring = load_keyring(args.keyring) if args.keyring is not None else None
    scan = scan_file(os.fspath(args.log), strict=not args.recovered)  # once, for every loop it holds
    loops = loops_in(scan)
    if args.loop is not None:
        loops = [args.loop]
    if not loops:
        run = read_run(args.log, allow_incomplete=args.recovered, scan=scan)
        verdict = check_log(run, keyring=keyring, max_software_late=args.max_software_late)
        payload = {**verdict.as_dict(), "log": str(args.log)}
        text = table(verdict.checks, verdict.ok) + ("" if keyring is not None else f"; {NOT_VERIFIED}")
        return Result(payload=jsonable(payload), text=text + "\n" + cost_line(verdict.cost),
                      code=0 if verdict.ok else 1)
    # a log of several loops: each judged as the run log it is
    verdicts, parts = [], []
    for loop in loops:
        run = read_run(args.log, allow_incomplete=args.recovered, loop=loop, scan=scan)
        v = check_log(run, keyring=keyring, max_software_late=args.max_software_late)
        verdicts.append({"loop": loop, **v.as_dict(), "log": str(args.log)})
        parts.append(f"loop {loop}:\n" + table(v.checks, v.ok) + "\n" + cost_line(v.cost))
    ok = all(v["ok"] for v in verdicts)
    text = "\n\n".join(parts) + ("" if keyring is not None else f"\n{NOT_VERIFIED}")
    return Result(payload=jsonable({"ok": ok, "log": str(args.log), "loops": verdicts}), text=text,
                  code=0 if ok else 1)
