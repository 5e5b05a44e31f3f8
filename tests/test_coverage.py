"""SoC coverage that shrinks with temperature: per-temperature knots, tied below the data."""

import re

import numpy as np
import pytest

import equinox as eqx
from lpvjax.coverage import expand_knots, identifiable_knots
from lpvjax.data import make_test, soc
from lpvjax.errors import LpvjaxError
from lpvjax.pipeline import default_knots, fit_campaign, validate_campaign
from lpvjax.synthetic import a123_like_params, make_campaign, true_parameters

TEMPS = (5.0, 25.0)


def _cut_below(test, z_stop):
    """The test up to the first sample whose SoC falls below ``z_stop`` (a cycler's early cut-off)."""
    k = int(np.argmax(soc(test) < z_stop))
    return make_test(test.time_s[:k], test.current_a[:k], test.voltage_v[:k], temperature_c=test.temperature_c,
                     initial_soc=test.initial_soc, capacity_ah=test.capacity_ah,
                     coulombic_efficiency=test.coulombic_efficiency, role=test.role, source=test.source)


@pytest.fixture(scope="module")
def cold_stops_early():
    c = make_campaign(temperatures=TEMPS, seed=11, validate_temperatures=())
    tests = tuple(_cut_below(t, 0.5) if t.temperature_c == 5.0 else t for t in c.tests)
    return eqx.tree_at(lambda x: x.tests, c, tests)


def test_identifiable_knots():
    knots = np.round(np.arange(0.1, 0.95, 0.1), 10)
    assert identifiable_knots(knots, (0.49, 0.95)).tolist() == [0.4, 0.5, 0.6, 0.7, 0.8, 0.9]
    assert identifiable_knots(knots, (0.05, 0.85)).tolist() == [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8]
    assert identifiable_knots(knots, (0.95, 0.99)).tolist() == [0.9]


def test_cold_temperature_with_half_the_soc_range(cold_stops_early):
    c = cold_stops_early
    knots = default_knots(c.select(role="fit"))
    assert knots.tolist() == [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8]  # from 25 degC; 5 degC alone gives 0.4-0.8
    fit = fit_campaign(c, order=2)
    cov = {x.temperature_c: x for x in fit.coverage}
    assert cov[25.0].dropped == () and cov[25.0].tied_to_c is None
    cold = cov[5.0]
    lo = cold.knots[0]  # the highest knot at or below the lowest SoC both directions reached
    assert lo in (0.4, 0.5) and lo <= cold.soc_range[0] < lo + 0.1 and cold.soc_range[0] > 0.45
    assert cold.knots == tuple(k for k in knots if k >= lo) and cold.dropped == tuple(k for k in knots if k < lo)
    assert cold.tied_to_c == 25.0 and cold.tied_nodes == cold.dropped
    assert f"knots {', '.join(f'{k:g}' for k in cold.dropped)} are not identified" in cold.describe()
    # both temperatures fit their own data at the 1 mV noise floor
    scores = validate_campaign(fit.model, c, roles=("fit",))
    assert all(s.rms_mv < 1.5 for s in scores), scores
    # below its data the cold temperature's R0 takes 25 degC's SoC shape: the synthetic cell's
    # shape is the same at every temperature, so the tie recovers the truth there
    params = a123_like_params(TEMPS)
    z = np.array([0.15, 0.25, 0.45, 0.7])
    truth = true_parameters(params, 5.0, z)
    r0, _, _ = fit.model.resistances(z, 5.0, 1)
    assert np.allclose(np.asarray(r0), truth.r0_discharge_ohm, rtol=0.08), (np.asarray(r0), truth.r0_discharge_ohm)
    # no resistance is negative anywhere, so Arrhenius interpolation holds
    assert fit.model.interpolation == "arrhenius"


def test_expand_knots_keeps_the_function(cold_stops_early):
    fit = fit_campaign(cold_stops_early, order=2, soc_knots=[0.3, 0.6])
    m = fit.isothermal[1].model  # 25 degC, all knots used
    wide = expand_knots(m, np.array([0.2, 0.3, 0.45, 0.6, 0.8]))
    from lpvjax.scheduling import spline_design

    z = np.linspace(0.0, 1.0, 41)
    for d in range(2):
        s1, w1 = 3, 6
        narrow = spline_design(z, np.array([0.3, 0.6])) @ np.asarray(m.D[0, d * s1 : (d + 1) * s1])
        wider = spline_design(z, wide.knots) @ np.asarray(wide.D[0, d * w1 : (d + 1) * w1])
        assert np.allclose(narrow, wider)
    with pytest.raises(LpvjaxError, match="not a subset"):
        expand_knots(m, np.array([0.2, 0.6]))


