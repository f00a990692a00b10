"""A check's verdict and how it is told.

Every check returns a :class:`Check`: pass or fail, one line of detail, and the records it blames,
each named ``topic k=.. seq=..`` with why (:func:`named`). The statistical checks run at the
fixed level :data:`ALPHA`, so that a correct loop passes each with probability >= 1 - ALPHA =
99.9 %. :func:`table` is the text report of a run's checks.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

ALPHA = 1e-3  # level of every statistical check (per check; split over flows by Bonferroni)
MAX_NAMED = 20  # offending records listed per check


@dataclass
class Check:
    """One check's verdict: ``records`` the offending records (each :func:`named`), ``extra`` the
    figures its JSON carries beside them."""

    name: str
    ok: bool
    detail: str
    records: list[dict[str, Any]] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        out = {"name": self.name, "ok": bool(self.ok), "detail": self.detail, **self.extra}
        if self.records:
            out["records"] = self.records[:MAX_NAMED]
            out["offending"] = len(self.records)
        return out


def named(topic: str, rec, why: str) -> dict[str, Any]:
    """An offending record of ``topic`` (a dict or a record model), named by ``k`` and ``seq``, and why."""
    if isinstance(rec, dict):
        return {"topic": topic, "k": rec.get("k"), "seq": rec["seq"], "why": why}
    return {"topic": topic, "k": getattr(rec, "k", None), "seq": rec.seq, "why": why}


def show_record(r: dict[str, Any]) -> str:
    """A :func:`named` record as the text report's ``topic k=.. seq=..: why``."""
    return f"{r['topic']} k={r['k']} seq={r['seq']}: {r['why']}"


def table(checks: list[Check], ok: bool) -> str:
    """The text report: one line per check, the first offending records under a failing one."""
    width = max(len(c.name) for c in checks)
    lines = [f"{'check':<{width}}  result  detail", f"{'-' * width}  ------  {'-' * 60}"]
    for c in checks:
        lines.append(f"{c.name:<{width}}  {'pass' if c.ok else 'FAIL':<6}  {c.detail}")
        if not c.ok:
            for r in c.records[:5]:
                lines.append(f"{'':<{width}}          - {show_record(r)}")
    lines.append("")
    lines.append("all checks pass" if ok else f"{sum(not c.ok for c in checks)} check(s) FAILED")
    return "\n".join(lines)
