"""Identification that survives electrochemical data: excitation, physical models, the knee, divergence.

Oracles: scipy's NNLS for the active-set solver, a known RC truth for the
standard-form fit, and a PyBaMM DFN campaign (the model class lpvjax fits is
not the truth there) for the end-to-end checks.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import lpvjax
from lpvjax._recurrence import linear_recurrence
from lpvjax.errors import ExcitationError, LpvjaxError
from lpvjax.physical import bound_eigenvalues, fit_standard_form, nnls_gram
from lpvjax.scheduling import check_excitation, scheduling_input
from lpvjax.subspace import SubspaceWarning, identify
from lpvjax.trim import knee, trim


def test_nnls_gram_matches_scipy(rng):
    """Random right-hand sides (about half the bounds active) and solutions that are mostly
    positive with a few bounds active (the standard-form fits: the warm start's case)."""
    from scipy.optimize import nnls

    for _ in range(10):
        a = rng.standard_normal((80, 15))
        b = rng.standard_normal(80)
        np.testing.assert_allclose(nnls_gram(a.T @ a, a.T @ b), nnls(a, b)[0], atol=1e-9)
    for _ in range(20):
        a = rng.standard_normal((150, 60))
        x = rng.uniform(0.1, 1.0, 60)
        x[rng.choice(60, 6, replace=False)] *= -1.0
        b = a @ x + 0.05 * rng.standard_normal(150)
        want = nnls(a, b)[0]
        assert 0 < np.sum(want == 0) < 20
        np.testing.assert_allclose(nnls_gram(a.T @ a, a.T @ b), want, atol=1e-9)


def test_bound_eigenvalues_reports_what_moved():
    lam, notes = bound_eigenvalues(np.array([0.5, 0.999, 1.002]), 1.0, 0.2, 100.0)
    assert lam[0] == 0.5 and lam[1] == lam[2] == pytest.approx(np.exp(-1.0 / 100.0))
    assert len(notes) == 2 and "integrator or unstable" in notes[1] and "bound 100 s" in notes[1]


#: A known two-branch standard-form truth: knots, eigenvalues, node values of B and D per direction.
KNOTS = np.array([0.3, 0.6])
LAM = np.array([0.8, 0.98])
B_NODES = [(np.array([2.0, 2.5, 3.0]) * 1e-3, np.array([1.5, 2.0, 2.2]) * 1e-3),
           (np.array([4.0, 3.0, 3.5]) * 1e-4, np.array([3.0, 2.0, 2.5]) * 1e-4)]
D_NODES = (-np.array([30.0, 25.0, 28.0]) * 1e-3, -np.array([35.0, 30.0, 31.0]) * 1e-3)


def _rc_data(rng, lam, knots, b_nodes, d_nodes, n=6000, noise=1e-4):
    """Over-voltage of a known standard-form model (node values -> coefficients) on a random profile."""
    from lpvjax.model import node_matrix

    minv = np.linalg.inv(node_matrix(knots))
    i = np.repeat(rng.uniform(-3, 3, n // 20) * (rng.random(n // 20) > 0.3), 20)
    z = 0.9 - np.cumsum(np.maximum(i, 0)) * 0.7 / np.sum(np.maximum(i, 0))
    mu = np.asarray(scheduling_input(i, z, knots))
    B = np.stack([np.concatenate([minv @ bn[0], minv @ bn[1]]) for bn in b_nodes])
    D = np.concatenate([minv @ d_nodes[0], minv @ d_nodes[1]])[None, :]
    x = linear_recurrence(lam[:, None], (mu @ B.T).T)[:, :-1]
    y = -x.sum(0) + mu @ D[0] + noise * rng.standard_normal(n)
    return mu, y, B, D


def test_standard_form_fit_recovers_a_known_rc_model(rng):
    knots, lam, b_nodes, d_nodes = KNOTS, LAM, B_NODES, D_NODES
    mu, y, B, D = _rc_data(rng, lam, knots, b_nodes, d_nodes)
    fit = fit_standard_form([(mu, y)], lam, knots, smooth=None)
    assert fit.moved == ()
    np.testing.assert_allclose(fit.D, D, atol=2e-4)
    np.testing.assert_allclose(fit.B, B, atol=2e-4)


def test_standard_form_fit_holds_negative_nodes_and_says_so(rng):
    knots, lam, d_nodes = KNOTS, LAM, D_NODES
    # the slow branch's charge gain is truly negative at one node: unconstrained LS follows it
    b_nodes = [B_NODES[0], (np.array([4.0, -3.0, 3.5]) * 1e-4, B_NODES[1][1])]
    mu, y, _, _ = _rc_data(rng, lam, knots, b_nodes, d_nodes)
    fit = fit_standard_form([(mu, y)], lam, knots, smooth=None)
    assert len(fit.moved) >= 1 and any("R_2 (charge) at SoC node 0.6" in m for m in fit.moved)
    from lpvjax.model import node_matrix

    M = node_matrix(knots)
    s1 = knots.size + 1
    for k in range(2):
        for d in range(2):
            assert np.all(M @ fit.B[k, d * s1:(d + 1) * s1] / (1 - lam[k]) > 0)
        assert np.all(-(M @ fit.D[0, k * s1:(k + 1) * s1]) > 0)
    # optimality: no better than the unconstrained fit, no worse than a feasible point built
    # from it (its negative node held at the same floor, the initial state zero)
    free = fit_standard_form([(mu, y)], lam, knots, floor_fraction=None, smooth=None)
    assert free.moved == () and free.sse <= fit.sse
    minv = np.linalg.inv(M)
    b_alt = free.B.copy()
    nodes = M @ b_alt[1, :s1]
    nodes[1] = fit_nodes = (M @ fit.B[1, :s1])[1]
    b_alt[1, :s1] = minv @ nodes
    assert fit_nodes == pytest.approx(float(fit.moved[0].split("kept at ")[1].split(" ohm")[0]) * (1 - lam[1]), rel=1e-2)
    x = linear_recurrence(lam[:, None], (mu @ b_alt.T).T)[:, :-1]
    sse_alt = float(np.sum((y - (-x.sum(0) + mu @ free.D[0])) ** 2))
    assert fit.sse <= sse_alt


def test_smoothness_holds_an_unexcited_node_near_its_neighbours(rng):
    # the default smoothness keeps the fit at the truth where the data see every node, and
    # keeps a node the data never reach (charging only above SoC 0.45) near its neighbour
    knots, lam, b_nodes, d_nodes = KNOTS, LAM, B_NODES, D_NODES
    mu, y, B, D = _rc_data(rng, lam, knots, b_nodes, d_nodes)
    fit = fit_standard_form([(mu, y)], lam, knots)
    np.testing.assert_allclose(fit.D, D, atol=1e-3)
    from lpvjax.model import node_matrix

    M = node_matrix(knots)
    z = 0.9 - np.arange(y.size) * 0.7 / y.size
    low_charge = (z < 0.45) & (mu[:, 0] < 0)
    mu2, y2 = mu.copy(), y.copy()
    mu2[low_charge, :3] = 0.0  # no charging below 0.45: the charge node at 0.3 is barely seen
    plain = fit_standard_form([(mu2, y2)], lam, knots, smooth=None, floor_fraction=None)
    smooth = fit_standard_form([(mu2, y2)], lam, knots)
    r0_plain, r0_smooth = -(M @ plain.D[0, :3]), -(M @ smooth.D[0, :3])
    assert abs(r0_smooth[0] - r0_smooth[1]) <= abs(r0_plain[0] - r0_plain[1]) + 1e-12


def _collapsing_test(knee_at: bool):
    n = 4000
    t = np.arange(n, dtype=float)
    i = np.where((t // 50) % 2 == 0, 2.3, 0.0)
    i[:100] = 0.0
    q = 2.3
    z = 0.9 - np.concatenate([[0.0], np.cumsum(i[:-1])]) / 3600 / q
    ocv = lpvjax.make_ocv_table(np.linspace(0, 1, 101), 25.0, 3.2 + 0.1 * np.linspace(0, 1, 101))
    v = 3.2 + 0.1 * z - 0.03 * i
    if knee_at:
        v = v - np.where(z < z.min() + 0.05, 0.4 * (i > 0) * (z.min() + 0.05 - z) / 0.05, 0.0)
    test = lpvjax.make_test(t, i, v, temperature_c=25.0, initial_soc=0.9, capacity_ah=q, source="knee.csv")
    return test, ocv


def test_knee_is_found_and_trimmed_at_a_segment_start():
    test, ocv = _collapsing_test(True)
    k = knee(test, ocv)
    assert k is not None and 0 < k.index < test.n_samples and k.peak_mv > 2 * k.reference_mv
    assert test.current_a[k.index - 1] == 0.0 and test.current_a[k.index] > 0  # just after a rest
    short = trim(test, k)
    assert short.n_samples == k.index and "knee.csv: trimmed the last" in k.describe()
    plain, ocv = _collapsing_test(False)
    assert knee(plain, ocv) is None and trim(plain, None) is plain


def test_ill_conditioned_gram_is_a_note_and_unexcited_channel_an_error(rng):
    # every channel varies and none is collinear with another, but the second is the first one
    # delayed by a sample: the block-Hankel Gram is singular without any channel being unexcited
    n = 6000
    u1 = np.repeat(rng.uniform(-2, 2, n // 5 + 1), 5)[: n + 1]
    mu = np.stack([u1[1:], u1[:-1], rng.standard_normal(n)], axis=1)
    rep = check_excitation(mu, 20)
    assert rep.ok and rep.notes and "regularises" in rep.notes[0] and rep.rank < rep.size
    with pytest.raises(ExcitationError, match="stay nearly constant"):
        check_excitation(np.ones((3000, 1)), 10)


def test_subspace_regularises_inputs_that_are_only_too_smooth(rng):
    # two inputs that differ at every sample, but one is the other delayed by a sample: the
    # block-Hankel rows coincide (a Gram that is singular), the inputs are not collinear
    n = 5000
    u1 = np.repeat(rng.standard_normal(n // 5 + 1), 5)[: n + 1]
    u = np.stack([u1[1:], u1[:-1]], axis=1)
    x = linear_recurrence(0.9, u @ [0.5, 0.2])[:-1]
    y = x + 0.2 * u[:, 0] + 1e-3 * rng.standard_normal(n)
    with pytest.warns(SubspaceWarning, match="regularised"):
        res = identify(u, y, order=1, block_rows=10)
    assert abs(float(np.asarray(res.A)[0, 0]) - 0.9) < 0.02
    with pytest.raises(lpvjax.SubspaceError):
        identify(u, y, order=1, block_rows=10, regularise=False)


def test_diverging_simulation_names_test_and_time():
    c = lpvjax.synthetic.make_campaign((25.0,), validate_temperatures=())
    test = c.tests[0]
    m = lpvjax.synthetic.true_model(temperatures=(25.0,))
    bad = m.__class__(m.temperatures_c, m.knots, m.log_tau, m.r_coef * 1e4, m.r0_coef, m.interpolation, m.soc_range)
    with pytest.raises(LpvjaxError, match=r"step_25C.csv: the simulated voltage leaves the physical range .* at t = "):
        lpvjax.simulate(bad, test, c.ocv)


# --------------------------------------------------------------------------
# a PyBaMM DFN campaign: the model class is not the truth


@pytest.fixture(scope="module")
def dfn_campaign():
    pytest.importorskip("pybamm")
    from lpvjax.synthetic.dfn import Protocol, make_physics_campaign

    protocols = (
        Protocol("step", (10.0, 30.0), options=dict(start_soc=0.9, end_soc=0.3, durations_s=(10.0, 120.0),
                                                     zone_rest_s=300.0)),
        Protocol("pulse", (30.0,), options=dict(start_soc=0.9, end_soc=0.6, discharge_c_rates=(2.0, 3.0),
                                                charge_c_rates=(2.0, 3.0), pulses_per_zone=8)),
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return make_physics_campaign(protocols=protocols, seed=11, dt_s=1.0)


def test_physics_campaign_bad_settings_name_the_fix():
    pytest.importorskip("pybamm")
    from lpvjax.synthetic.dfn import PhysicsCampaignError, Protocol, make_physics_campaign

    with pytest.raises(PhysicsCampaignError, match="'NoSuchCell' is not a PyBaMM parameter set"):
        make_physics_campaign(parameter_set="NoSuchCell")
    with pytest.raises(PhysicsCampaignError, match="protocol kind 'walk'"):
        make_physics_campaign(protocols=(Protocol("walk", (25.0,)),))
    with pytest.raises(PhysicsCampaignError, match="noise levels"):
        make_physics_campaign(voltage_noise_v=-1.0)


def test_the_variants_parameter_values_build_with_the_installed_pybamm():
    """The hysteresis variant adds parameters Prada2013 lacks (PyBaMM 26.12 changed how)."""
    pybamm = pytest.importorskip("pybamm")
    from lpvjax.synthetic.dfn import _parameter_values

    pv, options = _parameter_values("Prada2013", "hysteresis", 0.02, 0.0)
    assert options["open-circuit potential"] == ("single", "one-state hysteresis")
    assert pv["Positive particle lithiation hysteresis decay rate"] == 10.0
    assert pv["Initial hysteresis state in positive electrode"] == 0.0
    # the two branches sit hysteresis_v apart around the base OCP
    sto = pybamm.Scalar(0.5)
    gap = pv.evaluate(pv["Positive electrode delithiation OCP [V]"](sto)) - pv.evaluate(
        pv["Positive electrode lithiation OCP [V]"](sto))
    assert float(gap) == pytest.approx(0.02, abs=1e-12)
    pv, _ = _parameter_values("Prada2013", "entropic", 0.02, 2e-4)
    assert "Positive electrode OCP entropic change [V.K-1]" in pv.keys()


@pytest.mark.slow
def test_dfn_campaign_fits_with_defaults_and_models_are_physical(dfn_campaign):
    c = dfn_campaign
    assert [t.role for t in c.tests] == ["fit", "fit", "validate"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fit = lpvjax.fit_campaign(c)
    for r in fit.isothermal:
        ec = lpvjax.equivalent_circuit(r.model, np.linspace(0, 1, 51))
        assert np.all(ec.r0_ohm > 0) and np.all(ec.r_ohm > 0) and np.all((ec.tau_s > 0) & np.isfinite(ec.tau_s))
        assert np.all(np.abs(r.model.eigenvalues) < 1)
    scores = lpvjax.validate_campaign(fit.model, c)
    by = {s.file: s.rms_mv for s in scores}
    # the paper's M1 figures for real A123 data at 25-35 degC are 8-13 mV; a DFN cell is no harder
    assert by["step_30C.csv"] < 12.0 and by["step_10C.csv"] < 25.0
    assert by["pulse_30C.csv"] < 3 * by["step_30C.csv"]
    # the DFN's charge-transfer over-voltage grows less than linearly with current: the default fit
    # finds a Butler-Volmer part of R0 (lpvjax.kinetics), and the 2-3 C pulses, above every fit
    # test's current, are predicted far better than by the model linear in current
    assert isinstance(fit.model, lpvjax.ExtendedModel) and fit.model.effect_names == ("current_dependent_resistance",)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        linear = lpvjax.fit_campaign(c, kinetics=False)
    lin = {s.file: s.rms_mv for s in lpvjax.validate_campaign(linear.model, c)}
    assert by["pulse_30C.csv"] < 0.7 * lin["pulse_30C.csv"], (by, lin)


def test_time_split_and_leave_one_temperature_out_on_a_known_cell():
    from lpvjax.holdout import leave_one_temperature_out, time_split

    c = lpvjax.synthetic.make_campaign((15.0, 25.0, 35.0), validate_temperatures=(), seed=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rows, model = time_split(c, 0.6, order=2)
        loto = leave_one_temperature_out(c, order=2)
    assert [r.file for r in rows] == ["step_15C.csv", "step_25C.csv", "step_35C.csv"]
    for r in rows:
        # fitted part at the 1 mV noise floor; the rest reaches SoC the fit never saw
        assert r.fit_rms_mv < 1.5 and r.extrapolated_soc and np.isfinite(r.heldout_rms_mv)
        assert r.heldout_rms_mv > r.fit_rms_mv
    assert model.soc_range[0] > 0.3  # fitted on the first 60 % only
    # 25 degC held out and predicted through the Arrhenius interpolation of the truth's own class
    assert [r.file for r in loto] == ["step_25C.csv"] and loto[0].heldout_rms_mv < 5.0
    with pytest.raises(LpvjaxError, match="fraction"):
        time_split(c, 1.5)


def test_branch_filter_matches_the_sequential_recursion(rng):
    from lpvjax.physical import branch_filter

    mu, lam = rng.normal(size=(3001, 4)), np.array([0.3, 0.97, 0.99995])
    x, ref = np.zeros((3, 4)), np.zeros((3, 4, 3001))
    for t in range(3001):  # the oracle: x_0 = 0, x_{t+1} = lam x_t + mu_t
        ref[..., t] = x
        x = lam[:, None] * x + mu[t]
    np.testing.assert_allclose(branch_filter(mu, lam), ref, rtol=0, atol=1e-11 * np.abs(ref).max())


@pytest.mark.parametrize("a_shape", [(3, 1), (3, 1001), ()])
def test_linear_recurrence_constant_and_per_sample_coefficients_match_the_loop(rng, a_shape):
    """The constant-coefficient sweep (last axis of length 1, or a scalar) and the general one."""
    from lpvjax._recurrence import linear_recurrence

    a = rng.uniform(0.2, 0.9999, size=a_shape)
    b, x0 = rng.normal(size=(3, 1001)), rng.normal(size=3)
    ab = np.broadcast_to(a, b.shape)
    ref = np.zeros((3, 1002))
    ref[:, 0] = x0
    for k in range(1001):
        ref[:, k + 1] = ab[:, k] * ref[:, k] + b[:, k]
    got = linear_recurrence(a, b, x0)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    np.testing.assert_allclose(linear_recurrence(a, b, 0.0)[:, 1:], linear_recurrence(a, b, x0)[:, 1:] -
                               ab.cumprod(axis=1) * x0[:, None], rtol=0, atol=1e-12 * np.abs(ref).max())


def test_time_split_with_an_effect_added_on_the_fitted_parts_predicts_the_rest_of_a_hysteretic_cell():
    """A cell with LFP hysteresis (known truth): the plain model fitted on the first 60 % of each test
    misses the hysteresis offset in the rest; adding ``hysteresis`` on the same first 60 % (repair,
    joint refit) predicts the unseen rest better; an unknown effect name fails before any fitting."""
    from lpvjax.holdout import time_split
    from lpvjax.synthetic import Effects

    c = lpvjax.synthetic.make_campaign((25.0,), validate_temperatures=(), effects=Effects.only("hysteresis"), seed=4,
                                       dt_s=2.0, noise_std=1e-4)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plain, _ = time_split(c, 0.6, order=2, kinetics=False)
        rep, model = time_split(c, 0.6, order=2, kinetics=False, add_effects=("hysteresis",))
    assert [e.name for e in model.effects] == ["hysteresis"]
    # the truth's own class: the fitted parts reach the 0.1 mV noise (5.8 mV without the effect), and
    # the unseen rest, which reaches lower SoC, falls from about 32 to about 2.5 mV
    assert rep[0].fit_rms_mv < 0.2 < plain[0].fit_rms_mv, (plain, rep)
    assert rep[0].heldout_rms_mv < 0.25 * plain[0].heldout_rms_mv, (plain, rep)
    with pytest.raises(LpvjaxError, match="unknown effect"):
        time_split(c, 0.6, add_effects=("hysterisis",))
    with pytest.raises(LpvjaxError, match="more than once"):
        time_split(c, 0.6, add_effects=("hysteresis", "hysteresis"))
