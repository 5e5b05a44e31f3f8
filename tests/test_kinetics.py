"""The Butler-Volmer search of the subspace stage (lpvjax.kinetics) against known truth."""

import functools
import warnings

import numpy as np
import pytest

import lpvjax.synthetic as S
from lpvjax._constants import FARADAY, KELVIN, R_GAS
from lpvjax.effects import ExtendedModel
from lpvjax.kinetics import effective_current
from lpvjax.model import LPVModel
from lpvjax.pipeline import fit_campaign, validate_campaign

TEMPS = (5.0, 35.0)


@functools.cache
def _campaign(fraction: float | None):
    effects = S.Effects() if fraction is None else S.Effects(current_dependent_resistance=S.ButlerVolmer(fraction=fraction))
    return S.make_campaign(temperatures=TEMPS, validate_temperatures=TEMPS, effects=effects, dt_s=2.0,
                           noise_std=1e-4, seed=3)


def _fit(campaign, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fit_campaign(campaign, order=2, **kw)


def test_effective_current_is_the_butler_volmer_drop_per_ohm():
    i = np.linspace(-15.0, 15.0, 61)
    r0, f, temp = 0.02, 0.7, 10.0
    b = R_GAS * (temp + KELVIN) / (0.5 * FARADAY)
    drop = (1 - f) * r0 * i + b * np.arcsinh(f * r0 * i / b)  # lpvjax.synthetic's truth
    np.testing.assert_allclose(r0 * effective_current(i, np.full_like(i, r0), f, temp), drop, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(effective_current(i, np.full_like(i, r0), 0.0, temp), i)
    small = np.array([1e-4, -1e-4])
    np.testing.assert_allclose(effective_current(small, np.full(2, r0), f, temp), small, rtol=1e-6)


def test_hidden_butler_volmer_is_found_and_simulates_as_fitted():
    c = _campaign(0.6)
    fit = _fit(c)
    assert isinstance(fit.model, ExtendedModel), fit.kinetics
    assert fit.model.effect_names == ("current_dependent_resistance",)
    f = fit.model.effects[0].physical()["fraction_of_r0"]  # per temperature knot
    assert len(f) == len(TEMPS), f
    assert all(0.5 - 1e-9 <= x <= 0.7 + 1e-9 for x in f), fit.kinetics  # the grid points around the truth, 0.6
    assert "kept" in fit.kinetics and "not kept" not in fit.kinetics
    scores = validate_campaign(fit.model, c)
    # what the search fitted is what the simulator (the refinement's response) computes
    iso = {r.model.temperature_c: r.rms_mv for r in fit.isothermal}
    for s in scores:
        if s.role == "fit":
            assert s.rms_mv == pytest.approx(float(iso[s.temperature_c][0]), rel=1e-6)
    plain = validate_campaign(_fit(c, kinetics=False).model, c)
    held = [s.rms_mv for s in scores if s.role == "validate"]
    held_plain = [s.rms_mv for s in plain if s.role == "validate"]
    # the plain model, linear in current, cannot extrapolate to the pulses' currents
    assert all(h < 0.5 * p for h, p in zip(held, held_plain)), (held, held_plain)


def test_a_cell_linear_in_current_keeps_the_plain_model():
    fit = _fit(_campaign(None))
    assert isinstance(fit.model, LPVModel) and "not kept" in fit.kinetics, fit.kinetics
    off = _fit(_campaign(None), kinetics=False)
    assert off.kinetics == ""
    np.testing.assert_array_equal(np.asarray(off.model.r0_coef), np.asarray(fit.model.r0_coef))


def test_raw_models_are_not_searched_and_the_fit_says_so():
    fit = _fit(_campaign(0.6), physical=False, stabilise=True)
    assert isinstance(fit.model, LPVModel) and "not searched" in fit.kinetics, fit.kinetics


def test_a_search_that_fails_keeps_the_linear_fit(monkeypatch):
    import lpvjax.pipeline as P

    def broken(*a, **k):
        raise np.linalg.LinAlgError("SVD did not converge")

    monkeypatch.setattr(P, "identify_kinetics", broken)
    fit = _fit(_campaign(0.6))
    assert isinstance(fit.model, LPVModel)
    assert "search failed (LinAlgError: SVD did not converge)" in fit.kinetics, fit.kinetics


def test_per_temperature_fractions_round_trip_and_a_scalar_file_still_loads(tmp_path):
    import json

    import jax.numpy as jnp

    from lpvjax.effects import ButlerVolmer
    from lpvjax.serialization import load_model, save_model

    fit = _fit(_campaign(0.6))
    path = save_model(fit.model, tmp_path / "m.json")
    back, _ = load_model(path)
    np.testing.assert_array_equal(np.asarray(back.effects[0].fraction_logit), np.asarray(fit.model.effects[0].fraction_logit))
    # a file from before the fraction was per temperature: one value for every temperature
    body = json.loads(path.read_text())
    body["model"]["effects"][0]["parameters"]["fraction_logit"] = 0.4
    (tmp_path / "old.json").write_text(json.dumps(body))
    old, _ = load_model(tmp_path / "old.json")
    same = ExtendedModel(fit.model.base, (ButlerVolmer(jnp.full(len(TEMPS), 0.4)),))
    test = _campaign(0.6).select(role="validate")[0]
    ocv = _campaign(0.6).ocv
    from lpvjax.simulate import simulate

    np.testing.assert_allclose(np.asarray(simulate(old, test, ocv).voltage_v), np.asarray(simulate(same, test, ocv).voltage_v),
                               rtol=0, atol=1e-12)


def test_the_kept_models_notes_report_their_own_positivity_bound():
    from lpvjax.data import make_test
    from lpvjax.isothermal import IsothermalModel, Prepared
    from lpvjax.kinetics import fit_isothermal
    from lpvjax.scheduling import scheduling_input

    m = IsothermalModel(25.0, 1.0, np.array([0.5]), np.diag([0.9]), np.zeros((1, 4)), -np.ones((1, 1)),
                        -np.full((1, 4), 0.02), "diagonal", np.ones(3), ("kept note", "positive resistances: old line"))
    rng = np.random.default_rng(0)
    i = np.repeat(rng.choice([-2.0, 0.0, 3.0], 300), 10)
    t = make_test(np.arange(i.size, dtype=float), i, np.full(i.size, 3.3), temperature_c=25.0, initial_soc=0.8,
                  capacity_ah=2.3)
    z = np.linspace(0.8, 0.4, i.size)
    y = -0.02 * i + 1e-4 * rng.normal(size=i.size)  # a pure series resistance: the branch's gains sit at the floor
    k = fit_isothermal([Prepared(t, z, y, np.asarray(scheduling_input(i, z, m.knots)))], m, 0.5)
    assert "kept note" in k.model.notes and "positive resistances: old line" not in k.model.notes
    assert all(n.startswith("positive resistances: ") for n in k.model.notes[1:])
    assert k.moved and len(k.model.notes) == 1 + len(k.moved)
    assert not np.array_equal(k.model.D, m.D)


def test_bad_arguments_name_the_fix():
    from lpvjax.errors import LpvjaxError
    from lpvjax.kinetics import identify_kinetics

    with pytest.raises(LpvjaxError, match=r"fraction = 1.0: give a fraction of R0 in \[0, 1\)"):
        effective_current(np.ones(3), np.ones(3), 1.0, 25.0)
    with pytest.raises(LpvjaxError, match="fraction = -0.1"):
        effective_current(np.ones(3), np.ones(3), -0.1, 25.0)
    with pytest.raises(LpvjaxError, match=r"fractions contain = 1.5"):
        identify_kinetics({}, {}, fractions=(0.5, 1.5))
    with pytest.raises(LpvjaxError, match="min_gain"):
        identify_kinetics({}, {}, min_gain=-1.0)
    with pytest.raises(LpvjaxError, match=r"these appear in only one: \[5.0, 25.0\]"):
        identify_kinetics({25.0: []}, {5.0: None})
    with pytest.raises(LpvjaxError, match="none given"):
        identify_kinetics({}, {})
