"""Campaign-level steps: default knots, common order, validation scores."""

import warnings

import equinox as eqx
import numpy as np
import pytest

from lpvjax.data import make_test
from lpvjax.errors import DataWarning, LpvjaxError
from lpvjax.ocv import OCVTable
from lpvjax.pipeline import c_rate_reach, check_current_reach, default_knots, fit_campaign, validate_campaign
from lpvjax.synthetic import make_campaign


def _test(z_hi_charge):
    """Discharge 0.95 -> 0.15; charging only while SoC < z_hi_charge."""
    n = 20000
    t = np.arange(float(n))
    rng = np.random.default_rng(0)
    mean, z, blocks = 0.6 * 3600 * 2.0 / n, 0.95, []
    for _ in range(n // 20):
        amp = mean + rng.uniform(-1.5, 1.5)
        if z > z_hi_charge:
            amp = abs(amp)  # no charging up here
        elif z < 0.15:
            amp = -abs(amp)  # stay above 10 % SoC
        blocks.append(amp)
        z -= 20 * amp / 7200
    i = np.repeat(blocks, 20)
    return make_test(t, i, np.full(n, 3.3) - 0.01 * i, temperature_c=25.0, initial_soc=0.95, capacity_ah=2.0)


def test_default_knots_follow_both_directions():
    from lpvjax.data import soc

    full = default_knots([_test(1.0)])
    t = _test(0.62)
    z, i = soc(t), t.current_a
    knots = default_knots([t])
    hi = min(z[i > 0].max(), z[i < 0].max())
    lo = max(z[i > 0].min(), z[i < 0].min())
    assert hi < 0.63 and knots.max() < hi - 0.02 and full.max() > 0.8  # charging stops at 0.62
    assert np.sum(knots <= lo) <= 1 and np.all(np.isin(np.round(knots, 6), np.round(np.arange(1, 10) / 10, 6)))
    assert knots.size >= 4


def test_default_knots_need_both_directions():
    t = make_test(np.arange(100.0), np.ones(100), np.full(100, 3.3), temperature_c=25.0, initial_soc=0.9, capacity_ah=2.0)
    with pytest.raises(LpvjaxError, match="never charge"):
        default_knots([t])


def test_fit_campaign_common_order_and_validation():
    c = make_campaign(temperatures=(15.0, 35.0), seed=5)
    fit = fit_campaign(c, order=None, max_order=4)
    # the cell has two RC branches (15 s and 120 s at 25 degC): the singular values find both
    assert fit.order == 2 and len(fit.order_votes) == 2
    assert all(r.model.order == fit.order for r in fit.isothermal)
    scores = validate_campaign(fit.model, c)
    assert [s.file for s in scores] == ["step_15C.csv", "step_35C.csv", "pulse_15C.csv", "pulse_35C.csv"]
    # its own model class: every test, fit or held out, at the 1 mV noise floor
    assert all(0.8 < s.rms_mv < 1.3 and s.rms_mv_soc_5_95 <= s.rms_mv * 1.5 for s in scores), scores
    no_fit = eqx.tree_at(lambda x: x.tests, c, c.select(role="validate"))
    with pytest.raises(LpvjaxError, match="no dataset with role 'fit'"):
        fit_campaign(no_fit)


def test_an_ocv_table_of_one_temperature_far_from_the_fit_tests_is_a_warning_that_names_the_check():
    c = make_campaign(temperatures=(15.0, 35.0), seed=5)
    quick = dict(order=2, kinetics=False, knot_search=False)
    with warnings.catch_warnings():  # the OCV at both temperatures: no such warning
        warnings.simplefilter("error", DataWarning)
        fit_campaign(c, **quick)
    one = OCVTable(c.ocv.soc, np.array([25.0]), np.asarray(c.ocv.ocv_v).mean(axis=0, keepdims=True))
    with pytest.warns(DataWarning, match=r"one temperature \(25 degC\).*15, 35 degC.*--candidates ocv_temperature"):
        fit_campaign(eqx.tree_at(lambda x: x.ocv, c, one), **quick)
    near = OCVTable(c.ocv.soc, np.array([19.0]), np.asarray(c.ocv.ocv_v)[:1])
    with pytest.warns(DataWarning, match=r"at 35 degC lie more than 5 K"):  # 15 degC is within 5 K of 19 degC
        fit_campaign(eqx.tree_at(lambda x: x.ocv, c, near), **quick)


def test_held_out_tests_beyond_the_fit_tests_c_rates_are_named():
    c = make_campaign(temperatures=(15.0, 35.0), seed=5)
    reach = c_rate_reach(c.select(role="fit"))
    assert set(reach) == {"15", "35"}
    for d in reach.values():  # the synthetic steps: up to 2 C on discharge, 1.5 C on charge
        assert 1.8 < d["discharge"] <= 2.0 and 1.4 < d["charge"] <= 1.5
    assert check_current_reach(c.select(role="fit"), reach) == ()  # the fit tests themselves: nothing
    fit = fit_campaign(c, order=2, kinetics=False, knot_search=False)
    with pytest.warns(DataWarning, match=r"2 test\(s\) reach C-rates beyond.*pulse_15C.csv \(15 degC\): "
                                         r"discharge 4\.5 C against 2 C, charge 4 C against 1\.5 C; pulse_35C"):
        scores = validate_campaign(fit.model, c)
    assert len(scores) == 4
    # the model file's record of its fit tests stands in for the campaign's own
    wide = {k: {"charge": 5.0, "discharge": 5.0} for k in reach}
    with warnings.catch_warnings():
        warnings.simplefilter("error", DataWarning)
        validate_campaign(fit.model, c, fit_reach=wide)
    # a temperature without fit tests is judged against the largest rates of any
    with pytest.warns(DataWarning, match="pulse_15C.csv"):
        lines = check_current_reach([eqx.tree_at(lambda t: t.temperature_c, c.select(role="validate")[0], 25.0)],
                                    reach)
    assert len(lines) == 1 and lines[0].startswith("pulse_15C.csv (25 degC): discharge 4.5 C against 2 C")


def test_identify_options_equal_keywords():
    from lpvjax.isothermal import IdentifyOptions

    c = make_campaign(temperatures=(15.0, 35.0), seed=5)
    by_kw = fit_campaign(c, order=2, block_rows=20)
    by_opt = fit_campaign(c, options=IdentifyOptions(order=2, block_rows=20))
    assert np.array_equal(np.asarray(by_kw.model.r0_coef), np.asarray(by_opt.model.r0_coef))
    # a keyword overrides a field of the options; a misspelt one is refused
    over = fit_campaign(c, options=IdentifyOptions(order=1, block_rows=20), order=2)
    assert over.order == 2
    with pytest.raises(TypeError, match="blockrows"):
        fit_campaign(c, blockrows=20)


def test_common_order_borrows_time_constants_where_one_temperature_has_no_rc_reading(monkeypatch):
    """One temperature whose order-2 modes come out complex keeps order 2 with borrowed time constants."""
    from lpvjax import pipeline
    from lpvjax.errors import OrderError

    real = pipeline.identify_isothermal

    def injected(tests, ocv, knots, *, options):
        if tests[0].temperature_c == 25.0 and options.time_constants_s is None:
            if options.order is None:  # its own vote: order 1
                return real(tests, ocv, knots, options=options.with_(order=1))
            raise OrderError(f"order {options.order}: complex eigenvalues (injected)", "complex eigenvalues (injected)")
        return real(tests, ocv, knots, options=options)

    monkeypatch.setattr(pipeline, "identify_isothermal", injected)
    c = make_campaign(temperatures=(5.0, 25.0, 45.0), seed=3)
    fit = fit_campaign(c, kinetics=False)
    assert fit.order == 2 and dict(fit.order_votes) == {5.0: 2, 25.0: 1, 45.0: 2}
    assert len(fit.borrowed) == 1 and fit.borrowed[0].startswith("25 degC: order 2 has no RC reading here "
                                                                  "(complex eigenvalues (injected))")
    assert "from 5 and 45 degC" in fit.borrowed[0]
    r25 = {r.model.temperature_c: r for r in fit.isothermal}[25.0]
    taus = np.sort(-r25.model.dt_s / np.log(np.real(r25.model.eigenvalues)))
    # the truth at 25 degC: 15 s and 120 s; refined from the 5 and 45 degC models' interpolation
    assert np.allclose(taus, [15.0, 120.0], rtol=0.15), taus
    assert float(r25.rms_mv.max()) < 1.3  # the 1 mV noise floor, like the temperatures fitted on their own
    assert any("given (order 2); refined on the data" in n for n in r25.model.notes)


def test_order_lowered_when_most_temperatures_have_no_rc_reading(monkeypatch):
    from lpvjax import pipeline

    # every temperature votes order 2, which has an RC reading only at 5 degC (at two of three not):
    # the whole campaign goes to order 1, and nothing is borrowed
    monkeypatch.setattr(pipeline, "_is_rc", lambda m: m.temperature_c == 5.0 or m.order == 1)
    fit = fit_campaign(make_campaign(temperatures=(5.0, 25.0, 45.0), seed=3), kinetics=False)
    assert dict(fit.order_votes) == {5.0: 2, 25.0: 2, 45.0: 2}
    assert fit.order == 1 and fit.borrowed == ()
    assert all(r.model.order == 1 for r in fit.isothermal)


def test_given_time_constants_are_refined_to_the_truth_and_checked():
    from lpvjax.isothermal import identify_isothermal
    from lpvjax.pipeline import campaign_ocv

    c = make_campaign(temperatures=(25.0,), seed=2)
    tests = c.select(role="fit")
    knots = default_knots(tests)
    # the truth at 25 degC is 15 s and 120 s; start a factor of about two off each way
    r = identify_isothermal(tests, campaign_ocv(c), knots, time_constants_s=(35.0, 60.0))
    taus = np.sort(-r.model.dt_s / np.log(np.real(r.model.eigenvalues)))
    assert r.model.order == 2 and np.allclose(taus, [15.0, 120.0], rtol=0.1), taus
    assert float(r.rms_mv.max()) < 1.3
    for bad in [(), (10.0, -1.0), (np.nan,)]:
        with pytest.raises(LpvjaxError, match="time_constants_s"):
            identify_isothermal(tests, campaign_ocv(c), knots, time_constants_s=bad)
    with pytest.raises(LpvjaxError, match="needs physical=True"):
        identify_isothermal(tests, campaign_ocv(c), knots, time_constants_s=(15.0,), physical=False)
