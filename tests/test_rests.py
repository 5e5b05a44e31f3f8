"""The OCV read at the tests' opening rests (lpvjax.rests): known truth and a numpy oracle."""

import functools
import warnings

import jax.numpy as jnp
import numpy as np
import pytest

from lpvjax import synthetic as S
from lpvjax.data import make_test
from lpvjax.diagnose import _rest_check
from lpvjax.effects import EntropicOCV
from lpvjax.errors import LpvjaxError
from lpvjax.ocv import make_ocv_table
from lpvjax.rests import (
    REST_NOISE_SIGMAS,
    RestReading,
    leading_rests,
    longest_rest_s,
    rest_threshold_a,
    temperature_slopes,
)

TEMPS = (5.0, 25.0, 45.0)


@functools.cache
def _campaign(hidden: str | None):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return S.make_campaign(temperatures=TEMPS, validate_temperatures=TEMPS, dt_s=2.0, noise_std=1e-3,
                               effects=S.Effects.only(hidden) if hidden else S.Effects.only())


def _readings(hidden):
    c = _campaign(hidden)
    return leading_rests([t for t in c.tests if t.role in ("fit", "validate")], c.ocv)


def test_the_opening_rests_read_the_synthetic_cells_entropic_coefficient():
    truth = S.EntropicOCV()
    expected = 1e3 * np.interp(0.9, truth.soc_knots, truth.dudt_v_per_k)  # mV/K at the tests' initial SoC
    readings = _readings("ocv_temperature")
    assert len(readings) == 2 * len(TEMPS)  # every fit and validate test opens with a rest
    (g,) = temperature_slopes(readings)
    assert g.soc == pytest.approx(0.9)
    assert abs(g.slope_mv_per_k - expected) < max(3 * g.se_mv_per_k, 0.005), g.describe()
    assert abs(g.offset_mv) < 0.1 and g.significant  # the table is right at 25 degC


def test_a_constant_offset_is_no_temperature_slope():
    """Hysteresis moves the rested voltage by the same amount at every temperature: the table's
    error (c), not a slope."""
    (g,) = temperature_slopes(_readings("hysteresis"))
    assert abs(g.offset_mv) > 5.0 and not g.significant, g.describe()
    (g0,) = temperature_slopes(_readings(None))
    assert abs(g0.offset_mv) < 0.1 and not g0.significant, g0.describe()


def _r(t, z, off, se, name="x.csv"):
    return RestReading(source=name, temperature_c=t, soc=z, offset_mv=off, se_mv=se, rest_s=300.0, samples=150)


def test_the_slope_is_numpys_weighted_least_squares():
    rng = np.random.default_rng(3)
    t = np.array([-5.0, 0.0, 10.0, 25.0, 40.0])
    se = np.array([0.3, 0.2, 0.5, 0.1, 0.4])
    y = 1.5 - 0.2 * (t - 25.0) + se * rng.standard_normal(t.size)
    readings = [_r(a, 0.8 + 0.01 * k, b, s) for k, (a, b, s) in enumerate(zip(t, y, se))]
    (g,) = temperature_slopes(readings)
    (s_np, c_np), cov = np.polyfit(t - 25.0, y, 1, w=1.0 / se, cov="unscaled")
    chi2 = np.sum(((y - c_np - s_np * (t - 25.0)) / se) ** 2)
    assert g.slope_mv_per_k == pytest.approx(s_np, rel=1e-10)
    assert g.offset_mv == pytest.approx(c_np, rel=1e-10)
    assert g.se_mv_per_k == pytest.approx(np.sqrt(cov[0, 0] * max(chi2 / 3, 1.0)), rel=1e-8)


def test_readings_are_grouped_by_initial_soc_and_need_a_temperature_span():
    readings = [_r(5.0, 0.9, 1.0, 0.1), _r(45.0, 0.92, -1.0, 0.1),  # one group, 40 K
                _r(5.0, 0.5, 0.0, 0.1), _r(10.0, 0.52, 0.0, 0.1),  # 5 K: too narrow for a slope
                _r(25.0, 0.2, 0.0, 0.1)]  # alone
    (g,) = temperature_slopes(readings)
    assert g.soc == pytest.approx(0.91) and g.slope_mv_per_k == pytest.approx(-0.05)
    assert temperature_slopes([]) == ()


