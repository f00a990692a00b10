"""``sdnloop check LOG``: prove from a run log alone that the loop kept the paper's rules.

The rules are those of Section III-A (the event-driven strategy eta, Fig. 2) and model eq. (3), one
module per rule group, each judging a :class:`~sdnloop.check.view.LogView` of the run's records:

- :mod:`~sdnloop.check.deadline_rule`: command ``u_k`` is applied at ``kh + dh`` from the FIRST copy
  that arrived by then, else a dropout (zero input);
- :mod:`~sdnloop.check.model`: ``x_{k+1} = A_h x_k + B_h v_k`` with ``v_k`` the input applied at
  ``kh`` (eq. (3));
- :mod:`~sdnloop.check.delays`: copy delays on flow ``i`` follow ``F_i`` (Section II), tested per flow
  by Kolmogorov-Smirnov on the delivered copies and a binomial test on the lost ones;
- :mod:`~sdnloop.check.dropout`: the rate is ``p = prod_i (1 - F_i(dh))`` (proof of Theorem 1),
  tested with a Clopper-Pearson interval on the dropouts the emulated network made; those software
  made, and every copy late through software, are named apart with the hop that made them late
  (:mod:`~sdnloop.check.attribution`);
- :mod:`~sdnloop.check.stability`: Lemma 2 / Theorem 1's verdict ``p < p_max`` against the observed
  trend of ``|x_k|^2``;
- :mod:`~sdnloop.check.timing` and :mod:`~sdnloop.check.completeness`: how precisely the deadlines
  were kept, and no record missing. A live log that ends before its run did (cut, or a killed
  recorder's, recovered: streams without their ``stopped`` event) fails completeness first, naming
  where it ends; the other rules then judge only the decisions it holds whole
  (:mod:`~sdnloop.check.cut`);
- :mod:`~sdnloop.check.cost`: the run's quadratic cost, information rather than a check.

:mod:`~sdnloop.check.run` runs them all on a read log (the scenario comes from ``/run/meta``),
:mod:`~sdnloop.check.command` is the command line. Every failing check names the offending records
as ``topic k=.. seq=..`` (:mod:`~sdnloop.check.verdict`). The statistical checks use fixed levels
(stated in their details) so that a correct loop passes with probability >= 99.9 % per check.
"""

from sdnloop.check.attribution import Attribution, attribute
from sdnloop.check.command import configure_check, run_check
from sdnloop.check.completeness import check_completeness
from sdnloop.check.cost import cost_line, realised_cost
from sdnloop.check.cut import (
    JOINED,
    Cut,
    begins_mid_run,
    cut_before_end,
    find_cut,
    since_every_stream_began,
    streams_without_stop,
    until_the_cut,
)
from sdnloop.check.deadline_rule import applied_inputs, check_deadline_rule, missing_applies
from sdnloop.check.delays import check_delays
from sdnloop.check.dropout import MIN_EFFECTIVE_DECISIONS, check_dropout, clopper_pearson, dropout_interval
from sdnloop.check.model import check_model
from sdnloop.check.run import check_run, judge_run
from sdnloop.check.stability import (
    MIN_TREND_STATES,
    NOT_IID_NOTE,
    TREND_POINTS,
    check_stability,
    stability_trend,
)
from sdnloop.check.timing import check_timing
from sdnloop.check.verdict import ALPHA, MAX_NAMED, Check, table
from sdnloop.check.view import LogView, arrange

__all__ = [
    "ALPHA", "JOINED", "MAX_NAMED", "MIN_EFFECTIVE_DECISIONS", "MIN_TREND_STATES", "NOT_IID_NOTE",
    "TREND_POINTS", "Attribution", "Check", "Cut", "LogView", "applied_inputs", "arrange", "attribute",
    "begins_mid_run", "check_completeness", "check_deadline_rule", "check_delays", "check_dropout",
    "check_model", "check_run", "check_stability", "check_timing", "clopper_pearson", "configure_check",
    "cost_line", "cut_before_end", "dropout_interval", "find_cut", "judge_run", "missing_applies",
    "realised_cost", "run_check", "since_every_stream_began", "stability_trend", "streams_without_stop",
    "table", "until_the_cut",
]
