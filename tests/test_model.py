"""Standard form, RC reading, LPV model over temperature, simulator, model files."""

import json

import equinox as eqx
import jax
import numpy as np
import pytest

from lpvjax._lti import simulate_lti
from lpvjax.data import make_test, soc
from lpvjax.errors import LpvjaxError
from lpvjax.isothermal import IsothermalModel, equivalent_circuit
from lpvjax.model import from_isothermal
from lpvjax.ocv import make_ocv_table
from lpvjax.scheduling import scheduling_input
from lpvjax.serialization import ModelFileError, load_model, save_model
from lpvjax.simulate import simulate
from lpvjax.standard_form import to_standard_form

KNOTS = np.array([0.3, 0.6])


def _iso(temp, lam=(0.9, 0.99), r0=0.01, r=(0.004, 0.008)):
    """A standard-form isothermal model with known RC parameters (1 s period)."""
    lam = np.array(lam)
    s1 = len(KNOTS) + 1
    B = np.zeros((2, 2 * s1))
    D = np.zeros((1, 2 * s1))
    for d, f in ((0, 1.2), (1, 1.0)):  # charge resistances 20 % higher
        B[:, d * s1] = np.array(r) * f * (1 - lam)
        B[:, d * s1 + 1] = np.array(r) * 0.5 * (1 - lam)  # slope above the first knot
        D[0, d * s1] = -r0 * f
        D[0, d * s1 + 2] = -r0  # slope above the second knot
    return IsothermalModel(float(temp), 1.0, KNOTS, np.diag(lam), B, -np.ones((1, 2)), D, "diagonal", np.ones(3))


def test_standard_form_recovers_diagonal(rng):
    A = np.diag([0.99, 0.8, 0.95])
    B = rng.standard_normal((3, 4))
    C = -np.ones((1, 3))
    D = rng.standard_normal((1, 4))
    T = rng.standard_normal((3, 3))
    Ti = np.linalg.inv(T)
    sf = to_standard_form(T @ A @ Ti, T @ B, C @ Ti, D)
    assert sf.form == "diagonal" and sf.is_rc
    np.testing.assert_allclose(np.diag(sf.A), [0.8, 0.95, 0.99], atol=1e-12)
    np.testing.assert_allclose(sf.C, -1.0)
    np.testing.assert_allclose(sf.B, B[[1, 2, 0]], atol=1e-10)
    # same input-output behaviour
    mu = rng.standard_normal((50, 4))
    y1, _ = simulate_lti(T @ A @ Ti, T @ B, C @ Ti, D, mu)
    y2, _ = simulate_lti(sf.A, sf.B, sf.C, sf.D, mu)
    np.testing.assert_allclose(y1, y2, atol=1e-10)


def test_standard_form_complex_is_reported(rng):
    th = 0.2
    A = 0.9 * np.array([[np.cos(th), np.sin(th)], [-np.sin(th), np.cos(th)]])
    B, C, D = rng.standard_normal((2, 3)), rng.standard_normal((1, 2)), rng.standard_normal((1, 3))
    with pytest.warns(UserWarning, match="complex eigenvalues"):
        sf = to_standard_form(A, B, C, D)
    assert sf.form == "real-modal" and not sf.is_rc
    assert sf.C[0, 0] == pytest.approx(-1.0)
    mu = rng.standard_normal((40, 3))
    np.testing.assert_allclose(simulate_lti(A, B, C, D, mu)[0], simulate_lti(sf.A, sf.B, sf.C, sf.D, mu)[0], atol=1e-10)


def test_standard_form_negative_and_unobservable():
    with pytest.warns(UserWarning, match="not in \\(0, 1\\)"):
        sf = to_standard_form(np.diag([-0.5, 0.9]), np.ones((2, 1)), -np.ones((1, 2)), np.zeros((1, 1)))
    assert sf.form == "diagonal" and not sf.is_rc
    with pytest.raises(ValueError, match="do not reach the output.*lower the order"):
        to_standard_form(np.diag([0.5, 0.9]), np.ones((2, 1)), np.array([[1.0, 0.0]]), np.zeros((1, 1)))


def test_equivalent_circuit_values():
    m = _iso(25.0)
    ec = equivalent_circuit(m, np.array([0.2, 0.5, 0.8]))
    np.testing.assert_allclose(ec.tau_s, -1.0 / np.log([0.9, 0.99]), rtol=1e-12)
    # discharge R0: 0.01 below 0.6, + 0.01 (z - 0.6) above
    np.testing.assert_allclose(ec.r0_ohm[1], [0.01, 0.01, 0.01 + 0.01 * 0.2], rtol=1e-12)
    np.testing.assert_allclose(ec.r0_ohm[0], [0.012, 0.012, 0.012 + 0.01 * 0.2], rtol=1e-12)
    # branch 1, discharge: 0.004 + 0.002 (z - 0.3)+
    np.testing.assert_allclose(ec.r_ohm[0, 1], [0.004, 0.004 + 0.002 * 0.2, 0.004 + 0.002 * 0.5], rtol=1e-12)
    np.testing.assert_allclose(ec.c_farad, ec.tau_s[:, None, None] / ec.r_ohm)


