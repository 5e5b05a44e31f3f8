"""The discrepancy workflow on synthetic campaigns with one hidden effect (known truth).

Each campaign hides one effect of lpvjax.synthetic at its default (realistic) magnitude; the
plain LPV model is what the toolkit produces without knowing it (subspace identification of the
cell's order 2, then joint refinement).  The voltage noise is 0.1 mV (a good cycler): with 1 mV
noise several effects sit within the noise and no repair could halve the RMS error.
"""

import dataclasses
import functools
import json
import warnings

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from lpvjax import synthetic as S
from lpvjax._effect_names import EFFECT_NAMES
from lpvjax.cli import main
from lpvjax._scoring import _Linearisation, _rms_mv, residuals_split, split_tests
from lpvjax.diagnose import DiagnoseError, Workflow, diagnose, find_effects, repair
from lpvjax.effects import EntropicOCV, ExtendedModel, Hysteresis, SocDrift
from lpvjax.errors import LpvjaxError
from lpvjax.pipeline import fit_campaign
from lpvjax.refine import refine
from lpvjax.rests import longest_rest_s
from lpvjax.serialization import load_model, save_model

TEMPS = (5.0, 45.0)

# the hidden effects: synthetic and lpvjax.effects share one vocabulary, so the workflow must
# name each campaign's hidden effect by the name it was hidden under
HIDDEN = EFFECT_NAMES


@functools.cache
def _plain(*hidden: str):
    """(campaign, plain refined model) for a campaign hiding ``hidden`` effects."""
    c = S.make_campaign(temperatures=TEMPS, validate_temperatures=TEMPS, effects=S.Effects.only(*hidden),
                        dt_s=2.0, noise_std=1e-4)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fit = fit_campaign(c, order=2, stabilise=True, kinetics=False)  # plain: linear in current
        # (stabilise: SoC drift makes the slowest mode an integrator)
        model = refine(fit.model, c.select(role="fit"), c.ocv, max_steps=30).model
    return c, model


def _tests(c):
    return [t for t in c.tests if t.role in ("fit", "validate")]


@pytest.mark.slow
@pytest.mark.parametrize("hidden", HIDDEN)
def test_names_the_hidden_effect_and_halves_the_validation_error(hidden):
    c, model = _plain(hidden)
    wf = find_effects(model, _tests(c), c.ocv, max_rounds=1)
    assert [e["name"] for e in wf.effects] == [hidden], wf.format()
    found = wf.effects[0]
    assert found["rms_after_mv"] <= 0.5 * found["rms_before_mv"], wf.format()
    assert isinstance(wf.model, ExtendedModel) and wf.model.effect_names == (hidden,)
    d = wf.diagnoses[0]
    assert d.best == hidden and d.candidate(hidden).significant
    # every test opens with a rest: only the entropic campaign's rests show a temperature slope
    assert len(d.rest_slopes) == 1 and d.rest_slopes[0].significant == (hidden == "ocv_temperature")
    assert [c.name for c in d.candidates if c.measured_at_rest] == (["ocv_temperature"] if hidden == "ocv_temperature"
                                                                    else []), d.format()


@pytest.mark.slow
def test_null_campaign_gets_none():
    c, model = _plain()
    d = diagnose(model, _tests(c), c.ocv)
    assert d.best == "none", d.format()
    assert not any(x.significant for x in d.candidates)
    assert d.held_rms_mv < 0.12  # the plain model is at the noise floor (0.1 mV)
    wf = find_effects(model, _tests(c), c.ocv)
    assert wf.effects == [] and wf.repairs == () and "no significant effect" in wf.stopped


@pytest.mark.slow
def test_the_resistances_own_step_is_not_credited_to_an_effect():
    """A model whose resistances are 30 % off (no effect missing): refitting the resistances
    removes most of the error, and the linearised score must not credit that to any effect."""
    c, model = _plain()
    off = eqx.tree_at(lambda m: (m.r_coef, m.r0_coef), model, (1.3 * model.r_coef, 1.3 * model.r0_coef))
    tests = _tests(c)
    fit, held = split_tests(tests)
    base_fit, base_held = residuals_split(off, fit, held, c.ocv)
    own = _Linearisation(off, fit, c.ocv).baselines(fit, held, base_fit, base_held)
    assert _rms_mv(own[1.0][0]) < 0.3 * _rms_mv(base_fit)  # the own step takes most of the error away
    d = diagnose(off, tests, c.ocv, confirm=0)  # the linearised criteria alone decide
    assert d.best == "none", d.format()
    for x in d.candidates:
        if x.skipped is None:
            assert x.score < 0.05, d.format()
            assert x.fit_rms_before_mv == pytest.approx(_rms_mv(own[x.base_step][0])), d.format()


