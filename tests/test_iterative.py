"""Iterative (Picard) subspace step: A scheduled on current direction (paper section 3.1)."""

import numpy as np
import pytest

from lpvjax import iterative
from lpvjax.data import make_test
from lpvjax.errors import LpvjaxError
from lpvjax.iterative import identify_iterative
from lpvjax.ocv import make_ocv_table
from lpvjax.synthetic import step_profile

OCV = make_ocv_table(np.linspace(0, 1, 11), 25.0, 3.2 + 0.3 * np.linspace(0, 1, 11))
LAM_C, LAM_D = np.exp(-1 / 10.0), np.exp(-1 / 25.0)


@pytest.fixture(scope="module")
def direction_test():
    """One RC branch whose time constant is 10 s on charge and 25 s on discharge."""
    rng = np.random.default_rng(0)
    t, i = step_profile(2.3, seed=1)
    x, y = 0.0, np.zeros(len(t))
    for k in range(len(t)):
        y[k] = -x - 0.01 * i[k]
        lam = LAM_D if i[k] > 0 else LAM_C
        x = lam * x + 0.01 * (1 - lam) * i[k]
    z = 0.9 - np.concatenate([[0], np.cumsum(i[:-1])]) / (3600 * 2.3)
    v = np.asarray(OCV(z, 25.0)) + y + 1e-4 * rng.standard_normal(len(t))
    return make_test(t, i, v, temperature_c=25.0, initial_soc=0.9, capacity_ah=2.3)


def test_recovers_direction_dependent_pole(direction_test):
    res = identify_iterative([direction_test], OCV, [0.5], order=1, schedule=("direction",), relaxation=0.5)
    assert res.status == "converged", res.message
    assert res.model.A(np.array([0.0]))[0, 0] == pytest.approx(LAM_C, abs=1e-3)
    assert res.model.A(np.array([1.0]))[0, 0] == pytest.approx(LAM_D, abs=1e-3)
    # the LTI start cannot fit both poles; the iteration brings the error to the noise (0.1 mV)
    assert res.rms_mv[0] > 1.0 and res.rms_mv[-1] < 0.12


def test_plain_picard_oscillation_is_reported(direction_test):
    res = identify_iterative([direction_test], OCV, [0.5], order=1, relaxation=1.0, max_iterations=12)
    assert res.status == "oscillating" and "oscillates" in res.message
    # the error history goes up and down (measured: 1.56, 2.19, 1.11, 1.94, 1.19 mV), and the
    # best iterate, which is returned, is well below the LTI start
    assert np.any(np.diff(res.rms_mv) > 0) and np.any(np.diff(res.rms_mv) < 0)
    assert res.rms_mv.min() < 0.8 * res.rms_mv[0]


def test_unstable_iterate_is_rejected(direction_test, monkeypatch):
    real = iterative.subspace.identify

    def unstable(inputs, outputs, **kw):
        out = real(inputs, outputs, **kw)
        m = inputs[0].shape[1] - 1  # the last input is p * x_hat: make A(p=1) = A0 + 0.2 > 1
        B = np.asarray(out.B).copy()
        B[:, m:] = -0.2 / np.asarray(out.C)[0, 0]  # in standard form (C = -1) this is A_1 = 0.2
        return type(out)(**{**{f: getattr(out, f) for f in out.__dataclass_fields__}, "B": B})

    monkeypatch.setattr(iterative.subspace, "identify", unstable)
    res = identify_iterative([direction_test], OCV, [0.5], order=1, max_iterations=5)
    assert res.status == "unstable" and "spectral radius" in res.message
    assert res.rms_mv.size == 1  # only the starting model was accepted
    np.testing.assert_array_equal(res.model.A_p, 0.0)


def test_bad_arguments(direction_test):
    with pytest.raises(LpvjaxError, match="unknown scheduling variable 'current'"):
        identify_iterative([direction_test], OCV, [0.5], order=1, schedule=("current",))
    with pytest.raises(LpvjaxError, match="relaxation"):
        identify_iterative([direction_test], OCV, [0.5], order=1, relaxation=0.0)
    with pytest.raises(LpvjaxError, match="two or more temperatures"):
        identify_iterative([direction_test], OCV, [0.5], order=1, schedule=("temperature",))