def test_check_excitation_names_the_knots_of_collinear_channels():
    """Two knots with almost no samples between them: their hinge channels differ by a constant
    times the base channel nearly everywhere, and the error carries both knots."""
    from lpvjax.errors import ExcitationError
    from lpvjax.scheduling import check_excitation, scheduling_input

    rng = np.random.default_rng(3)
    n = 6000
    i = np.repeat(rng.choice([-2.0, -1.0, 1.0, 2.0, 0.0], n // 20), 20)
    z = np.linspace(0.9, 0.53, n)
    z[-3:] = [0.515, 0.51, 0.505]  # three samples between the knots 0.5 and 0.52
    knots = np.array([0.3, 0.5, 0.52, 0.7])
    with pytest.raises(ExcitationError, match="collinear") as err:
        check_excitation(np.asarray(scheduling_input(i, z, knots)), 10, knots=knots, current_a=i, z=z)
    assert {0.5, 0.52} <= set(err.value.knots) <= set(knots.tolist())


def test_a_knot_the_data_cannot_tell_apart_is_dropped_at_that_temperature(cold_stops_early, monkeypatch):
    """The excitation check at 5 degC blames knots 0.5 and 0.55 (as on DFN data whose tests end just
    past a knot): 5 degC is identified without the one inside its data, 25 degC keeps every knot,
    and the coverage line says so."""
    import lpvjax.pipeline as P
    from lpvjax.errors import ExcitationError

    real = P.identify_isothermal

    def picky(tests, ocv, knots, *, options=None, **kw):
        if tests[0].temperature_c == 5.0 and np.any(np.isclose(knots, 0.55)):
            raise ExcitationError("channels L(0.5)*u_d, L(0.55)*u_d are nearly collinear", knots=(0.5, 0.55))
        return real(tests, ocv, knots, options=options, **kw)

    monkeypatch.setattr(P, "identify_isothermal", picky)
    knots = [0.3, 0.5, 0.55, 0.7, 0.8]
    fit = fit_campaign(cold_stops_early, order=2, soc_knots=knots, kinetics=False)
    cov = {x.temperature_c: x for x in fit.coverage}
    assert cov[25.0].dropped == () and cov[25.0].collinear == ()
    cold = cov[5.0]
    assert 0.55 in cold.dropped and cold.collinear == (0.55,) and 0.55 not in cold.knots
    assert "too few samples near knot 0.55" in cold.describe()
    assert fit.model.knots.tolist() == knots  # the campaign keeps its knots
    scores = validate_campaign(fit.model, cold_stops_early, roles=("fit",))
    assert all(s.rms_mv < 1.5 for s in scores), scores

    def hopeless(tests, ocv, knots, *, options=None, **kw):
        raise ExcitationError("the current never changes", knots=())

    monkeypatch.setattr(P, "identify_isothermal", hopeless)
    with pytest.raises(ExcitationError, match="never changes"):  # no knot to blame: the error stands
        fit_campaign(cold_stops_early, order=2, soc_knots=knots, kinetics=False)


def test_branches_below_the_data_follow_the_donors_branch_sum():
    """A donor whose first branch is held near its floor at the edge node (the split between branches
    is the uncertain part of a fit) must not multiply the borrowed branch values: the branches take
    the shape of the donor's branch sum, R0 the donor's R0."""
    from lpvjax.coverage import _node_values, _with_node_values, tie_uncovered
    from lpvjax.isothermal import IsothermalModel

    knots = np.array([0.2, 0.3, 0.5])
    lam = np.exp(-1.0 / np.array([20.0, 200.0]))

    def model(temp, r0_nodes, rk_nodes):
        blank = IsothermalModel(temp, 1.0, knots, np.diag(lam), np.zeros((2, 8)), -np.ones((1, 2)), np.zeros((1, 8)),
                                "diagonal", np.ones(3))
        r0 = np.tile(np.asarray(r0_nodes, float), (2, 1))
        rk = np.stack([np.tile(np.asarray(r, float), (2, 1)) for r in rk_nodes])
        return _with_node_values(blank, r0, rk)

    # nodes 0.2, 0.3, 0.5, 1.0; the donor (5 degC) has data down to 0.2, the cold one (-5 degC) from 0.3
    donor = model(5.0, [0.08, 0.06, 0.05, 0.05], [[0.03, 1e-4, 0.01, 0.01], [0.01, 0.04, 0.02, 0.02]])
    cold = model(-5.0, [0.2, 0.15, 0.12, 0.12], [[0.02, 0.02, 0.02, 0.02], [0.05, 0.05, 0.04, 0.04]])
    out, info = tie_uncovered([cold, donor], [knots[1:], knots])
    assert info[0] == (5.0, (0.2,)) and info[1] == (None, ())
    r0, rk = _node_values(out[0])
    assert np.allclose(r0[:, 0], 0.15 * 0.08 / 0.06)  # R0 follows the donor's R0
    ratio = (0.03 + 0.01) / (1e-4 + 0.04)  # the donor's branch sum, node 0.2 over node 0.3
    assert np.allclose(rk[:, :, 0], np.array([[0.02], [0.05]]) * ratio)
    assert np.allclose(rk[:, :, 1:], _node_values(cold)[1][:, :, 1:])  # at and above the data: unchanged


def test_a_borrowed_shape_that_fits_the_temperatures_own_samples_worse_is_undone():
    """A temperature identified on knots 0.5-0.8 whose tests reach SoC 0.1: its own fit extends the
    resistances at SoC 0.5 as constants below, fitted to its samples there.  A borrowed shape that
    changes nothing on them is kept; the shape of a model fitted on knots down to 0.2, and the same
    made 4 x steeper, fit those samples worse than the constants fitted to them (by more than
    TIE_TOLERANCE) and are undone, with both figures in the coverage line.  (Where a temperature has
    no samples below its lowest knot the tie costs nothing and stays: test_cold_temperature_with_half_the_soc_range.)"""
    from lpvjax.coverage import Coverage, tie_uncovered
    from lpvjax.isothermal import prepare
    from lpvjax.pipeline import TIE_TOLERANCE, _ties_that_fit, campaign_ocv

    c = make_campaign(temperatures=(25.0,), seed=12, validate_temperatures=())
    own_knots, wide_knots = np.array([0.5, 0.6, 0.7, 0.8]), np.array([0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8])
    narrow = fit_campaign(c, order=2, soc_knots=own_knots.tolist(), kinetics=False, knot_search=False).isothermal[0]
    wide = fit_campaign(c, order=2, soc_knots=wide_knots.tolist(), kinetics=False, knot_search=False).isothermal[0].model
    data = {25.0: [prepare(t, campaign_ocv(c), own_knots, narrow.model.dt_s) for t in c.select(role="fit")]}
    cov = Coverage(25.0, (0.1, 0.9), tuple(own_knots), (0.2, 0.3, 0.4), 25.0, (0.2, 0.3, 0.4))
    flat = expand_knots(narrow.model, wide_knots)

    def check(donor):
        [tied, _], _ = tie_uncovered([flat, donor], [own_knots, wide_knots])
        r = eqx.tree_at(lambda x: x.model, narrow, tied)

        (out,), (out_cov,) = _ties_that_fit([r], [cov], [flat], data.__getitem__, None)
        return tied, out, out_cov

    tied, out, out_cov = check(flat)  # the donor's own shape is flat below 0.5: the tie changes nothing
    assert out_cov == cov and np.allclose(out.model.D, tied.D)
    r0, rk = wide.resistance_coefficients()
    for donor in (wide, wide.with_resistance_coefficients(r0 * np.array([4.0, 4.0, 4.0, 1, 1, 1, 1, 1]), rk)):
        tied, out, out_cov = check(donor)
        assert not np.allclose(tied.D, flat.D)  # the tie did change the model below 0.5
        assert out_cov.tied_to_c is None and out_cov.tied_nodes == () and np.allclose(out.model.D, flat.D)
        line = out_cov.describe()
        assert ("constant below SoC 0.5, since the SoC shape of 25 degC there fitted this temperature's own fit "
                "tests worse:") in line, line
        worse, plain = (float(x) for x in re.search(r"worse: ([0-9.]+) mV RMS against ([0-9.]+) mV", line).groups())
        assert worse > (1 + TIE_TOLERANCE) * plain, line
