"""A plant whose sampled matrix e^(A h) overflows is refused when its scenario is read, as one
InputError naming A and h, and without the overflow warnings numpy and scipy print on the way."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from helpers import paper_scenario

from sdnloop.errors import InputError
from sdnloop.matrices import quiet_float_errors
from sdnloop.scenario import scenario_from_dict


def _plant(A, h: float = 1.0) -> dict:
    """The paper's example with plant ``A`` (B ones, x0 zeros, Q and R their identity defaults)."""
    n = len(A)
    raw = paper_scenario(A=A, h=h, x0=[0.0] * n, B=[[1.0]] * n)
    raw.pop("Q", None)
    raw.pop("R", None)
    return raw


@pytest.mark.parametrize(("A", "h"), [([[1000.0]], 1.0), ([[1e300]], 1.0), ([[10.0]], 100.0),
                                      ([[1e10, 0.0], [0.0, 1.0]], 1.0)])
def test_an_overflowing_plant_is_one_input_error_and_no_warning(A, h):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a RuntimeWarning on the way would raise here instead
        with pytest.raises(InputError, match=r"A, h: e\^\(A h\) overflows for h = "):
            scenario_from_dict(_plant(A, h))


@pytest.mark.parametrize("B", [[[1.7e308]], [[0.0, 3.113650010366332e+291, 6.907850651752308e+37]]])
def test_a_finite_e_ah_with_an_overflowing_b_h_names_b_not_a(B):
    """A slow plant with a huge input matrix: ``A_h`` is finite, ``B_h = int e^(A s) B ds`` is not
    (or its matrix exponential's scaling and squaring overflows: the second B, found by a fuzz run)."""
    raw = {**_plant([[0.25]]), "B": B}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(InputError, match=r"B, h: B_h = int_0\^h e\^\(A s\) B ds overflows for h = 1 ") \
                as info:
            scenario_from_dict(raw)
    assert "\n" not in str(info.value) and "A, h" not in str(info.value)


@pytest.mark.parametrize("A", [[[-1000.0]], [[0.0, 1000.0], [-1000.0, 0.0]], [[300.0]]])
def test_a_large_but_sampleable_plant_is_still_accepted(A):
    """Only an overflow is refused: a fast stable mode (e^(A h) underflows to 0), a fast rotation and
    an unstable mode whose e^(A h) is finite are ordinary plants."""
    sc = scenario_from_dict(_plant(A))
    assert sc.n == len(A)


def test_quiet_float_errors_is_narrow():
    with quiet_float_errors():
        assert np.isinf(np.exp(np.array([1000.0]))[0])  # silent inside
    with warnings.catch_warnings(), pytest.raises(RuntimeWarning):
        warnings.simplefilter("error")
        np.exp(np.array([1000.0]))  # and numpy's own settings again after it


@pytest.mark.parametrize("a", [300.0, 700.0])
def test_a_huge_but_finite_sampled_plant_is_judged_unstabilizable_without_warnings(a):
    """e^(300) is finite, its square is not: p_max and the Riccati recursion overflow on the way to
    their answer (none, no gain), which must come alone, not after an OverflowError or numpy's
    warnings."""
    from controller.design.pmax.limit import p_max
    from controller.design.riccati import NotStabilizable, solve_dare
    from sdnloop.discretize import discretize

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        A_h, B_h = discretize(np.array([[a]]), np.array([[1.0]]), 1.0)
        result = p_max(A_h, B_h, 1)
        assert result.p_max == 0.0 and "B_h = 0" not in result.note
        with pytest.raises(NotStabilizable, match="unbounded"):
            solve_dare(A_h, B_h, p=0.5, d=1)
