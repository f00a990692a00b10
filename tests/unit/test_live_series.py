"""The live view's sans-IO core (``LiveSeries``), fed synthetic records, and the ``--foxglove`` flag.

Each derived series is checked against a computation of its own: the Clopper-Pearson interval from
scipy's exact binomial interval, ``p`` from the flows' closed form, the delay histogram from numpy's.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from helpers import REPO_ENV, paper_scenario
from scipy.stats import beta, binomtest

from sdnloop.errors import InputError
from sdnloop.live.live_flag import DEFAULT_ENDPOINT, parse_endpoint, url_of
from sdnloop.live.live_view import (
    DEFAULT_CONFIDENCE,
    TOPIC_LIVE_APPLY_ERROR,
    TOPIC_LIVE_DROPOUT,
    LiveApplyError,
    LiveDelayHistogram,
    LiveDropoutRate,
    LiveSeries,
    live_delays_topic,
    live_model_for_topic,
)
from sdnloop.log.contract import (
    TOPIC_APPLY,
    TOPIC_META,
    TOPIC_STATE,
    FlowShaped,
    make_meta,
    schema_bytes,
    schema_name,
)
from sdnloop.scenario import scenario_from_dict

TIME_SCALE = 0.01


def meta(**changes) -> dict:
    sc = scenario_from_dict(paper_scenario(**changes))
    return make_meta(sc, loop="live", seed=1, t0=1.7e9, time_scale=TIME_SCALE).model_dump(mode="json")


def apply(k: int, applied: bool, late_s: float = 0.0) -> dict:
    return {"seq": k, "k": k, "t_deadline": k + 2.0, "t_applied": k + 2.0 + late_s, "applied": applied,
            "flow": 1 if applied else None, "u": [0.5 if applied else 0.0]}


def shaped(flow: int, k: int, delay: float | None) -> dict:
    return {"seq": k, "k": k, "flow": flow, "t_in": float(k), "delay": delay,
            "t_out": None if delay is None else k + delay}


def test_the_running_dropout_rate_its_interval_and_p_after_every_decision():
    series = LiveSeries(meta(), confidence=0.99)
    rng = np.random.default_rng(3)
    drops = rng.random(200) < 0.3
    for k, dropped in enumerate(drops):
        out = dict(series.on_record(TOPIC_APPLY, apply(k, not dropped)))
        rate = LiveDropoutRate.model_validate(out[TOPIC_LIVE_DROPOUT])
        n, x = k + 1, int(drops[:k + 1].sum())
        ci = binomtest(x, n).proportion_ci(confidence_level=0.99, method="exact")
        assert (rate.k, rate.decisions, rate.dropouts) == (k, n, x)
        assert rate.rate == x / n
        assert rate.lo == pytest.approx(ci.low, abs=1e-9) and rate.hi == pytest.approx(ci.high, abs=1e-9)
        assert rate.confidence == 0.99 and rate.tau == 1.0  # i.i.d. flows: the plain interval
        assert rate.p == pytest.approx(math.exp(-2.0))  # two exp(0.5) flows, d h = 2: e^{-rbar d h}


def test_with_correlated_flows_the_interval_is_on_effective_counts_and_waits_for_enough_of_them():
    """As ``check`` judges bursty flows: Clopper-Pearson on k / tau of n / tau, none below 30 of them."""
    from sdnloop.impairments import dependence_time

    m = meta(flows=[{"delay": "exp:rate=0.5", "correlation": 0.9}, {"delay": "exp:rate=0.5"}])
    tau = dependence_time(scenario_from_dict(m["scenario"]).processes(), 2.0)
    assert tau > 2
    series = LiveSeries(m, confidence=0.99)
    drops = np.random.default_rng(5).random(400) < 0.2
    for k, dropped in enumerate(drops):
        rate = dict(series.on_record(TOPIC_APPLY, apply(k, not dropped)))[TOPIC_LIVE_DROPOUT]
        LiveDropoutRate.model_validate(rate)
        n, x = k + 1, int(drops[:k + 1].sum())
        assert rate["tau"] == tau and rate["rate"] == x / n
        if n / tau < 30:
            assert rate["lo"] is None and rate["hi"] is None
        else:
            ke, ne = x / tau, n / tau
            assert rate["lo"] == pytest.approx(beta.ppf(0.005, ke, ne - ke + 1) if x else 0.0, abs=1e-9)
            assert rate["hi"] == pytest.approx(beta.ppf(0.995, ke + 1, ne - ke), abs=1e-9)


def test_p_is_the_product_over_the_flows_of_the_scenario():
    series = LiveSeries(meta(flows=[{"delay": "exp:rate=0.5"}, {"delay": "const:value=3"},
                                    {"delay": "uniform:low=0,high=4,loss=0.2"}]))
    (_, rate), _ = series.on_record(TOPIC_APPLY, apply(0, True))
    assert rate["p"] == pytest.approx(math.exp(-1.0) * 1.0 * (1 - 0.8 * 0.5))


def test_the_apply_error_is_in_wall_microseconds_whatever_the_sign():
    series = LiveSeries(meta())
    for k, late in enumerate((0.0, 3e-3, -2e-3)):
        out = dict(series.on_record(TOPIC_APPLY, apply(k, k != 1, late)))
        err = LiveApplyError.model_validate(out[TOPIC_LIVE_APPLY_ERROR])
        assert err.k == k and err.applied == (k != 1)
        assert err.error_us == pytest.approx(abs(late) * TIME_SCALE * 1e6)


def test_a_flows_histogram_comes_every_n_copies_and_matches_the_recorded_delays():
    every = 50
    series = LiveSeries(meta(flows=[{"delay": "exp:rate=0.5,loss=0.1"}, {"delay": "exp:rate=0.5"}]),
                        every=every, bins=20)
    rng = np.random.default_rng(7)
    delays = [None if rng.random() < 0.1 else float(rng.exponential(2.0)) for _ in range(2000)]
    sent = []
    for k, delay in enumerate(delays):
        out = series.on_record("/flow/1/shaped", shaped(1, k, delay))
        assert [t for t, _ in out] == ([live_delays_topic(1)] if (k + 1) % every == 0 else [])
        sent += [m for _, m in out]
    assert len(sent) == len(delays) // every
    hist = LiveDelayHistogram.model_validate(sent[-1])
    delivered = np.array([d for d in delays if d is not None])
    counts, edges = np.histogram(delivered, bins=np.array(hist.edges))
    width = np.diff(edges)
    assert hist.copies == len(delays) and hist.lost == len(delays) - delivered.size
    assert hist.above == int((delivered > edges[-1]).sum())
    np.testing.assert_allclose(hist.density, counts / (len(delays) * width), rtol=1e-12)
    np.testing.assert_allclose(hist.centers, (edges[:-1] + edges[1:]) / 2)
    # the model is the bin average of F' = (1 - loss) r e^{-r t}: F's increments over the bins
    cdf = 0.9 * (1 - np.exp(-0.5 * edges))
    np.testing.assert_allclose(hist.model, np.diff(cdf) / width, rtol=1e-9)
    assert np.abs(np.array(hist.density) - hist.model).max() < 0.03  # 2000 draws of that law
    assert hist.deadline == 2.0
    assert hist.due_rate == (delivered <= 2.0).sum() / len(delays)
    assert hist.due_model == pytest.approx(0.9 * (1 - math.exp(-1.0)))
    assert edges[-1] >= 1.25 * 2.0 and 0.9 * (1 - math.exp(-0.5 * edges[-1])) >= 0.99 * 0.9 - 1e-9
    # the end of the run: only the flows with copies since their last histogram
    series.on_record("/flow/2/shaped", shaped(2, 0, 0.3))
    final = series.finish()
    assert [t for t, _ in final] == [live_delays_topic(2)]
    assert final[0][1]["copies"] == 1 and final[0][1]["density"][0] > 0


def test_models_and_dicts_alike_and_nothing_derived_before_the_meta_or_from_other_topics():
    series = LiveSeries()
    assert series.on_record(TOPIC_APPLY, apply(0, True)) == []
    assert series.on_record("/flow/1/shaped", shaped(1, 0, 0.1)) == []
    assert series.finish() == []
    series.on_record(TOPIC_META, meta())
    assert series.on_record(TOPIC_STATE, {"seq": 0, "k": 0, "t": 0.0, "x": [2.0]}) == []
    model = FlowShaped.model_validate(shaped(1, 0, 0.1))
    assert series.on_record("/flow/1/shaped", model) == []
    assert len(series.on_record(TOPIC_APPLY, apply(0, False))) == 2
    assert series.on_record("/flow/9/shaped", shaped(9, 0, 0.1)) == []  # not a flow of the scenario


def test_a_new_meta_starts_the_series_over():
    series = LiveSeries(meta())
    for k in range(5):
        series.on_record(TOPIC_APPLY, apply(k, False))
    series.on_record(TOPIC_META, meta())
    (_, rate), _ = series.on_record(TOPIC_APPLY, apply(0, True))
    assert (rate["decisions"], rate["dropouts"]) == (1, 0)


def test_a_meta_whose_scenario_cannot_be_rebuilt_derives_nothing_and_says_why():
    bad = meta()
    bad["scenario"]["flows"] = [{"delay": "empirical:file=/no/such/samples.txt"}]
    series = LiveSeries(bad)
    assert series.on_record(TOPIC_APPLY, apply(0, True)) == []
    assert series.problem and "/run/meta" in series.problem


def test_the_live_topics_schemas_come_from_the_log_contracts_function():
    for topic, model in ((TOPIC_LIVE_DROPOUT, LiveDropoutRate), (TOPIC_LIVE_APPLY_ERROR, LiveApplyError),
                         (live_delays_topic(3), LiveDelayHistogram)):
        assert live_model_for_topic(topic) is model
        schema = json.loads(schema_bytes(model))
        assert schema["type"] == "object" and set(schema["properties"]) == set(model.model_fields)
        assert schema_name(model) == f"sdnloop.{model.__name__}"
    assert live_model_for_topic("/live/delays/0") is None and live_model_for_topic("/plant/state") is None


def test_the_default_confidence_is_the_demos():
    from sdnloop.app.demo_report import CONFIDENCE

    assert DEFAULT_CONFIDENCE == CONFIDENCE


@pytest.mark.parametrize("text, expected", [("127.0.0.1:8765", ("127.0.0.1", 8765)),
                                            ("localhost:1", ("localhost", 1)),
                                            (" 0.0.0.0:65535", ("0.0.0.0", 65535)),
                                            ("[::1]:9000", ("::1", 9000))])
def test_the_flag_takes_host_colon_port(text, expected):
    assert parse_endpoint(text) == expected
    assert parse_endpoint(DEFAULT_ENDPOINT) == ("127.0.0.1", 8765)
    assert url_of("::1", 9000) == "ws://[::1]:9000" and url_of("h", 1) == "ws://h:1"


@pytest.mark.parametrize("text", ["8765", "127.0.0.1", "127.0.0.1:", ":8765", "host:0", "host:65536",
                                  "host:port", "ws://127.0.0.1:8765", "a b:1", "::1:8765"])
def test_a_bad_value_is_one_line_naming_the_flag_and_the_form(text):
    with pytest.raises(InputError) as err:
        parse_endpoint(text)
    message = str(err.value)
    assert message.startswith("--foxglove: expected HOST:PORT") and "\n" not in message


def test_nothing_of_foxglove_is_imported_without_the_flag():
    code = ("import sys\n"
            "from sdnloop.app.cli import build_parser\n"
            "import sdnloop.app.recorder, sdnloop.app.service_commands, sdnloop.app.demo\n"
            "import sdnloop.live.replay, sdnloop.live.live_view\n"
            "for name in ('record', 'demo', 'replay'):\n"
            "    build_parser(name)\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('foxglove', 'websockets')))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=REPO_ENV,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_a_duplicating_flows_histogram_counts_copies_not_duplicates_against_the_copys_own_law():
    series = LiveSeries(meta(flows=[{"delay": "exp:rate=0.5", "duplicate": 0.5}, {"delay": "exp:rate=0.5"}]),
                        every=10**6, bins=20)
    series.on_record("/flow/1/shaped", shaped(1, 0, 1.0))
    assert series.on_record("/flow/1/shaped", {**shaped(1, 0, 0.5), "duplicate": True}) == []
    hist = LiveDelayHistogram.model_validate(dict(series.finish())[live_delays_topic(1)])
    assert hist.copies == 1
    assert hist.due_model == pytest.approx(1 - math.exp(-1.0))  # the copy's F(dh), not the first arrival's
