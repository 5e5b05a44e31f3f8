"""PyBaMM export: the exported Thevenin model reproduces lpvjax's simulation (optional extra)."""

import sys

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from lpvjax import LpvjaxError, LPVModel, make_ocv_table, make_test, simulate
from lpvjax.synthetic import a123_like_ocv, drive_cycle_profile, pulse_profile

pybamm = pytest.importorskip("pybamm")

from lpvjax.pybamm_export import (
    pybamm_current,
    pybamm_model,
    simulate_pybamm,
    to_pybamm,
)

Q = 2.3
KNOTS = np.array([0.2, 0.5, 0.8])
TEMPS = np.array([10.0, 25.0, 40.0])


def _nodes(r25, ea, shape_charge, shape_discharge):
    """(n_T, 2, s+1) node resistances: Arrhenius in T times an SoC shape per direction."""
    f = np.exp(ea / 8.314 * (1.0 / (TEMPS + 273.15) - 1.0 / 298.15))[:, None]
    return np.stack([r25[0] * f * np.array(shape_charge), r25[1] * f * np.array(shape_discharge)], axis=1)


def _coef(values):
    """Node values (..., s+1) at the knots and SoC 1 -> spline coefficients (as lpvjax.model.nodes_to_coef)."""
    slopes = np.diff(values, axis=-1) / np.diff(np.append(KNOTS, 1.0))
    return jnp.asarray(np.concatenate([values[..., :1], slopes[..., :1], np.diff(slopes, axis=-1)], axis=-1))


def _model(interpolation="arrhenius", temps=TEMPS):
    """Order-2 model with SoC- and direction-dependent R0, R1, R2 at the temperature knots."""
    sel = np.searchsorted(TEMPS, temps)
    r0 = _nodes((0.012, 0.010), 20e3, [1.3, 1.0, 1.05, 1.2], [1.5, 1.0, 1.0, 1.02])
    r1 = _nodes((0.006, 0.005), 30e3, [1.6, 1.0, 1.1, 1.4], [2.0, 1.0, 1.0, 1.1])
    r2 = _nodes((0.008, 0.009), 25e3, [1.2, 1.0, 1.2, 1.5], [1.8, 1.1, 1.0, 1.0])
    log_tau = np.log(np.array([[12.0, 300.0], [8.0, 200.0], [5.0, 140.0]])[sel])
    return LPVModel(jnp.asarray(temps, jnp.float64), jnp.asarray(KNOTS), jnp.asarray(log_tau),
                    _coef(np.stack([r1, r2], axis=1)[sel]), _coef(r0[sel]), interpolation, (0.0, 1.0))


@eqx.filter_jit
def _resistances(model, z, temperature_c, direction):
    return model.resistances(z, temperature_c, direction, extrapolate=True)


@pytest.fixture(scope="module")
def model():
    return _model()


@pytest.fixture(scope="module")
def ocv():
    grid = np.linspace(0.0, 1.0, 201)
    v = a123_like_ocv(grid)
    return make_ocv_table(grid, [10.0, 40.0], np.stack([v - 0.01, v + 0.01]))


def _rms_mv(a, b):
    return 1e3 * float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2)))


@pytest.mark.parametrize("profile", ["pulse", "drive"])
def test_pybamm_voltage_matches_lpvjax(model, ocv, profile):
    if profile == "pulse":  # 2-5C charge and discharge pulses, 0.9 -> 0.6, between temperature knots
        t, i = pulse_profile(Q, start_soc=0.9, end_soc=0.6, pulses_per_zone=8, rests_s=(10.0, 30.0),
                             zone_rest_s=100.0, initial_rest_s=60.0, coulombic_efficiency=0.98)
        test = make_test(t, i, np.full_like(t, 3.3), temperature_c=20.0, initial_soc=0.9, capacity_ah=Q,
                         coulombic_efficiency=0.98)
        x0 = None
    else:  # drive cycle with regen, starting from non-zero branch voltages
        t, i = drive_cycle_profile(Q, duration_s=1200.0, initial_rest_s=60.0, final_rest_s=60.0)
        test = make_test(t, i, np.full_like(t, 3.3), temperature_c=32.0, initial_soc=0.8, capacity_ah=Q,
                         coulombic_efficiency=0.97)
        x0 = np.array([0.003, -0.002])
    assert (i > 0).any() and (i < 0).any() and 1000 <= t.size <= 3000
    ref = simulate(model, test, ocv, x0=x0)
    got = simulate_pybamm(model, test, ocv, x0=x0)
    rms = _rms_mv(ref.voltage_v, got.voltage_v)
    print(f"{profile}: {t.size} s, PyBaMM vs lpvjax voltage RMS {rms:.5f} mV, "
          f"max {1e3 * np.max(np.abs(np.asarray(ref.voltage_v) - np.asarray(got.voltage_v))):.5f} mV")
    assert rms <= 1.0
    assert np.max(np.abs(ref.soc - got.soc)) < 1e-8  # coulombic efficiency on charge carried over
    assert np.allclose(got.temperature_c, test.temperature_c)  # isothermal
    assert np.max(np.abs(np.asarray(ref.states_v) - np.asarray(got.states_v))) < 1e-3


def _evaluate(fn, *args):
    """Evaluate a parameter function on numpy arrays (elementwise, through PyBaMM vectors)."""
    return np.asarray(fn(*(pybamm.Vector(np.asarray(a, np.float64)) for a in args)).evaluate()).ravel()