def _test_at(temp, n=600, rng=None):
    rng = rng or np.random.default_rng(0)
    t = np.arange(float(n))
    i = np.repeat(rng.uniform(-2, 3, n // 20), 20)
    return make_test(t, i, np.full(n, 3.3), temperature_c=temp, initial_soc=0.7, capacity_ah=0.5)


def test_lpv_simulation_matches_standard_form_lti():
    m = _iso(25.0)
    lpv = from_isothermal([m])
    ocv = make_ocv_table([0.0, 1.0], 25.0, [3.0, 3.5])
    tst = _test_at(25.0)
    sim = simulate(lpv, tst, ocv)
    z = soc(tst)
    y_ref, x_ref = simulate_lti(m.A, m.B, m.C, m.D, np.asarray(scheduling_input(tst.current_a, z, KNOTS)))
    np.testing.assert_allclose(np.asarray(sim.overvoltage_v), np.asarray(y_ref[:, 0]), atol=1e-13)
    np.testing.assert_allclose(np.asarray(sim.states_v), np.asarray(x_ref), atol=1e-13)
    np.testing.assert_allclose(np.asarray(sim.voltage_v), 3.0 + 0.5 * z + np.asarray(y_ref[:, 0]), atol=1e-13)


def test_simulator_hand_computed_step():
    # 1-branch model, constant R0 and R1: V = OCV - R0 I - R1 I (1 - exp(-t/tau)), uneven steps
    lam = np.exp(-1.0 / 30.0)
    s1 = len(KNOTS) + 1
    B = np.zeros((1, 2 * s1))
    B[0, s1] = 0.02 * (1 - lam)
    D = np.zeros((1, 2 * s1))
    D[0, s1] = -0.01
    lpv = from_isothermal([IsothermalModel(25.0, 1.0, KNOTS, np.diag([lam]), B, -np.ones((1, 1)), D, "diagonal", np.ones(2))])
    t = np.concatenate([[0.0, 0.5], np.cumsum(np.full(40, 2.5)) + 0.5])
    i = np.where(t >= 0.5, 1.0, 0.0)
    tst = make_test(t, i, np.full_like(t, 3.2), temperature_c=25.0, initial_soc=0.8, capacity_ah=10.0)
    ocv = make_ocv_table([0.0, 1.0], 25.0, [3.3, 3.3])
    v = np.asarray(simulate(lpv, tst, ocv).voltage_v)
    on = t - 0.5
    expect = 3.3 - 0.01 * i - 0.02 * i * (1 - np.exp(-np.maximum(on, 0) / 30.0))
    np.testing.assert_allclose(v, expect, atol=1e-13)


def test_temperature_interpolation_and_errors():
    a, b = _iso(0.0, lam=(0.8, 0.98), r0=0.03), _iso(20.0, lam=(0.9, 0.99), r0=0.01)
    lin = from_isothermal([b, a], interpolation="linear")  # order does not matter
    r0, _, tau = lin.resistances(0.5, 10.0, 1)
    assert float(r0) == pytest.approx(0.02)
    tau_a, tau_b = -1 / np.log([0.8, 0.98]), -1 / np.log([0.9, 0.99])
    np.testing.assert_allclose(tau, np.exp(0.5 * (np.log(tau_a) + np.log(tau_b))), rtol=1e-12)
    # Arrhenius (default): log R and log tau linear in 1/T_K
    lpv = from_isothermal([b, a])
    u = (1 / 283.15 - 1 / 273.15) / (1 / 293.15 - 1 / 273.15)
    r0, _, tau = lpv.resistances(0.5, 10.0, 1)
    assert float(r0) == pytest.approx(np.exp((1 - u) * np.log(0.03) + u * np.log(0.01)), rel=1e-12)
    np.testing.assert_allclose(tau, np.exp((1 - u) * np.log(tau_a) + u * np.log(tau_b)), rtol=1e-12)
    ocv = make_ocv_table([0.0, 1.0], 25.0, [3.0, 3.5])
    with pytest.raises(LpvjaxError, match=r"temperature\(s\) \[30.0\] degC are outside the model's range \[0, 20\]"):
        simulate(lpv, _test_at(30.0), ocv)
    simulate(lpv, _test_at(30.0), ocv, extrapolate=True)
    with pytest.raises(Exception, match="outside the model's temperature grid"):
        jax.block_until_ready(lpv.resistances(0.5, 40.0, 1)[0])
    coarse = from_isothermal([a, b, _iso(40.0)], temperatures_c=[0.0, 40.0])
    assert coarse.log_tau.shape == (2, 2)
    with pytest.raises(LpvjaxError, match="same order and soc_knots"):
        bad = IsothermalModel(5.0, 1.0, np.array([0.5]), np.diag([0.9]), np.ones((1, 4)), -np.ones((1, 1)), np.ones((1, 4)), "diagonal", np.ones(2))
        from_isothermal([a, bad])


def test_arrhenius_interpolation_is_exact_for_arrhenius_parameters():
    ea_over_r = 3500.0  # K

    def scale(temp):
        return np.exp(ea_over_r * (1 / (temp + 273.15) - 1 / 298.15))

    models = [_iso(t, r0=0.01 * scale(t)) for t in (-10.0, 10.0, 40.0)]
    lpv = from_isothermal(models)
    z = np.linspace(0.1, 0.9, 9)
    for temp in (-3.0, 0.0, 25.0, 33.0):
        np.testing.assert_allclose(np.asarray(lpv.resistances(z, temp, 1)[0]),
                                   np.asarray(from_isothermal([_iso(temp, r0=0.01 * scale(temp))]).resistances(z, temp, 1)[0]),
                                   rtol=1e-12)


def test_node_coefficient_round_trip(rng):
    from lpvjax.model import coef_to_nodes, node_matrix, nodes_to_coef

    c = rng.standard_normal((3, len(KNOTS) + 1))
    v = np.asarray(coef_to_nodes(c, KNOTS))
    np.testing.assert_allclose(v, c @ node_matrix(KNOTS).T, atol=1e-14)
    np.testing.assert_allclose(np.asarray(nodes_to_coef(v, KNOTS)), c, atol=1e-13)


def test_negative_nodes_fall_back_to_linear():
    bad = _iso(0.0, r0=-0.001)
    with pytest.warns(UserWarning, match="not positive at every SoC node.*linear interpolation"):
        m = from_isothermal([bad, _iso(20.0)])
    assert m.interpolation == "linear"


def test_gradient_through_simulator():
    lpv = from_isothermal([_iso(25.0)])
    ocv = make_ocv_table([0.0, 1.0], 25.0, [3.0, 3.5])
    tst = _test_at(25.0, n=200)

    def loss(r0c):
        model = eqx.tree_at(lambda m: m.r0_coef, lpv, r0c)
        return (simulate(model, tst, ocv).voltage_v ** 2).sum()

    g = np.asarray(jax.grad(loss)(lpv.r0_coef))
    # d loss / d r0 coefficient by a central difference
    e = np.zeros(g.shape)
    e[0, 1, 0] = 1e-6
    fd = (loss(lpv.r0_coef + e) - loss(lpv.r0_coef - e)) / 2e-6
    assert g[0, 1, 0] == pytest.approx(float(fd), rel=1e-6)


def test_model_file_round_trip(tmp_path):
    lpv = from_isothermal([_iso(0.0, lam=(0.8, 0.98)), _iso(20.0)])
    p = save_model(lpv, tmp_path / "m.json", {"kind": "test"})
    back, meta = load_model(p)
    assert meta == {"kind": "test"}
    ocv = make_ocv_table([0.0, 1.0], 25.0, [3.0, 3.5])
    tst = _test_at(7.0)
    np.testing.assert_allclose(simulate(back, tst, ocv).voltage_v, simulate(lpv, tst, ocv).voltage_v, atol=1e-12, rtol=0)
    for f in ("log_tau", "r_coef", "r0_coef"):
        assert np.array_equal(np.asarray(getattr(back, f)), np.asarray(getattr(lpv, f)))


def test_model_file_errors(tmp_path):
    lpv = from_isothermal([_iso(20.0)])
    p = save_model(lpv, tmp_path / "m.json")
    doc = json.loads(p.read_text())
    doc["version"] = 99
    (tmp_path / "v.json").write_text(json.dumps(doc))
    with pytest.raises(ModelFileError, match="version 99, but this lpvjax reads version 1"):
        load_model(tmp_path / "v.json")
    doc["version"] = 1
    del doc["model"]["r0_coef"]
    (tmp_path / "f.json").write_text(json.dumps(doc))
    with pytest.raises(ModelFileError, match="'model.r0_coef' is missing"):
        load_model(tmp_path / "f.json")
    doc["model"]["r0_coef"] = np.asarray(lpv.r0_coef).tolist()
    del doc["model"]["soc_range"]
    (tmp_path / "s.json").write_text(json.dumps(doc))
    with pytest.raises(ModelFileError, match="'model.soc_range' is missing"):
        load_model(tmp_path / "s.json")
    (tmp_path / "x.json").write_text("{}")
    with pytest.raises(ModelFileError, match="not an lpvjax model file"):
        load_model(tmp_path / "x.json")
    with pytest.raises(ModelFileError, match="not found"):
        load_model(tmp_path / "nope.json")
