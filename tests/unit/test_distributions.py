"""sdnloop.distributions: each law against an independent reference, its sampler, the spec language."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from fuzzing import FUZZ
from hypothesis import given
from hypothesis import strategies as st
from scipy import stats

from sdnloop.distributions import (
    KNOWN_KINDS,
    Empirical,
    Exponential,
    dropout_probability,
    exponential_flows,
    parse_delay,
    parse_delay_list,
)
from sdnloop.errors import InputError

KS_ALPHA = 1e-3  # reject the sampler when the KS p-value falls below this (fixed seeds: deterministic)
Z_MEAN = 4.0  # sample mean within 4 standard errors of the mean (two-sided ~6e-5)
N = 4000

# spec -> an independent scipy.stats reference for the delivered delay G
CONTINUOUS = {
    "exp:rate=0.5": stats.expon(scale=2.0),
    "shifted_exp:shift=0.1,rate=2": stats.expon(loc=0.1, scale=0.5),
    "uniform:low=0.2,high=1.5": stats.uniform(loc=0.2, scale=1.3),
    "gamma:shape=2.5,rate=3": stats.gamma(a=2.5, scale=1 / 3),
    "gamma:shape=0.7,rate=1": stats.gamma(a=0.7, scale=1.0),
    "lognormal:mu=-3,sigma=0.5": stats.lognorm(s=0.5, scale=math.exp(-3)),
    "pareto:scale=0.01,shape=2.5": stats.pareto(b=2.5, scale=0.01),
    "normal:mean=0.2,std=0.05": stats.truncnorm(a=-4.0, b=np.inf, loc=0.2, scale=0.05),
    "normal:mean=0.05,std=0.1": stats.truncnorm(a=-0.5, b=np.inf, loc=0.05, scale=0.1),
    "normal:mean=-0.3,std=0.1": stats.truncnorm(a=3.0, b=np.inf, loc=-0.3, scale=0.1),
}


def _grid(ref) -> np.ndarray:
    lo, hi = ref.ppf(1e-6), ref.ppf(1 - 1e-6)
    return np.concatenate([[-1.0, 0.0], np.linspace(lo, hi, 400)])


@pytest.mark.parametrize("spec", CONTINUOUS)
def test_cdf_and_pdf_match_an_independent_reference(spec):
    dist, ref = parse_delay(spec), CONTINUOUS[spec]
    t = _grid(ref)
    np.testing.assert_allclose(dist.delivered_cdf(t), ref.cdf(t), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(dist.pdf(t[2:]), ref.pdf(t[2:]), rtol=1e-8, atol=1e-12)
    assert dist.mean() == pytest.approx(ref.mean(), rel=1e-10)


@pytest.mark.parametrize("spec", CONTINUOUS)
@pytest.mark.parametrize("loss", [0.0, 0.2])
def test_cdf_is_monotone_starts_at_zero_and_tops_out_at_one_minus_loss(spec, loss):
    dist = parse_delay(spec + (f",loss={loss}" if loss else ""))
    t = _grid(CONTINUOUS[spec])
    f = dist.cdf(t)
    assert np.all(np.diff(f) >= 0)
    assert dist.cdf(0.0) == 0.0 and dist.cdf(-5.0) == 0.0
    assert dist.cdf(1e9) == pytest.approx(1 - loss, abs=1e-12)
    np.testing.assert_allclose(f, (1 - loss) * dist.delivered_cdf(t))


@pytest.mark.parametrize("spec", CONTINUOUS)
def test_pdf_integrates_to_the_cdf(spec):
    dist = parse_delay(spec + ",loss=0.1")
    ref = CONTINUOUS[spec]
    lo, mid = ref.ppf(0.01), ref.ppf(0.7)  # from the 1 % quantile: gamma(0.7) has a pole at 0
    t = np.linspace(lo, mid, 20001)
    integral = np.trapezoid(dist.pdf(t), t)
    assert integral == pytest.approx(dist.cdf(mid) - dist.cdf(lo), abs=2e-4)


@pytest.mark.parametrize("spec", CONTINUOUS)
def test_sampler_follows_the_cdf_by_kolmogorov_smirnov(spec):
    dist = parse_delay(spec)
    x = dist.sample(np.random.default_rng(20260101), N)
    assert x.shape == (N,) and np.all(np.isfinite(x)) and np.all(x >= 0)
    result = stats.kstest(x, dist.delivered_cdf)
    assert result.pvalue > KS_ALPHA, result


@pytest.mark.parametrize("spec", CONTINUOUS)
def test_sample_mean_within_a_confidence_interval_of_the_mean(spec):
    dist = parse_delay(spec)
    x = dist.sample(np.random.default_rng(7), N)
    half_width = Z_MEAN * x.std(ddof=1) / math.sqrt(N)
    assert abs(x.mean() - dist.mean()) < half_width


def test_ks_rejects_a_wrong_law():
    """The KS check above has power: a sampler off by 10 % in rate fails it."""
    x = parse_delay("exp:rate=0.55").sample(np.random.default_rng(1), N)
    assert stats.kstest(x, parse_delay("exp:rate=0.5").delivered_cdf).pvalue < KS_ALPHA


@pytest.mark.parametrize("spec", ["exp:rate=0.5,loss=0.05", "pareto:scale=0.01,shape=2.5,loss=0.3",
                                  "const:value=0.2,loss=0.5"])
def test_lost_fraction_inside_a_binomial_interval(spec):
    dist = parse_delay(spec)
    x = dist.sample(np.random.default_rng(3), 20000)
    lost = int(np.isinf(x).sum())
    ci = stats.binomtest(lost, x.size).proportion_ci(confidence_level=0.999)
    assert ci.low <= dist.loss <= ci.high
    delivered = x[np.isfinite(x)]
    assert np.all(delivered >= 0)


def test_sampler_is_deterministic_for_a_seed_and_shapes_follow_size():
    dist = parse_delay("gamma:shape=2,rate=3,loss=0.1")
    a = dist.sample(np.random.default_rng(5), (3, 4))
    b = dist.sample(np.random.default_rng(5), (3, 4))
    assert a.shape == (3, 4)
    np.testing.assert_array_equal(a, b)


def test_constant():
    dist = parse_delay("const:value=0.3")
    np.testing.assert_array_equal(dist.sample(np.random.default_rng(0), 10), np.full(10, 0.3))
    assert dist.cdf(0.2999) == 0.0 and dist.cdf(0.3) == 1.0
    assert dist.mean() == 0.3 and dist.pdf(0.3) is None
    zero = parse_delay("const:value=0")  # zero-delay shapers for software-only timing benchmarks
    assert zero.cdf(0.0) == 1.0 and zero.sample(np.random.default_rng(0), 3).tolist() == [0, 0, 0]


def test_erlang_is_a_gamma_with_whole_shape():
    dist = parse_delay("erlang:k=3,rate=2")
    assert dist.spec == "gamma:shape=3,rate=2"
    t = np.linspace(0, 5, 50)
    # Erlang CDF in closed form: 1 - sum_{n<k} e^{-rt} (rt)^n / n!
    closed = 1 - sum(np.exp(-2 * t) * (2 * t) ** n / math.factorial(n) for n in range(3))
    np.testing.assert_allclose(dist.cdf(t), closed, atol=1e-12)


def test_heavy_tail_mean_is_infinite_when_it_does_not_exist():
    assert parse_delay("pareto:scale=1,shape=0.8").mean() == math.inf
    x = parse_delay("pareto:scale=1,shape=0.01").sample(np.random.default_rng(0), 1000)
    assert np.all(np.isfinite(x))  # overflowing draws are clamped: inf only ever means "lost"


# --- empirical ---------------------------------------------------------------------------------


def test_empirical_ecdf_resampling_and_mean(tmp_path):
    values = [0.01, 0.02, 0.02, 0.05, 0.1]
    f = tmp_path / "delays.txt"
    f.write_text("# measured one-way delays, seconds\n" + "\n".join(map(str, values)) + "\n\n")
    dist = parse_delay(f"empirical:file={f}")
    assert isinstance(dist, Empirical) and dist.spec == f"empirical:file={f}"
    # step ECDF: right-continuous, jumps of 1/n at each sample
    assert dist.cdf(0.0) == 0.0
    assert dist.cdf(0.01) == pytest.approx(0.2) and dist.cdf(0.0199) == pytest.approx(0.2)
    assert dist.cdf(0.02) == pytest.approx(0.6) and dist.cdf(0.1) == 1.0
    assert dist.mean() == pytest.approx(np.mean(values))
    x = dist.sample(np.random.default_rng(2), 10000)
    assert set(np.unique(x)) <= set(values)
    # frequencies against the ECDF weights, chi-square at alpha 1e-3
    support, counts = np.unique(x, return_counts=True)
    expected = np.array([values.count(v) for v in support]) / len(values) * x.size
    assert stats.chisquare(counts, expected).pvalue > KS_ALPHA
    dens = dist.pdf(np.linspace(-0.1, 0.2, 3001))
    assert np.trapezoid(dens, np.linspace(-0.1, 0.2, 3001)) == pytest.approx(1.0, abs=0.01)


def test_empirical_reads_csv_first_column_with_header_and_relative_to_base_dir(tmp_path):
    (tmp_path / "d.csv").write_text("delay_s,flow\n0.5,1\n0.25,2\n1.0,1\n")
    dist = parse_delay("empirical:file=d.csv,loss=0.1", base_dir=tmp_path)
    assert dist.spec == "empirical:file=d.csv,loss=0.1"
    assert dist.mean() == pytest.approx(1.75 / 3)
    assert dist.cdf(0.5) == pytest.approx(0.9 * 2 / 3)


@pytest.mark.parametrize(
    ("content", "needle"),
    [("", "holds no samples"), ("0.1\nabc\n", "line 2: expected a number"),
     ("0.1\n-0.2\n", "line 2: expected a finite delay >= 0"), ("0.1\ninf\n", "line 2")],
)
def test_empirical_bad_files(tmp_path, content, needle):
    f = tmp_path / "bad.txt"
    f.write_text(content)
    with pytest.raises(InputError, match=needle):
        parse_delay(f"empirical:file={f}")


def test_empirical_refuses_missing_and_non_regular_files(tmp_path):
    for path in (tmp_path / "nope.txt", tmp_path, "/dev/null"):
        with pytest.raises(InputError, match="file: no such regular file"):
            parse_delay(f"empirical:file={path}")
    f = tmp_path / "bin.txt"
    f.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(InputError, match="cannot read"):
        parse_delay(f"empirical:file={f}")


# --- the spec language -------------------------------------------------------------------------

CANONICAL = [
    "exp:rate=0.5",
    "exp:rate=0.5,loss=0.01",
    "shifted_exp:shift=0.1,rate=2",
    "const:value=0.3",
    "const:value=0",
    "uniform:low=0,high=1",
    "gamma:shape=2,rate=3",
    "gamma:shape=2.5,rate=1e-05",
    "lognormal:mu=-3,sigma=0.5",
    "pareto:scale=0.01,shape=2.5,loss=0.01",
    "normal:mean=0.2,std=0.05",
    "exp:rate=1e+20",
]


@pytest.mark.parametrize("spec", CANONICAL)
def test_canonical_spec_round_trips(spec):
    assert parse_delay(spec).spec == spec
    assert parse_delay(parse_delay(spec).spec) == parse_delay(spec)


@pytest.mark.parametrize(
    ("given", "canonical"),
    [("exponential:rate=0.5", "exp:rate=0.5"), (" EXP : rate = 0.50 ", "exp:rate=0.5"),
     ("shifted_exp:rate=2,shift=0.1", "shifted_exp:shift=0.1,rate=2"), ("exp:rate=1,loss=0", "exp:rate=1"),
     ("erlang:rate=3,k=2.0", "gamma:shape=2,rate=3"), ("uniform:high=2,low=1.0", "uniform:low=1,high=2")],
)
def test_aliases_order_and_spacing_canonicalise(given, canonical):
    assert parse_delay(given).spec == canonical


BAD = [
    ("", "unknown distribution ''; expected KIND:NAME=VALUE"),
    ("weibull:k=1", "unknown distribution 'weibull'; expected KIND:NAME=VALUE,... with KIND one of exp,"),
    ("exp", "delay 'exp': missing parameter 'rate'; expected exp:rate=R[,loss=P]"),
    ("exp:", "missing parameter 'rate'"),
    ("exp:rate=0", "delay 'exp:rate=0': rate: expected a number > 0, got 0"),
    ("exp:rate=-1", "rate: expected a number > 0, got -1"),
    ("exp:rate=nan", "rate: expected a finite number, got 'nan'"),
    ("exp:rate=inf", "rate: expected a finite number"),
    ("exp:rate=fast", "rate: expected a number, got 'fast'"),
    ("exp:rate=", "rate: expected a number, got ''"),
    ("exp:rat=0.5", "unknown parameter 'rat' for exp; expected exp:rate=R[,loss=P]"),
    ("exp:rate=1,rate=2", "parameter 'rate' given twice"),
    ("exp:rate", "'rate' is not NAME=VALUE"),
    ("exp:rate=1,,loss=0.1", "'' is not NAME=VALUE"),
    ("exp:rate=1,loss=1", "loss: expected a probability in [0, 1), got 1"),
    ("exp:rate=1,loss=-0.1", "loss: expected a probability in [0, 1)"),
    ("uniform:low=1,high=0.5", "high: expected a number > low (1), got 0.5"),
    ("uniform:low=-1,high=1", "low: expected a number >= 0"),
    ("const:value=-0.1", "value: expected a number >= 0"),
    ("shifted_exp:shift=0.1", "missing parameter 'rate'"),
    ("gamma:shape=0,rate=1", "shape: expected a number > 0"),
    ("erlang:k=1.5,rate=1", "k: expected a whole number >= 1, got 1.5"),
    ("erlang:shape=2,rate=1", "unknown parameter 'shape' for erlang; expected erlang:k=N,rate=R"),
    ("lognormal:mu=0,sigma=0", "sigma: expected a number > 0"),
    ("pareto:scale=0,shape=2", "scale: expected a number > 0"),
    ("normal:mean=0.2,std=-1", "std: expected a number > 0"),
    ("normal:mean=-10,std=1", "mean: too far below 0"),
    ("empirical:file=", "file: expected a path"),
    ("exp:rate=1\nloss=0.5", "delay 'exp:rate=1\\nloss=0.5': rate: expected a number"),
]


@pytest.mark.parametrize(("spec", "message"), BAD)
def test_bad_specs_give_one_line_naming_the_parameter(spec, message):
    with pytest.raises(InputError) as info:
        parse_delay(spec)
    text = str(info.value)
    assert "\n" not in text
    assert text.startswith("delay ")
    assert message in text, text


def test_unknown_kind_lists_every_known_kind():
    with pytest.raises(InputError) as info:
        parse_delay("weibull:k=1")
    for kind in KNOWN_KINDS:
        assert kind in str(info.value)


def test_non_string_spec():
    with pytest.raises(InputError, match="expected a spec string"):
        parse_delay(0.5)  # type: ignore[arg-type]


def _mutations():
    """Valid specs with characters replaced, inserted or deleted, and fields swapped."""
    alphabet = st.sampled_from([*"=,:;.-+e0123456789 \t\n\x00abcdefghijklmnopqrstuvwxyzEIN_", "nan", "inf"])
    base = st.sampled_from([*CANONICAL, "erlang:k=2,rate=3", "empirical:file=x.txt", "exponential:rate=2"])

    @st.composite
    def mutate(draw):
        s = draw(base)
        for _ in range(draw(st.integers(1, 4))):
            i = draw(st.integers(0, len(s)))
            op = draw(st.sampled_from(["ins", "del", "rep"]))
            c = draw(alphabet)
            if op == "ins":
                s = s[:i] + c + s[i:]
            elif op == "del":
                s = s[:i] + s[i + 1:]
            else:
                s = s[:i] + c + s[i + 1:]
        return s

    return mutate()


def _only_input_error(spec: str) -> None:
    try:
        dist = parse_delay(spec)
    except InputError as exc:
        assert "\n" not in str(exc) and str(exc).startswith("delay ")
        return
    # success: the result is a usable distribution whose canonical spec parses to itself
    assert parse_delay(dist.spec).spec == dist.spec
    assert 0 <= dist.loss < 1
    f = dist.cdf(np.array([0.0, 1.0, 1e6]))
    assert np.all((f >= 0) & (f <= 1)) and np.all(np.diff(f) >= 0)


@pytest.mark.slow  # hypothesis examples by the profile of tests/fuzzing.py (SDNLOOP_FUZZ)
@FUZZ
@given(st.text(max_size=60))
def test_fuzz_random_text_raises_only_input_error(spec):
    _only_input_error(spec)


@pytest.mark.slow  # hypothesis examples by the profile of tests/fuzzing.py (SDNLOOP_FUZZ)
@FUZZ
@given(_mutations())
def test_fuzz_mutated_specs_raise_only_input_error(spec):
    _only_input_error(spec)


@pytest.mark.slow  # hypothesis examples by the profile of tests/fuzzing.py (SDNLOOP_FUZZ)
@FUZZ
@given(st.sampled_from(["exp", "pareto", "normal", "uniform", "gamma", "lognormal", "shifted_exp", "erlang"]),
       st.lists(st.tuples(st.sampled_from(["rate", "scale", "shape", "mean", "std", "low", "high", "mu",
                                           "sigma", "shift", "k", "loss", "value"]),
                          st.floats(allow_nan=True, allow_infinity=True).map(repr)), max_size=4))
def test_fuzz_structured_specs_raise_only_input_error(kind, pairs):
    _only_input_error(f"{kind}:" + ",".join(f"{k}={v}" for k, v in pairs))


# --- dropout probability and helpers ---------------------------------------------------------


def test_dropout_probability_of_exponentials_is_exp_of_minus_rbar_t():
    """Appendix: p = prod_i (1 - F_i(dbar)) = e^{-rbar dbar} under H5."""
    rates = [0.5, 0.2, 1.3]
    dists = exponential_flows(rates)
    for t in (0.0, 0.5, 2.0, 7.0):
        assert dropout_probability(dists, t) == pytest.approx(math.exp(-sum(rates) * t), rel=1e-12)
    t = np.array([0.0, 1.0, 2.0])
    np.testing.assert_allclose(dropout_probability(dists, t), np.exp(-2.0 * t), rtol=1e-12)


def test_dropout_probability_matches_monte_carlo_of_the_first_arrival():
    """p = P(min_i delay_i > t), with losses, for mixed laws, inside a 99.9 % binomial interval."""
    dists = [parse_delay(s) for s in ("exp:rate=0.5,loss=0.1", "pareto:scale=0.5,shape=1.5",
                                      "normal:mean=1.5,std=0.8,loss=0.05")]
    rng = np.random.default_rng(11)
    n, t = 50000, 1.2
    first = np.min(np.stack([d.sample(rng, n) for d in dists]), axis=0)
    drops = int((first > t).sum())
    ci = stats.binomtest(drops, n).proportion_ci(confidence_level=0.999)
    assert ci.low <= dropout_probability(dists, t) <= ci.high


def test_dropout_probability_of_no_flows_is_one():
    assert dropout_probability([], 1.0) == 1.0


def test_exponential_flows_and_delay_lists():
    assert [d.spec for d in exponential_flows("0.5, 0.2")] == ["exp:rate=0.5", "exp:rate=0.2"]
    assert exponential_flows([1, 2])[1] == Exponential(rate=2.0)
    for bad, msg in [("0.5,0", "flow 2: expected a finite rate > 0, got 0"), ("", "expected positive rates"),
                     ("a", "flow 1: expected a number > 0, got 'a'"), ([float("nan")], "flow 1"),
                     ("0.5,,1", "flow 2")]:
        with pytest.raises(InputError, match=f"^rates: .*{msg}"):
            exponential_flows(bad)
    assert [d.spec for d in parse_delay_list("exp:rate=0.5;const:value=0.1")] == ["exp:rate=0.5",
                                                                                "const:value=0.1"]
    with pytest.raises(InputError, match="--delays: expected SPEC;SPEC"):
        parse_delay_list("exp:rate=1;")
    with pytest.raises(InputError, match="delay 'exp:rate=-1'"):
        parse_delay_list("exp:rate=1;exp:rate=-1")


# --- the paper's dropout formula by Monte Carlo (docs/paper-notes.md, "Delay models") ----------

PAPER_MC_CASES = [
    # (rates, d*h): the worked example (r1 = r2 = 0.5, d h = 2), and unequal rates
    ((0.5, 0.5), 2.0),
    ((0.3, 0.9), 1.0),
    ((0.2, 0.5, 1.1), 1.5),
]


def paper_dropout_monte_carlo(rates, dh, n=200_000, seed=2026):
    """Fraction of samples in which every flow's copy is later than d h, and its 99.9 % interval."""
    rng = np.random.default_rng(seed)
    first = np.min(np.stack([d.sample(rng, n) for d in exponential_flows(rates)]), axis=0)
    drops = int((first > dh).sum())
    ci = stats.binomtest(drops, n).proportion_ci(confidence_level=0.999)
    return drops / n, ci.low, ci.high


@pytest.mark.parametrize(("rates", "dh"), PAPER_MC_CASES)
def test_paper_dropout_formula_by_monte_carlo(rates, dh):
    """Appendix: p = prod (1 - F_i(dh)) = e^{-rbar dh}; the example's e^{-r1 m d h} only for equal rates."""
    _, lo, hi = paper_dropout_monte_carlo(rates, dh)
    p_product = dropout_probability(exponential_flows(rates), dh)
    assert p_product == pytest.approx(math.exp(-sum(rates) * dh), rel=1e-12)
    assert lo <= p_product <= hi
    example_form = math.exp(-rates[0] * len(rates) * dh)
    assert (lo <= example_form <= hi) == (len(set(rates)) == 1)


def test_a_rate_times_delay_beyond_the_doubles_is_a_certain_arrival_without_a_warning():
    d = parse_delay("exp:rate=1e300")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy's overflow RuntimeWarning would raise here
        assert d.cdf(np.array([1e10, 0.5, -1.0])).tolist() == [1.0, 1.0, 0.0]
        assert d.pdf(np.array([1e10]))[0] == 0.0