@pytest.mark.parametrize("interpolation,temps", [("arrhenius", TEMPS), ("linear", TEMPS), ("arrhenius", TEMPS[1:2])])
def test_exported_parameters_are_the_models(ocv, interpolation, temps):
    """R0, R_k, tau_k = R_k C_k and OCV evaluated from the parameter set equal lpvjax's, off the grids too."""
    m = _model(interpolation, temps)
    pv = to_pybamm(m, ocv, capacity_ah=Q, initial_soc=0.5, ambient_temperature_c=temps[0], extrapolate=True)
    # 5 and 47 degC extend the end segments; SoC 0.05 is below the first knot
    temp, z = (a.ravel() for a in np.meshgrid([5.0, 10.0, 17.3, 25.0, 33.0, 47.0], [0.05, 0.2, 0.37, 0.66, 0.95]))
    for direction, current in ((0, np.full_like(z, -1.5)), (1, np.full_like(z, 2.0))):
        r0, r, tau = (np.asarray(a) for a in _resistances(m, z, temp, direction))
        np.testing.assert_allclose(_evaluate(pv["R0 [Ohm]"], temp, current, z), r0, rtol=1e-12)
        for k in range(2):
            rk = _evaluate(pv[f"R{k + 1} [Ohm]"], temp, current, z)
            ck = _evaluate(pv[f"C{k + 1} [F]"], temp, current, z)
            np.testing.assert_allclose(rk, r[:, k], rtol=1e-12)
            np.testing.assert_allclose(rk * ck, tau[:, k], rtol=1e-12)
    grid = np.linspace(0.0, 1.0, 37)
    np.testing.assert_allclose(_evaluate(pv["Open-circuit voltage [V]"], grid),
                               np.asarray(ocv(grid, np.full_like(grid, temps[0]))), atol=1e-12)


def test_stock_thevenin_runs_the_parameters(model, ocv):
    """With eta = 1, PyBaMM's own Thevenin model and pybamm_model() give the same discharge/charge."""
    t = np.arange(200.0)
    i = np.where(t < 100, 2.0 * Q, -1.0 * Q)
    pv = to_pybamm(model, ocv, capacity_ah=Q, initial_soc=0.7, ambient_temperature_c=25.0,
                   current_a=pybamm_current(t, i))
    out = []
    for ecm in (pybamm.equivalent_circuit.Thevenin(options={"number of rc elements": 2}), pybamm_model(model)):
        sol = pybamm.Simulation(ecm, parameter_values=pv, solver=pybamm.IDAKLUSolver(rtol=1e-8, atol=1e-10)).solve(
            t_eval=[0.0, 200.0], t_interp=t + 1e-7)
        out.append(np.asarray(sol["Voltage [V]"](t + 1e-7)))
    assert out[0][50] < out[0][150]  # current positive on discharge: voltage lower while discharging
    np.testing.assert_allclose(out[0], out[1], atol=1e-9)


def test_missing_pybamm_says_how_to_install(model, ocv, monkeypatch):
    monkeypatch.setitem(sys.modules, "pybamm", None)  # makes `import pybamm` raise ImportError
    with pytest.raises(LpvjaxError, match=r'pip install "lpvjax\[pybamm\]"'):
        to_pybamm(model, ocv, capacity_ah=Q, initial_soc=0.5, ambient_temperature_c=25.0)
    with pytest.raises(LpvjaxError, match=r"lpvjax\[pybamm\]"):
        pybamm_model(model)


def test_bad_inputs_name_the_parameter(model, ocv):
    kw = {"capacity_ah": Q, "initial_soc": 0.5, "ambient_temperature_c": 25.0}
    with pytest.raises(LpvjaxError, match=r"ambient_temperature_c = 60 degC is outside the model's temperature"):
        to_pybamm(model, ocv, **{**kw, "ambient_temperature_c": 60.0})
    with pytest.raises(LpvjaxError, match="initial_soc"):
        to_pybamm(model, ocv, **{**kw, "initial_soc": 1.5})
    with pytest.raises(LpvjaxError, match="capacity_ah"):
        to_pybamm(model, ocv, **{**kw, "capacity_ah": -1.0})
    with pytest.raises(LpvjaxError, match="initial_branch_voltages_v"):
        to_pybamm(model, ocv, **kw, initial_branch_voltages_v=[0.0])
    negative = eqx.tree_at(lambda m: m.r_coef, model, model.r_coef.at[:, 1, :, 0].multiply(-1.0))
    with pytest.raises(LpvjaxError, match="R2 is .* ohm at SoC node"):
        to_pybamm(negative, ocv, **kw)
    with pytest.raises(LpvjaxError, match="uniform sampling"):
        pybamm_current([0.0, 1.0, 3.0], [1.0, 1.0, 1.0])


def test_extended_model_is_refused_not_silently_reduced():
    from lpvjax import synthetic as S
    from lpvjax.effects import ExtendedModel, Hysteresis

    base = S.true_model(S.a123_like_params((25.0,)), (25.0,))
    ext = ExtendedModel(base, (Hysteresis.starts(base)[0],))
    with pytest.raises(LpvjaxError, match=r"effects \['hysteresis'\].*model\.base"):
        to_pybamm(ext, S.a123_like_params((25.0,)).ocv, capacity_ah=2.3, initial_soc=0.9, ambient_temperature_c=25.0)
