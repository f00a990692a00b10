"""``sdnloop check [--keyring KEYS] LOG``: the command line of the checks: read the log, judge it
(:func:`~sdnloop.check.run.judge_run`; with a keyring, its authorship first:
:func:`~sdnloop.check.authorship.check_authorship`), print the table and the cost line, or the
JSON; exit code 1 when a check fails. Without a keyring the verdict says that authorship was not
verified.
"""

from __future__ import annotations

from pathlib import Path

from sdnloop.check.authorship import check_authorship
from sdnloop.check.cost import cost_line
from sdnloop.check.run import judge_run
from sdnloop.check.verdict import table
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
    parser.add_argument("--keyring", metavar="KEYS",
                        help="verify offline that each record is in its source's signed chain of batches: "
                             "a key directory (or its keyring.json) with the run's public keys")


def run_check(args) -> Result:
    from sdnloop.log.reader import read_run

    if not 0 <= args.max_software_late <= 1:
        raise LogError(f"--max-software-late: expected a fraction in [0, 1], got {args.max_software_late}")
    keyring = _keyring(args.keyring) if args.keyring is not None else None
    run = read_run(args.log, allow_incomplete=args.recovered)
    authorship = check_authorship(run, keyring) if keyring is not None else None
    checks, cost = judge_run(run, args.max_software_late)
    if authorship is not None:
        checks.insert(0, authorship)  # who wrote the log comes before what it says
    ok = all(c.ok for c in checks)
    payload = {"ok": ok, "log": str(args.log), "checks": [c.as_dict() for c in checks], "cost": cost,
               "authorship_verified": authorship is not None and authorship.ok}
    text = table(checks, ok) + ("" if authorship is not None else f"; {NOT_VERIFIED}")
    return Result(payload=jsonable(payload), text=text + "\n" + cost_line(cost), code=0 if ok else 1)


def _keyring(keys: str):
    """The public keyring of ``--keyring``: a key directory, or its ``keyring.json``."""
    from sdnloop.wire import load_keys

    path = Path(keys)
    return load_keys(path.parent if path.is_file() else path, None).keyring
