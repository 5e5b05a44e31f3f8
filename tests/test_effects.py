"""The effects library against the independent NumPy truth simulator (lpvjax.synthetic)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import lpvjax
from lpvjax import synthetic as S
from lpvjax._sensitivity import _scan, isothermal_response
from lpvjax.data import make_test
from lpvjax.effects import EFFECTS, ExtendedModel, Hysteresis, effect_class
from lpvjax.errors import LpvjaxError
from lpvjax.refine import refine
from lpvjax.serialization import ModelFileError, load_model, save_model

TEMPS = (5.0, 45.0)
PARAMS = S.a123_like_params(TEMPS)
# an entropic table linear between the model's SoC nodes, so that the lpvjax counterpart is exact
ENTROPIC = S.EntropicOCV(
    soc_knots=tuple(np.round(np.linspace(0.0, 1.0, 11), 10)),
    dudt_v_per_k=tuple(1e-4 * np.array([-3, -1, 0.5, 1, 1.5, 2, 1.5, 1.2, 1, 1, 1.5])),
)


def _truth_test(effects, temp, seed=3):
    t, i = S.pulse_profile(PARAMS.capacity_ah, seed=seed, dt_s=1.0)
    v, info = S.simulate_cell(PARAMS, t, i, temperature_c=temp, initial_soc=0.9, effects=effects,
                              initial_hysteresis=-1.0)
    return make_test(t, info.measured_current_a, v, temperature_c=temp, initial_soc=0.9,
                     capacity_ah=PARAMS.capacity_ah, coulombic_efficiency=PARAMS.coulombic_efficiency)


def _rms_mv(a, b):
    return 1e3 * float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2)))


# (hidden effect, its size must exceed this RMS in mV, tolerated lpvjax-vs-truth RMS in mV at 5 degC)
CASES = {
    "hysteresis": (S.Effects.only("hysteresis"), 5.0, 1e-3),
    "ocv_temperature": (S.Effects(ocv_temperature=ENTROPIC), 1.0, 1e-3),
    "current_dependent_resistance": (S.Effects.only("current_dependent_resistance"), 1.0, 1e-3),
    "missing_slow_branch": (S.Effects.only("missing_slow_branch"), 1.0, 1e-3),
    "soc_dependent_time_constants": (S.Effects.only("soc_dependent_time_constants"), 0.3, 2e-3),
    "soc_drift": (S.Effects.only("soc_drift"), 0.5, 0.05),
    "self_heating": (S.Effects.only("self_heating"), 2.0, 0.4),  # quasi-static reading (documented)
    "solid_diffusion": (S.Effects.only("solid_diffusion"), 1.0, 1e-3),
}


@pytest.mark.parametrize("case", list(CASES))
def test_extended_model_reproduces_the_truth_cell(case):
    """The lpvjax counterpart of each hidden effect, with the truth's parameters, reproduces the NumPy
    truth cell; without it the plain truth model misses by much more."""
    effects, size_mv, tol_mv = CASES[case]
    ext = S.true_model(PARAMS, TEMPS, effects=effects)
    plain = S.true_model(PARAMS, TEMPS)
    assert isinstance(ext, ExtendedModel) and ext.effect_names == (case,)  # one vocabulary
    test = _truth_test(effects, 5.0)
    v_ext = lpvjax.simulate(ext, test, PARAMS.ocv).voltage_v
    v_plain = lpvjax.simulate(plain, test, PARAMS.ocv).voltage_v
    assert _rms_mv(v_plain, test.voltage_v) > size_mv
    assert _rms_mv(v_ext, test.voltage_v) < tol_mv


def test_plain_truth_model_is_exact():
    test = _truth_test(S.Effects(), 45.0)
    v = lpvjax.simulate(S.true_model(PARAMS, TEMPS), test, PARAMS.ocv).voltage_v
    assert _rms_mv(v, test.voltage_v) < 1e-6


def test_extended_simulation_without_effects_equals_plain_simulation():
    model = S.true_model(PARAMS, TEMPS)
    test = _truth_test(S.Effects.only("hysteresis"), 5.0)
    a = lpvjax.simulate(model, test, PARAMS.ocv).voltage_v
    b = lpvjax.simulate(ExtendedModel(model, ()), test, PARAMS.ocv).voltage_v
    np.testing.assert_allclose(np.asarray(b), np.asarray(a), atol=1e-12)


def test_log_tau_shift_jvp_matches_autodiff():
    rng = np.random.default_rng(0)
    n_s, n, s1 = 400, 2, 3
    dt, cur = jnp.ones(n_s), jnp.asarray(rng.uniform(-3, 3, n_s))
    h = jnp.asarray(rng.uniform(0, 1, (n_s, 2, s1)))
    theta = (jnp.log(jnp.array([10.0, 100.0])), jnp.asarray(rng.uniform(1e-3, 1e-2, (n, 2, s1))),
             jnp.asarray(rng.uniform(1e-3, 1e-2, (2, s1))), jnp.array([0.01, -0.005]),
             jnp.asarray(0.3 * rng.standard_normal((n_s, n))))
    j_auto = jax.jacfwd(lambda p: _scan(p, dt, cur, h, False)[0])(theta)
    j_custom = jax.jacfwd(lambda p: isothermal_response(p, dt, cur, h))(theta)
    for a, b in zip(j_auto, j_custom):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), atol=1e-12 * float(jnp.max(jnp.abs(a))) + 1e-15)


def test_refine_fits_an_effect_jointly_and_alone():
    """From hysteresis parameters 40 % off, refinement recovers the truth's (M, M0, gamma)."""
    effects = S.Effects.only("hysteresis")
    truth = S.true_model(PARAMS, TEMPS, effects=effects)
    tests = [_truth_test(effects, temp, seed=k) for k, temp in enumerate(TEMPS)]
    h = truth.effects[0]
    start = ExtendedModel(truth.base, (Hysteresis(h.m_mv * 0.6, h.m0_mv * 1.4, h.log_gamma + 0.4, h.h0_atanh),))
    for fit_base in (False, True):
        res = refine(start, tests, PARAMS.ocv, fit_base=fit_base, max_steps=60, smooth_soc=0.0, smooth_temperature=0.0)
        got = res.model.effects[0].physical()
        np.testing.assert_allclose(got["M_v"], 0.015, rtol=2e-3)
        np.testing.assert_allclose(got["M0_v"], 0.003, rtol=1e-2)
        assert got["gamma"] == pytest.approx(40.0, rel=1e-2)
        assert max(res.rms_after_mv) < 1e-2
    # the base model did not move when it was frozen
    frozen = refine(start, tests, PARAMS.ocv, fit_base=False, max_steps=5)
    np.testing.assert_allclose(np.asarray(frozen.model.base.r0_coef), np.asarray(truth.base.r0_coef), rtol=1e-12,
                               atol=1e-15)  # (through the log node values and back)


