"""Refinement: analytic sensitivities against autodiff, recovery of a known model, failure handling."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lpvjax._sensitivity import _scan, isothermal_response
from lpvjax.data import make_test, soc
from lpvjax.errors import LpvjaxError
from lpvjax.model import LPVModel
from lpvjax.ocv import make_ocv_table
import lpvjax
from lpvjax.refine import (
    TAU_CAP_FACTOR,
    RefineOptions,
    Status,
    default_tau_cap_s,
    local_parameters,
    make_batch,
    refine,
    to_model,
    to_params,
)
from lpvjax.rests import longest_rest_s
from lpvjax.simulate import lpv_overvoltage, sample_periods, simulate

KNOTS = np.array([0.3, 0.6])
OCV = make_ocv_table([0.0, 1.0], 25.0, [3.1, 3.5])


def _truth() -> LPVModel:
    """Two temperature knots, two branches, SoC- and direction-dependent resistances."""
    s1 = len(KNOTS) + 1
    log_tau = np.log([[20.0, 150.0], [12.0, 100.0]])
    base = np.array([1.0, 0.5, -0.4])[None, None, None, :]  # spline coefficients shape
    r = np.array([[0.006, 0.009], [0.003, 0.004]])[:, :, None, None] * np.array([1.1, 1.0])[None, None, :, None] * base
    r0 = np.array([0.02, 0.01])[:, None, None] * np.array([1.2, 1.0])[None, :, None] * base[0, 0]
    assert r.shape == (2, 2, 2, s1) and r0.shape == (2, 2, s1)
    return LPVModel(jnp.array([0.0, 30.0]), jnp.asarray(KNOTS), jnp.asarray(log_tau), jnp.asarray(r), jnp.asarray(r0))


def _tests(model, temps, n=3000, noise=2e-4, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for k, temp in enumerate(temps):
        t = np.arange(float(n))
        mean = 0.6 * 3600 * 2.0 / n  # net discharge, SoC 0.9 -> ~0.3 over the test
        i = mean + np.repeat(rng.uniform(-3.0, 3.0, n // 25), 25)
        i[:100] = 0.0
        probe = make_test(t, i, np.full(n, 3.3), temperature_c=temp, initial_soc=0.9, capacity_ah=2.0)
        v = np.asarray(simulate(model, probe, OCV).voltage_v) + noise * rng.standard_normal(n)
        out.append(make_test(t, i, v, temperature_c=temp, initial_soc=0.9, capacity_ah=2.0, source=f"t{k}.csv"))
    return out


def test_response_matches_simulator_and_autodiff():
    model = _truth()
    tests = _tests(model, [0.0, 12.0])
    batch = make_batch(tests, OCV, None, False, model)
    theta = local_parameters(to_params(model, 2), batch)
    y = jax.vmap(isothermal_response)(theta, batch.dt, batch.current, batch.h)
    for e, t in enumerate(tests):
        ref, _ = lpv_overvoltage(model, jnp.asarray(sample_periods(t.time_s)), jnp.asarray(t.current_a),
                                 jnp.asarray(soc(t)), jnp.asarray(t.temperature_c), jnp.zeros(2))
        np.testing.assert_allclose(np.asarray(y[e]), np.asarray(ref), atol=1e-13)
    # the analytic JVP equals autodiff of the plain recursion
    th = jax.tree.map(lambda a: a[1], theta)
    th = (th[0], th[1], th[2], jnp.array([0.01, -0.005]))
    args = (batch.dt[1], batch.current[1], batch.h[1])
    j_auto = jax.jacfwd(lambda p: _scan(p, *args, False)[0])(th)
    j_custom = jax.jacfwd(lambda p: isothermal_response(p, *args))(th)
    for a, b in zip(j_auto, j_custom):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), atol=1e-12 * float(jnp.max(jnp.abs(a))) + 1e-15)


def test_node_parameterisation_round_trip():
    model = _truth()
    back = to_model(to_params(model, 1), model)
    np.testing.assert_allclose(np.asarray(back.r_coef), np.asarray(model.r_coef), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(np.asarray(back.r0_coef), np.asarray(model.r0_coef), rtol=1e-12, atol=1e-15)


def _perturbed(model, f_tau=1.25, f_r=0.85):
    return eqx.tree_at(lambda m: (m.log_tau, m.r_coef, m.r0_coef), model,
                       (model.log_tau + np.log(f_tau), model.r_coef * f_r, model.r0_coef * (2 - f_r)))


def test_refine_recovers_known_model():
    truth = _truth()
    tests = _tests(truth, [0.0, 30.0])
    start = _perturbed(truth)
    before = [np.asarray(x).copy() for x in (start.log_tau, start.r_coef)]
    res = refine(start, tests, OCV, max_steps=60, fit_initial_state=True)
    assert res.status == "converged", res.status
    # the input model is untouched
    np.testing.assert_array_equal(np.asarray(start.log_tau), before[0])
    np.testing.assert_array_equal(np.asarray(start.r_coef), before[1])
    np.testing.assert_allclose(np.exp(np.asarray(res.model.log_tau)), np.exp(np.asarray(truth.log_tau)), rtol=0.02)
    z = jnp.linspace(0.25, 0.85, 13)
    for d in (0, 1):
        r0_fit = np.asarray(res.model.resistances(z, 0.0, d)[0])
        r0_true = np.asarray(truth.resistances(z, 0.0, d)[0])
        np.testing.assert_allclose(r0_fit, r0_true, rtol=0.01)
    assert np.all(res.rms_after_mv < 0.25) and np.all(res.rms_before_mv > 2.0)
    assert res.cost_after < res.cost_before


def test_unconverged_solve_keeps_best_and_says_so():
    truth = _truth()
    tests = _tests(truth, [0.0], n=1500)
    start = _perturbed(truth)
    res = refine(start, tests, OCV, max_steps=2)
    assert res.status == "max-steps" and res.n_steps == 2 and not res.converged
    # two LM steps from a perturbed start make real progress (not only the fallback's "no worse")
    assert res.cost_after < 0.9 * res.cost_before
    assert res.status is Status.MAX_STEPS and res.message == "max-steps" and res.status.improved
    # the same call through an options object, a keyword overriding one of its fields, and a progress callback
    seen = []
    again = refine(start, tests, OCV, options=RefineOptions(max_steps=5, smooth_soc=2e-3), max_steps=2,
                   progress=lambda step, cost: seen.append((step, cost)))
    assert again.status is Status.MAX_STEPS and again.n_steps == 2
    assert again.cost_after == pytest.approx(refine(start, tests, OCV, max_steps=2, smooth_soc=2e-3).cost_after)
    assert seen and all(np.isfinite(c) for _, c in seen)
    with pytest.raises(TypeError):
        refine(start, tests, OCV, max_step=2)  # a misspelt option is not silently ignored


@pytest.mark.parametrize("max_steps", [3, 11, 60])  # inside one reporting chunk, across two, to convergence
def test_a_reported_solve_takes_the_same_steps_and_reports_every_one(max_steps):
    """refine(progress=...) steps in compiled chunks without a host callback (so that the persistent
    cache keeps them); it must take the very steps of the silent solve (optimistix's loop)."""
    import importlib

    chunk = importlib.import_module("lpvjax.refine").REPORT_CHUNK
    assert 3 < chunk < 11
    truth = _truth()
    tests = _tests(truth, [0.0, 30.0], n=1500)
    start = _perturbed(truth)
    silent = refine(start, tests, OCV, max_steps=max_steps, fit_initial_state=True)
    seen = []
    heard = refine(start, tests, OCV, max_steps=max_steps, fit_initial_state=True,
                   progress=lambda step, cost: seen.append((step, cost)))
    assert heard.status == silent.status and heard.n_steps == silent.n_steps
    assert heard.cost_after == silent.cost_after
    for a, b in zip(jax.tree.leaves(heard.model), jax.tree.leaves(silent.model)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert [k for k, _ in seen] == list(range(heard.n_steps))  # every step, in order, once
    if max_steps == 60:
        assert heard.status == "converged" and heard.n_steps > chunk  # the chunks went on after the first


@pytest.mark.parametrize("max_steps", [3, 40])
def test_the_solve_takes_optimistix_least_squares_own_steps(max_steps):
    """refine's solve steps optimistix's loop itself (so that it can report without a host callback):
    the oracle is optimistix.least_squares with the same solver."""
    import importlib

    import optimistix as optx

    r = importlib.import_module("lpvjax.refine")
    truth = _truth()
    tests = _tests(truth, [0.0, 30.0], n=1500)
    start = _perturbed(truth)
    batch = make_batch(tests, OCV, None, False, start)
    params0, prob = r.make_problem(r.to_params(start, len(tests)), batch, OCV, smooth_soc=1e-3,
                                   smooth_temperature=1e-3, fit_initial_state=True, fit_base=True)
    solver = r.NormalLevenbergMarquardt(prob, rtol=1e-4, atol=1e-6, ftol=1e-6, patience=3)
    sol = optx.least_squares(r.problem_residuals, solver, params0, args=prob, options={"jac": "fwd"},
                             max_steps=max_steps, throw=False)
    for report in (None, lambda step, cost: None):
        y, result, n = r._solve(solver, params0, prob, max_steps, report)
        assert n == int(sol.stats["num_steps"]) and result == sol.result
        for a, b in zip(jax.tree.leaves(y), jax.tree.leaves(sol.value)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_the_reporting_solve_holds_no_host_callback():
    """A compiled program with a host callback is never written to JAX's persistent cache."""
    import importlib

    r = importlib.import_module("lpvjax.refine")
    truth = _truth()
    tests = _tests(truth, [0.0], n=600)
    params_all = r.to_params(truth, len(tests))
    batch = make_batch(tests, OCV, None, False, truth)
    params0, prob = r.make_problem(params_all, batch, OCV, smooth_soc=1e-3, smooth_temperature=1e-3,
                                   fit_initial_state=False, fit_base=True)
    solver = r.NormalLevenbergMarquardt(prob, rtol=1e-6, atol=1e-9)
    state, stop, result = r._lm_init(solver, params0, prob)
    text = r._lm_chunk.lower(solver, params0, state, stop, result, jnp.array(0), jnp.array(5), prob,
                             r.REPORT_CHUNK).as_text()
    assert "while" in text and "callback" not in text


def test_status_is_a_string_enumeration():
    assert Status.CONVERGED == "converged" and f"{Status.NO_IMPROVEMENT}" == "no-improvement"
    assert str(Status.FAILED) == "failed" and Status("max-steps") is Status.MAX_STEPS
    assert [s.improved for s in Status] == [True, True, False, False]
    assert lpvjax.Status is Status and lpvjax.RefineOptions is RefineOptions
    assert RefineOptions().with_(max_steps=3) == RefineOptions(max_steps=3)


def test_a_time_constant_cap_holds_the_refit_below_it():
    """``max_tau_s`` caps every branch time constant (the truth's slow branch is 150 s at 0 degC);
    a cap that does not bind changes nothing, and ``"auto"`` sets it from the data."""
    truth = _truth()
    tests = _tests(truth, [0.0, 30.0])
    free = refine(_perturbed(truth), tests, OCV, max_steps=40)  # the default: no cap
    capped = refine(_perturbed(truth), tests, OCV, max_steps=40, max_tau_s=80.0)
    loose = refine(_perturbed(truth), tests, OCV, max_steps=40, max_tau_s=1e4)
    auto = refine(_perturbed(truth), tests, OCV, max_steps=40, max_tau_s="auto")
    tau_free, tau_capped = np.exp(np.asarray(free.model.log_tau)), np.exp(np.asarray(capped.model.log_tau))
    assert tau_free.max() == pytest.approx(150.0, rel=0.05)
    assert tau_capped.max() <= 80.0 * 1.05 and tau_capped.max() >= 80.0 * 0.9  # held at the cap, not far below
    assert capped.cost_after > 2.0 * free.cost_after  # the cap binds: the truth's 150 s branch fits better
    assert capped.tau_cap_s == 80.0 and capped.at_tau_cap >= 1 and free.tau_cap_s == np.inf and free.at_tau_cap == 0
    np.testing.assert_allclose(np.asarray(loose.model.log_tau), np.asarray(free.model.log_tau), rtol=1e-10)
    # "auto": twice the longer of the longest rest and the start's slowest time constant
    start_slowest = 1.25 * float(np.exp(np.max(np.asarray(truth.log_tau))))
    assert auto.tau_cap_s == pytest.approx(TAU_CAP_FACTOR * max(longest_rest_s(tests), start_slowest), rel=1e-12)
    assert auto.tau_cap_s == pytest.approx(default_tau_cap_s(_perturbed(truth), tests), rel=1e-12)
    assert auto.at_tau_cap == 0  # above the truth's 150 s: it does not bind
    np.testing.assert_allclose(np.asarray(auto.model.log_tau), np.asarray(free.model.log_tau), rtol=1e-10)


def test_a_bad_stall_setting_is_an_error_naming_it():
    for bad, name in (({"ftol": -1e-6}, "ftol"), ({"ftol": float("nan")}, "ftol"), ({"ftol": "1e-6"}, "ftol"),
                      ({"max_tau_s": 0.0}, "max_tau_s"), ({"max_tau_s": float("inf")}, "max_tau_s"),
                      ({"max_tau_s": True}, "max_tau_s"), ({"max_tau_s": "600"}, "max_tau_s"),
                      ({"patience": 0}, "patience"), ({"patience": 2.5}, "patience"), ({"patience": True}, "patience")):
        with pytest.raises(LpvjaxError, match=f"RefineOptions: {name}=.* is invalid"):
            RefineOptions(**bad)
        with pytest.raises(LpvjaxError, match=name):
            RefineOptions().with_(**bad)
    assert RefineOptions(ftol=0.0, patience=1).ftol == 0.0


def test_refine_bad_input():
    truth = _truth()
    tests = _tests(truth, [0.0], n=600)
    with pytest.raises(LpvjaxError, match="weights has 2 entries for 1 tests"):
        refine(truth, tests, OCV, weights=[1.0, 1.0])
    hot = [eqx.tree_at(lambda t: t.temperature_c, tests[0], 45.0)]
    with pytest.raises(LpvjaxError, match=r"\[45.0\] degC are outside the model's range \[0, 30\]"):
        refine(truth, hot, OCV)
    with pytest.raises(LpvjaxError, match="no tests"):
        refine(truth, [], OCV)
    narrow = make_ocv_table([0.5, 1.0], 25.0, [3.3, 3.5])
    with pytest.raises(LpvjaxError, match="outside the OCV table's SoC range"):
        refine(truth, tests, narrow)


def test_soc_outside_identified_range():
    t = _truth()
    narrow = LPVModel(t.temperatures_c, t.knots, t.log_tau, t.r_coef, t.r0_coef, "arrhenius", (0.5, 0.95))
    tests = _tests(_truth(), [0.0], n=3000)  # SoC 0.9 -> ~0.3
    with pytest.raises(LpvjaxError, match=r"t0.csv, sample \d+: SoC 0.4\d+ is outside the SoC range the model was identified on \[0.500, 0.950\]"):
        refine(narrow, tests, OCV)
    with pytest.raises(LpvjaxError, match="outside the SoC range the model was identified on"):
        simulate(narrow, tests[0], OCV)
    simulate(narrow, tests[0], OCV, extrapolate=True)