def _test(current, voltage, *, z0=0.9, t=25.0):
    n = len(current)
    return make_test(np.arange(n, dtype=float), np.asarray(current, float), np.asarray(voltage, float),
                     temperature_c=t, initial_soc=z0, capacity_ah=2.0, role="fit", source=f"t{t:g}.csv")


def test_only_an_opening_rest_long_enough_inside_the_table_is_read():
    ocv = make_ocv_table(np.linspace(0.0, 1.0, 11), 25.0, np.linspace(3.0, 3.5, 11))
    v0 = 3.0 + 0.5 * 0.9
    rest = _test([0.0] * 120 + [2.0] * 10, [v0 + 2e-3] * 130)
    (r,) = leading_rests([rest], ocv)
    assert r.offset_mv == pytest.approx(2.0) and r.samples == 60 and r.rest_s == 119.0
    assert leading_rests([_test([2.0] * 130, [v0] * 130)], ocv) == ()  # starts under load
    assert leading_rests([_test([0.0] * 30 + [2.0] * 100, [v0] * 130)], ocv) == ()  # 29 s: too short
    narrow = make_ocv_table(np.linspace(0.0, 0.8, 9), 25.0, np.linspace(3.0, 3.4, 9))
    assert leading_rests([rest], narrow) == ()  # SoC 0.9 beyond the table: nothing to read it against
    for bad in ({"min_rest_s": 0.0}, {"min_rest_s": float("nan")}, {"rest_c_rate": -1.0}):
        with pytest.raises(LpvjaxError, match="must be a positive"):
            leading_rests([rest], ocv, **bad)
    for bad, what in (({"soc_tolerance": 1.5}, "soc_tolerance = 1.5"), ({"min_span_k": 0.0}, "min_span_k = 0.0"),
                      ({"reference_c": float("inf")}, "reference_c = inf")):
        with pytest.raises(LpvjaxError, match=f"temperature_slopes: {what} must be"):
            temperature_slopes([r], **bad)


def test_the_longest_rest_of_the_tests():
    a = _test([0.0] * 30 + [2.0] * 10 + [0.0] * 120 + [1.0] * 5, [3.4] * 165)  # rests of 30 s and 120 s
    b = _test([0.0] * 50 + [-1.0] * 20 + [0.0] * 60, [3.4] * 130)  # 50 s, then 60 s to its end (the last held 0 s)
    assert longest_rest_s([a]) == 120.0 and longest_rest_s([b]) == 59.0 and longest_rest_s([a, b]) == 120.0
    assert longest_rest_s([_test([2.0] * 20, [3.4] * 20)]) == 0.0 and longest_rest_s([]) == 0.0
    assert longest_rest_s([a], rest_c_rate=2.0) == 165.0 - 1.0  # below 2C (4 A) is rest here: the whole test
    with pytest.raises(LpvjaxError, match="longest_rest_s: rest_c_rate = 0 must be a positive"):
        longest_rest_s([a], rest_c_rate=0)


def test_a_rest_is_found_under_current_noise_larger_than_the_rest_threshold():
    """A small cell's recorded current can be noisier than 0.01 C (here 5 mA on 0.17 Ah, as on the
    Ecker2015 DFN campaign); its rests are still rests.  Constant or varying low loads do not
    inflate the noise estimate."""
    rng = np.random.default_rng(5)
    q, sigma = 0.17, 5e-3
    current = np.r_[np.zeros(300), np.full(200, 0.25 * q), np.zeros(400), np.full(100, -0.5 * q)]
    noisy = current + sigma * rng.standard_normal(current.size)
    n = current.size
    ocv = make_ocv_table(np.linspace(0.0, 1.0, 11), 25.0, np.linspace(3.0, 3.5, 11))
    test = make_test(np.arange(n, dtype=float), noisy, np.full(n, 3.45 + 1e-3), temperature_c=25.0,
                     initial_soc=0.9, capacity_ah=q, role="fit", source="small.csv")
    thr = rest_threshold_a(test)
    assert 0.9 * REST_NOISE_SIGMAS * sigma < thr < 1.1 * REST_NOISE_SIGMAS * sigma < 0.25 * q
    (r,) = leading_rests([test], ocv)
    assert r.rest_s == 299.0 and r.offset_mv == pytest.approx(1.0, abs=0.1)  # SoC counts the noise too
    assert longest_rest_s([test]) == pytest.approx(400.0, abs=1.0)
    # the threshold by C-rate alone (0.01 C = 1.7 mA) would have found no rest here
    assert np.argmax(np.abs(noisy) >= 0.01 * q) < 60
    # a quiet recording keeps the C-rate threshold; so do a constant C/30 load and a varying load
    quiet = make_test(np.arange(n, dtype=float), current, np.full(n, 3.4), temperature_c=25.0, initial_soc=0.9,
                      capacity_ah=q, role="fit", source="quiet.csv")
    assert rest_threshold_a(quiet) == 0.01 * q
    small = 1e-5 * rng.standard_normal(2000)
    for load in (np.full(2000, q / 30.0) + small, 0.08 * q * np.abs(np.sin(np.arange(2000) / 3.0)) + small):
        t_load = make_test(np.arange(2000, dtype=float), load, np.full(2000, 3.4), temperature_c=25.0,
                           initial_soc=0.9, capacity_ah=q, role="fit", source="load.csv")
        assert rest_threshold_a(t_load) < 0.01 * q * 1.01
    for bad in (0.0, -0.01, float("nan")):
        with pytest.raises(LpvjaxError, match="rest_threshold_a: rest_c_rate = .* must be a positive C-rate"):
            rest_threshold_a(test, bad)