def test_extended_model_file_round_trip(tmp_path):
    base = S.true_model(PARAMS, TEMPS)
    ext = ExtendedModel(base, tuple(cls.starts(base)[0] for cls in EFFECTS.values()))
    path = save_model(ext, tmp_path / "m.json", {"kind": "test"})
    back, meta = load_model(path)
    assert isinstance(back, ExtendedModel) and back.effect_names == ext.effect_names and meta == {"kind": "test"}
    for a, b in zip(jax.tree.leaves(ext), jax.tree.leaves(back)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    text = path.read_text().replace('"name": "hysteresis"', '"name": "hysterisis"')
    (tmp_path / "bad.json").write_text(text)
    with pytest.raises(ModelFileError, match=r"effects\[0\] names effect 'hysterisis'.*known: hysteresis"):
        load_model(tmp_path / "bad.json")


def test_unknown_effect_name_lists_the_library():
    with pytest.raises(LpvjaxError, match=r"unknown effect 'hysterisis'.*Did you mean 'hysteresis'"):
        effect_class("hysterisis")
    with pytest.raises(LpvjaxError, match="repeat"):
        ExtendedModel(S.true_model(PARAMS, TEMPS), (Hysteresis.starts(S.true_model(PARAMS, TEMPS))[0],) * 2)


def test_effect_is_an_abstract_base_that_every_library_effect_implements():
    from lpvjax.effects import Effect

    with pytest.raises(TypeError, match="abstract"):
        Effect()

    class Incomplete(Effect):  # no stage / summary, no log_tau_shift / physical / starts
        name = "incomplete"

        def apply(self, y, sig, theta, ocv):
            return y

    with pytest.raises(TypeError, match="abstract"):
        Incomplete()
    base = S.true_model(PARAMS, TEMPS)
    for name, cls in EFFECTS.items():
        start = cls.starts(base)[0]  # instantiable: every abstract method and class variable is set
        assert isinstance(start, Effect) and start.name == name and start.stage in (0, 1, 2) and start.summary
        assert isinstance(start.physical(), dict)


def test_extended_model_forwards_only_the_base_models_grid():
    base = S.true_model(PARAMS, TEMPS)
    ext = ExtendedModel(base, (Hysteresis.starts(base)[0],))
    for attr in ("order", "soc_range", "temperature_range", "interpolation"):
        assert getattr(ext, attr) == getattr(base, attr)
    for attr in ("temperatures_c", "knots"):
        np.testing.assert_array_equal(getattr(ext, attr), getattr(base, attr))
    with pytest.raises(AttributeError):
        ext.log_tau  # the base model's parameters leave the effects out: use ext.base  # noqa: B018


def test_an_entropic_node_that_no_test_reaches_follows_its_neighbours():
    """The entropic term's SoC-node values carry refinement's smoothness prior (``smooth_soc``),
    as the resistances do: a node below every test's SoC, which the data cannot see, is set by
    it (on the line through the nodes above) instead of staying wherever it started, and the
    nodes the tests reach still come from the data (the truth's values)."""
    from lpvjax.effects import EntropicOCV

    effects = S.Effects(ocv_temperature=ENTROPIC)
    truth = S.true_model(PARAMS, TEMPS, effects=effects)
    tests = [_truth_test(effects, temp, seed=k) for k, temp in enumerate(TEMPS)]
    zmin = min(float(np.min(lpvjax.soc(t))) for t in tests)
    nodes = np.append(np.asarray(truth.base.knots), 1.0)
    silent = [k for k in range(nodes.size - 1) if nodes[k + 1] <= zmin]  # no sample on its hat function
    reached = [k for k in range(1, nodes.size - 1) if nodes[k - 1] >= zmin]  # its whole hat inside the data
    assert len(silent) >= 2 and len(reached) >= 3, (zmin, nodes)
    start = ExtendedModel(truth.base, (EntropicOCV(jnp.full(nodes.size, 0.3)),))  # 0.3 mV/K everywhere
    got = np.asarray(refine(start, tests, PARAMS.ocv, fit_base=False, max_steps=40).model.effects[0].dudt_mv_per_k)
    want = 1e3 * np.interp(nodes, ENTROPIC.soc_knots, ENTROPIC.dudt_v_per_k)
    np.testing.assert_allclose(got[reached], want[reached], atol=0.02)  # mV/K
    for k in silent:  # zero second difference: linear extrapolation of the nodes above
        assert abs(got[k] - 2.0 * got[k + 1] + got[k + 2]) < 1e-3, (k, got)


def test_a_surface_lag_beyond_half_the_capacity_at_1c_is_implausible():
    from lpvjax.effects import MAX_SURFACE_LAG_PER_C, SolidDiffusion

    base = S.true_model(PARAMS, TEMPS)
    ok = SolidDiffusion(jnp.log(jnp.array([100.0, 300.0])), jnp.log(jnp.asarray(3.0)))  # lags 0.083, 0.25 at 1C
    assert ok.implausible() is None
    np.testing.assert_allclose(ok.lag_per_c(), [300.0 / 3600.0, 900.0 / 3600.0])
    far = SolidDiffusion(jnp.log(jnp.array([100.0, 3600.0 * MAX_SURFACE_LAG_PER_C])), jnp.log(jnp.asarray(1.5)))
    why = far.implausible()
    assert why is not None and "temperature knot 1" in why and "0.75 of capacity at 1C" in why
    assert SolidDiffusion.starts(base)[0].log_tau_s.shape == (len(TEMPS),)


def test_a_surface_soc_beyond_the_ocv_table_extends_its_end_segment_as_lpvjax_does():
    """3C from 8 % SoC: the bulk ends at 3 %, the surface leaves the table; the truth and lpvjax's
    counterpart (``extrapolate=True``) both read the extended end segment."""
    t = np.arange(0.0, 60.0)
    i = np.full(t.size, 3.0 * PARAMS.capacity_ah)
    effects = S.Effects.only("solid_diffusion")
    v, info = S.simulate_cell(PARAMS, t, i, temperature_c=5.0, initial_soc=0.08, effects=effects)
    test = make_test(t, i, v, temperature_c=5.0, initial_soc=0.08, capacity_ah=PARAMS.capacity_ah,
                     coulombic_efficiency=PARAMS.coulombic_efficiency)
    ext = S.true_model(PARAMS, TEMPS, effects=effects)
    lag = np.asarray(ext.effects[0].surface_lag(_signals(ext, test)))[: t.size]
    assert np.min(info.soc - lag) < 0.0  # the surface has left the table
    # below the first knot (0.1) the truth model's gains are not the cell's: compare what the effect adds
    v_plain, _ = S.simulate_cell(PARAMS, t, i, temperature_c=5.0, initial_soc=0.08)
    added = [lpvjax.simulate(m, test, PARAMS.ocv, extrapolate=True).voltage_v for m in (ext, ext.base)]
    assert _rms_mv(v, v_plain) > 20.0
    assert _rms_mv(np.asarray(added[0]) - np.asarray(added[1]), v - v_plain) < 1e-3


def _signals(model, test):
    from lpvjax._response import make_batch, signals

    return jax.tree.map(lambda x: x[0], signals(make_batch([test], PARAMS.ocv, None, True, model)))