@pytest.mark.slow
def test_an_effect_that_starts_neutral_never_scores_a_worse_fit_than_its_reference():
    """The linearised trials can overshoot where the model is not linear in its resistances (here a
    Butler-Volmer series resistance, as the default fit keeps on electrochemical data): an
    effect fitted on top of the reference itself is the nested trial that keeps the comparison
    honest (with the effect's zero start, never a worse fit than the model without it)."""
    c = S.make_campaign(temperatures=TEMPS, validate_temperatures=TEMPS, dt_s=2.0, noise_std=1e-4,
                        effects=S.Effects.only("current_dependent_resistance", "ocv_temperature"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = fit_campaign(c, order=2, stabilise=True).model  # not refined: its own step is large
    assert isinstance(model, ExtendedModel) and model.effect_names == ("current_dependent_resistance",)
    d = diagnose(model, _tests(c), c.ocv, confirm=0)
    for name in ("soc_drift", "ocv_temperature"):  # both start at zero: the model itself
        x = d.candidate(name)
        assert x.base_step > 0, d.format()
        assert x.fit_rms_after_mv <= x.fit_rms_before_mv * (1 + 1e-9), d.format()


@pytest.mark.slow
def test_two_hidden_effects_are_found_over_two_rounds():
    c, model = _plain("hysteresis", "current_dependent_resistance")
    wf = find_effects(model, _tests(c), c.ocv, max_rounds=3)
    names = [e["name"] for e in wf.effects]
    assert sorted(names) == ["current_dependent_resistance", "hysteresis"], wf.format()
    assert len(wf.diagnoses) == 3 and wf.diagnoses[-1].best == "none"  # the third round finds nothing more
    first, last = wf.effects[0], wf.effects[-1]
    assert last["rms_after_mv"] <= 0.5 * last["rms_before_mv"]
    assert last["rms_after_mv"] <= 0.1 * first["rms_before_mv"]


@pytest.mark.slow
def test_repair_report_and_cli(tmp_path, capsys):
    c, model = _plain("hysteresis")
    r = repair(model, _tests(c), c.ocv, "hysteresis")
    assert r.held_rms_after_mv < 0.5 * r.held_rms_before_mv
    assert r.parameters["gamma"] == pytest.approx(40.0, rel=0.1)  # the truth: Hysteresis() defaults
    assert "held-out tests" in r.format()
    fig = r.figure()
    assert fig.axes and "meas" in fig.axes[0].get_ylabel()
    # the command line, on the campaign written to disk
    folder = S.write_campaign(tmp_path / "camp", temperatures=TEMPS, validate_temperatures=TEMPS,
                              effects=S.Effects.only("hysteresis"), dt_s=2.0, noise_std=1e-4)
    save_model(model, tmp_path / "plain.json", {"cell": c.cell, "capacity_ah": c.capacity_ah, "kind": "refined"})
    rc = main(["diagnose", str(tmp_path / "plain.json"), str(folder), "--repair", "--rounds", "1",
               "-o", str(tmp_path / "repaired.json"), "--json", "--figures", str(tmp_path / "figs")])
    assert rc == 0
    captured = capsys.readouterr()
    assert "is a refined model (lpvjax fit --refine)" in captured.err  # the hint to diagnose the subspace model
    out = json.loads(captured.out)
    assert [e["name"] for e in out["effects"]] == ["hysteresis"]
    assert out["effects"][0]["rms_after_mv"] < 0.5 * out["effects"][0]["rms_before_mv"]
    repaired, meta = load_model(tmp_path / "repaired.json")
    assert isinstance(repaired, ExtendedModel) and meta["effects_added"] == ["hysteresis"]
    assert sorted(p.name for p in (tmp_path / "figs").iterdir()) == ["discrepancy_round1.png",
                                                                     "residual_round1_hysteresis.png"]


# --------------------------------------------------------------------------
# bad input


def test_model_and_campaign_that_do_not_match(tmp_path, capsys):
    c, _ = _small()
    model = S.true_model(S.a123_like_params((-5.0, 15.0)), (-5.0, 15.0))
    with pytest.raises(LpvjaxError, match=r"outside the model.s range \[-5, 15\] degC"):
        diagnose(model, _tests(c), c.ocv)
    # another cell, named by the model file (lpvjax fit writes the cell and capacity)
    folder = S.write_campaign(tmp_path / "camp", temperatures=(25.0,), validate_temperatures=(25.0,), dt_s=5.0)
    save_model(model, tmp_path / "m.json", {"cell": "some other cell", "capacity_ah": 2.3})
    assert main(["diagnose", str(tmp_path / "m.json"), str(folder)]) == 2
    assert "was fitted to cell 'some other cell'" in capsys.readouterr().err
    save_model(model, tmp_path / "m2.json", {"capacity_ah": 5.0})
    assert main(["diagnose", str(tmp_path / "m2.json"), str(folder)]) == 2
    assert "capacity 5 Ah" in capsys.readouterr().err
    assert main(["diagnose", str(tmp_path / "m.json"), str(folder), "-o", "x.json"]) == 2
    assert "add --repair" in capsys.readouterr().err


@functools.cache
def _small():
    """A tiny campaign (two short tests at 25 degC) and its true model: for the error paths."""
    p = S.a123_like_params((25.0,))
    c = S.make_campaign(temperatures=(25.0,), validate_temperatures=(25.0,), params=p, dt_s=5.0, noise_std=1e-4)
    return c, S.true_model(p, (25.0,))


def test_repair_reports_an_earlier_effect_that_became_implausible():
    """An effect named in an earlier round that the refit leaves implausible is reported, per round
    and for the final model (here a hysteresis whose rate is far below one settling per discharge:
    a constant offset)."""
    c, model = _small()
    n_t = len(model.temperatures_c)
    flat = Hysteresis(jnp.zeros(n_t), jnp.zeros(n_t), jnp.asarray(np.log(1e-3)), jnp.asarray(0.0))
    r = repair(ExtendedModel(model, (flat,)), _tests(c), c.ocv, SocDrift.starts(model)[0], max_steps=2)
    assert [name for name, _ in r.implausible] == ["hysteresis"]
    # the refit capped the base model's time constants at twice the fit tests' longest rest (or slowest tau)
    fit = [t for t in _tests(c) if t.role == "fit"]
    assert r.tau_cap_s == pytest.approx(2.0 * max(longest_rest_s(fit), float(np.exp(np.max(model.log_tau)))))
    assert "settles only every" in r.implausible[0][1]
    assert "warning: after this refit hysteresis is implausible" in r.format()
    wf = Workflow(model=r.model, diagnoses=(), repairs=(r,), stopped="round limit (1) reached")
    assert wf.implausible == r.implausible
    assert "in the final model hysteresis is implausible" in wf.format()
    assert r.at_tau_cap == 0 and "the refit's cap" not in r.format()
    # a plain repair whose effects stay plausible reports nothing implausible; a cap given below the
    # slowest time constant holds it there, and the report says so
    slowest = float(np.exp(np.max(np.asarray(model.log_tau))))
    clean = repair(model, _tests(c), c.ocv, SocDrift.starts(model)[0], max_steps=2, max_tau_s=0.5 * slowest)
    assert clean.implausible == () and "warning" not in clean.format()
    assert clean.tau_cap_s == 0.5 * slowest and clean.at_tau_cap >= 1
    assert float(np.exp(np.max(np.asarray(clean.model.base.log_tau)))) < 0.6 * slowest
    assert f"ended at the refit's cap of {0.5 * slowest:.4g} s" in clean.format()
    # a physically extreme value at one SoC node is warned (named with its node), not rejected
    assert clean.caveats == ()
    nodes = np.append(np.asarray(clean.model.base.knots), 1.0)
    steep = np.full(nodes.size, -0.2)
    steep[0] = -5.65
    odd = dataclasses.replace(clean, model=ExtendedModel(clean.model.base, clean.model.effects + (
        EntropicOCV(jnp.asarray(steep)),)))
    assert odd.implausible == ()
    (caveat,) = odd.caveats
    assert f"-5.65 mV/K at SoC node {nodes[0]:g}" in caveat and f"warning: {caveat}" in odd.format()


def test_unknown_effect_and_unidentifiable_effect():
    c, model = _small()
    with pytest.raises(LpvjaxError, match=r"unknown effect 'hysterisis'.*Did you mean 'hysteresis'"):
        diagnose(model, _tests(c), c.ocv, candidates=["hysterisis"])
    with pytest.raises(LpvjaxError, match=r"unknown effect"):
        repair(model, _tests(c), c.ocv, "friction")
    # named explicitly, an effect these tests cannot identify is an error that says what to add
    with pytest.raises(DiagnoseError, match=r"ocv_temperature.*two or more temperatures.*add tests at other temperatures"):
        diagnose(model, _tests(c), c.ocv, candidates=["ocv_temperature"])


def test_too_little_data_to_score():
    c, model = _small()
    short = next(t for t in _tests(c) if t.role == "fit")
    from lpvjax.data import make_test

    tiny = make_test(short.time_s[:60], short.current_a[:60], short.voltage_v[:60], temperature_c=25.0,
                     initial_soc=short.initial_soc, capacity_ah=short.capacity_ah, role="fit", source="tiny.csv")
    with pytest.raises(DiagnoseError, match=r"hold 60 samples.*needs at least \d+.*Add fit tests"):
        diagnose(model, [tiny], c.ocv, candidates=["hysteresis"])
    with pytest.raises(DiagnoseError, match="no fit tests"):
        diagnose(model, [t for t in _tests(c) if t.role == "validate"], c.ocv)


def test_soc_drift_with_an_implausible_capacity_error_is_reported_not_named():
    from lpvjax.effects import MAX_CAPACITY_ERROR, SocDrift

    import jax.numpy as jnp

    assert SocDrift(jnp.asarray(0.0), jnp.asarray(100 * MAX_CAPACITY_ERROR - 1.0)).implausible() is None
    why = SocDrift(jnp.asarray(0.0), jnp.asarray(-25.0)).implausible()
    assert why is not None and "-25.0 %" in why and "capacity_ah" in why


@pytest.mark.slow
def test_an_implausible_fit_is_reported_not_named(monkeypatch):
    """On the campaign that hides a sensor offset, soc_drift is named (see above); with its fit
    declared implausible it must be reported and not named, in the linearised and the refit stage."""
    from lpvjax.effects import SocDrift

    c, model = _plain("soc_drift")
    monkeypatch.setattr(SocDrift, "implausible", lambda self: "declared implausible by the test")
    d = diagnose(model, _tests(c), c.ocv)
    cand = d.candidate("soc_drift")
    assert cand.implausible == "declared implausible by the test" and not cand.significant
    assert d.best != "soc_drift", d.format()
    assert "no (implausible)" in d.format() and "implausible soc_drift: declared implausible" in d.format()
    assert d.candidate("soc_drift").to_dict()["implausible"] == "declared implausible by the test"


def test_soc_time_constants_beyond_tenfold_are_implausible():
    import jax.numpy as jnp
    import numpy as np

    from lpvjax.effects import MAX_TAU_FACTOR, SocTimeConstants

    pin = (0.0, 1.0, 0.0)  # the factor is 1 at the second node
    assert SocTimeConstants(jnp.log(jnp.asarray([2.0, 1.0, 0.2])), pin).implausible() is None
    why = SocTimeConstants(jnp.asarray([np.log(1.5), 0.0, np.log(4 * MAX_TAU_FACTOR)]), pin).implausible()
    assert why is not None and "40x" in why
    assert "0.05x" in SocTimeConstants(jnp.asarray([np.log(0.05), 0.0, 0.0]), pin).implausible()


def test_hysteresis_with_a_negative_magnitude_or_no_settling_is_implausible():
    """M >= 0 by definition (the charge branch above the discharge branch), and a state that settles
    only over more than a full discharge is an offset or drift, not hysteresis."""
    import jax.numpy as jnp
    import numpy as np

    from lpvjax.effects import Hysteresis

    def hyst(m_mv, gamma):
        return Hysteresis(jnp.asarray(m_mv), jnp.zeros(len(m_mv)), jnp.asarray(np.log(gamma)), jnp.asarray(0.0))

    assert hyst([8.6, 12.2], 5.0).implausible() is None
    assert hyst([-0.5, 12.2], 5.0).implausible() is None  # within 1 mV of zero: noise
    assert "negative" in hyst([-6.8, 3.6], 5.0).implausible()
    assert "settles only every 2 of SoC" in hyst([8.6, 12.2], 0.5).implausible()


def test_an_effect_confirmed_whatever_its_score_is_refitted_without_the_linearisation(monkeypatch):
    """solid_diffusion (Effect.confirm_always) goes to its full refit from its best start; the
    linearisation, which cannot see its gain, is not built for it.  On this equivalent-circuit
    campaign (no diffusion) the refit finds nothing and it is not named."""
    import importlib

    import numpy as np

    dg = importlib.import_module("lpvjax.diagnose")  # the module (lpvjax.diagnose is also the function)
    c, model = _small()

    def no_linearisation(*a, **k):
        raise AssertionError("the linearisation was built")

    monkeypatch.setattr(dg, "_Linearisation", no_linearisation)
    d = diagnose(model, _tests(c), c.ocv, candidates=["solid_diffusion"])
    cand = d.candidate("solid_diffusion")
    assert np.isnan(cand.score) and np.isfinite(cand.refit_score) and d.repair_of("solid_diffusion") is not None
    assert d.best == "none" and not cand.significant
    row = next(line for line in d.format().splitlines() if line.startswith("solid_diffusion"))
    assert row.split()[1] == "-"  # not scored


def test_skip_leaves_effects_out_and_is_checked():
    c, model = _small()
    with pytest.raises(LpvjaxError, match=r"unknown effect 'hysterisis'"):
        diagnose(model, _tests(c), c.ocv, skip=["hysterisis"])
    with pytest.raises(DiagnoseError, match=r"give candidates or skip, not both"):
        diagnose(model, _tests(c), c.ocv, candidates=["hysteresis"], skip=["soc_drift"])