def test_an_entropic_term_is_measured_or_refuted_by_the_rests():
    knots = np.array([0.2, 0.5, 0.8])
    slope = temperature_slopes([_r(5.0, 0.9, 4.0, 0.1), _r(45.0, 0.9, -4.0, 0.1)])  # -0.2 mV/K at SoC 0.9
    agree = EntropicOCV(jnp.asarray([0.0, 0.0, -0.19, -0.21]))  # -0.20 mV/K at SoC 0.9
    measured, refuted, text = _rest_check(agree, knots, slope)
    assert measured and refuted is None and "the fitted term -0.200 mV/K" in text
    wrong = EntropicOCV(jnp.asarray([0.0, 0.0, 0.3, 0.3]))
    measured, refuted, _ = _rest_check(wrong, knots, slope)
    assert not measured and "opening rests give the OCV a temperature slope of -0.200" in refuted
    flat = temperature_slopes([_r(5.0, 0.9, 0.0, 0.1), _r(45.0, 0.9, 0.0, 0.1)])  # no slope at rest
    measured, refuted, _ = _rest_check(agree, knots, flat)
    assert not measured and refuted is not None  # a -0.2 mV/K term where the rests show none
    assert _rest_check(EntropicOCV(jnp.zeros(4)), knots, flat)[:2] == (False, None)  # agrees, shows nothing
    assert _rest_check(agree, knots, ()) == (False, None, None)


def test_fit_warns_with_the_slope_the_opening_rests_measure():
    from lpvjax.errors import DataWarning
    from lpvjax.pipeline import _check_ocv_temperatures

    for hidden, expect in (("ocv_temperature", True), (None, False)):
        c = _campaign(hidden)
        fit = c.select(role="fit")
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            _check_ocv_temperatures(c.ocv, sorted({t.temperature_c for t in fit}), c, fit)
        text = " ".join(str(w.message) for w in seen if issubclass(w.category, DataWarning))
        assert ("opening rests read the OCV against the table with a temperature slope (OCV - table): SoC 0.90: "
                "+0.10" in text) == expect, text


def test_a_rest_that_still_relaxes_is_read_but_not_used_for_a_slope():
    ocv = make_ocv_table(np.linspace(0.0, 1.0, 11), 25.0, np.linspace(3.0, 3.5, 11))
    v0 = 3.0 + 0.5 * 0.9
    t = np.arange(300.0)
    rng = np.random.default_rng(5)
    relaxing = v0 - 20e-3 * np.exp(-t / 150.0)  # right after a discharge: 4 mV still to go at the end
    noisy = v0 + 1e-3 * rng.standard_normal(300)  # relaxed, with 1 mV of noise
    hot, cold = (_test([0.0] * 300 + [2.0] * 10, np.append(v, [v0] * 10), t=temp)
                 for v, temp in ((relaxing, 45.0), (noisy, 5.0)))
    r_hot, r_cold = leading_rests([hot, cold], ocv)
    assert not r_hot.relaxed and r_hot.drift_mv > 4.0
    assert r_cold.relaxed and abs(r_cold.drift_mv) < 1.0
    assert temperature_slopes([r_hot, r_cold]) == ()  # one relaxed temperature: no slope
