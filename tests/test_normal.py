"""The per-test normal equations against the dense Jacobian, and the solver built on them
against optimistix's own Levenberg-Marquardt."""

import equinox as eqx
import jax
import lineax as lx
import numpy as np
import optimistix as optx
import pytest
from jax.flatten_util import ravel_pytree
from test_refine import OCV, _perturbed, _tests, _truth

from lpvjax._effect_names import EFFECT_NAMES
from lpvjax._normal import NormalLevenbergMarquardt, normal_equations
from lpvjax._response import make_batch, make_problem, problem_residuals, to_params
from lpvjax.effects import ExtendedModel, effect_class
from lpvjax.model import LPVModel


@eqx.filter_jit
def _dense(free, prob):
    """The oracle: cost, J^T r and J^T J from the dense forward-mode Jacobian."""
    flat, unravel = ravel_pytree(free)
    res = lambda v: problem_residuals(unravel(v), prob)
    r, jac = res(flat), jax.jacfwd(res)(flat)
    return 0.5 * r @ r, jac.T @ r, jac.T @ jac


def _check(free, prob):
    cost, grad, hess = (np.asarray(x) for x in eqx.filter_jit(normal_equations)(free, prob))
    c0, g0, h0 = (np.asarray(x) for x in _dense(free, prob))
    assert hess.shape == h0.shape and np.abs(h0).max() > 0
    np.testing.assert_allclose(cost, c0, rtol=1e-12)
    np.testing.assert_allclose(grad, g0, rtol=1e-9, atol=1e-10 * np.abs(g0).max())
    np.testing.assert_allclose(hess, h0, rtol=1e-9, atol=1e-10 * np.abs(h0).max())


@pytest.mark.parametrize("interpolation", ["arrhenius", "linear"])
def test_plain_model_matches_dense_jacobian(interpolation):
    t = _truth()
    truth = LPVModel(t.temperatures_c, t.knots, t.log_tau, t.r_coef, t.r0_coef, interpolation)
    tests = _tests(truth, [0.0, 12.0, 30.0], n=600)  # 12 degC lies between the knots
    start = _perturbed(truth)
    batch = make_batch(tests, OCV, [1.0, 0.5, 2.0], False, start)
    free, prob = make_problem(to_params(start, len(tests)), batch, OCV, smooth_soc=0.1,
                              smooth_temperature=0.1, fit_initial_state=True)
    free = eqx.tree_at(lambda p: p.x0, free, free.x0 + 0.3)
    _check(free, prob)


def test_every_effect_matches_dense_jacobian():
    truth = _truth()
    tests = _tests(truth, [0.0, 30.0], n=600)
    start = _perturbed(truth)
    effects = tuple(effect_class(name).starts(start)[0] for name in EFFECT_NAMES)
    model = ExtendedModel(start, effects)
    batch = make_batch(tests, OCV, None, False, model)
    params = to_params(model, len(tests))
    free, prob = make_problem(params, batch, OCV, fit_initial_state=True)
    _check(free, prob)
    # effects only, one of them frozen: the frozen parameters are no unknowns
    free, prob = make_problem(params, batch, OCV, fit_base=False,
                              free_effects=[k % 2 == 0 for k in range(len(effects))])
    _check(free, prob)


def test_same_iterates_as_optimistix_levenberg_marquardt():
    truth = _truth()
    tests = _tests(truth, [0.0, 30.0], n=1500)
    start = _perturbed(truth)
    free, prob = make_problem(to_params(start, 2), make_batch(tests, OCV, None, False, start), OCV)
    dense = optx.LevenbergMarquardt(rtol=1e-8, atol=1e-8, linear_solver=lx.Normal(lx.Cholesky()))
    ours = NormalLevenbergMarquardt(prob, rtol=1e-8, atol=1e-8)
    out = []
    for solver in (dense, ours):
        sol = optx.least_squares(problem_residuals, solver, free, args=prob, max_steps=6, throw=False)
        out.append((ravel_pytree(sol.value)[0], int(sol.stats["num_steps"])))
    (a, na), (b, nb) = out
    assert na == nb == 6
    assert float(np.abs(np.asarray(a - ravel_pytree(free)[0])).max()) > 1e-2  # it moved
    np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-7, atol=1e-9)


def test_the_stall_test_ends_the_solve_after_patience_small_steps():
    """``ftol`` counts accepted steps that lower the cost by at most ``ftol`` of it; ``patience``
    of them in a row end the solve, on the iterate of an unstalled solve at that step."""
    truth = _truth()
    tests = _tests(truth, [0.0, 30.0], n=1500)
    free, prob = make_problem(to_params(_perturbed(truth), 2), make_batch(tests, OCV, None, False, truth), OCV)

    def solve(max_steps, **kw):
        solver = NormalLevenbergMarquardt(prob, rtol=1e-12, atol=1e-12, **kw)
        sol = optx.least_squares(problem_residuals, solver, free, args=prob, max_steps=max_steps, throw=False)
        return ravel_pytree(sol.value)[0], int(sol.stats["num_steps"]), sol.result

    # ftol = 1: every accepted step after the first counts as stalled
    y2, n2, res2 = solve(20, ftol=1.0, patience=2)
    assert res2 == optx.RESULTS.successful
    y_ref, n_ref, _ = solve(n2)  # the same number of steps without the stall test
    np.testing.assert_allclose(np.asarray(y2), np.asarray(y_ref), rtol=1e-12, atol=1e-14)
    assert n2 >= 3, n2  # the first accepted step never counts, then two stalled ones
    y3, n3, _ = solve(20, ftol=1.0, patience=3)
    assert n3 > n2
    # ftol = 0 (the default of the solver) switches it off: the Cauchy test alone decides
    _, n0, res0 = solve(n3)
    assert n0 == n3 and res0 == optx.RESULTS.nonlinear_max_steps_reached
    for bad in ({"ftol": -1.0}, {"patience": 0}, {"patience": 2.5}):
        with pytest.raises(ValueError, match="ftol|patience"):
            NormalLevenbergMarquardt(prob, rtol=1e-8, atol=1e-8, **bad)


def test_second_refine_of_same_shapes_compiles_nothing():
    """A second ``refine`` on tests of the same shapes (other data, another start) reuses every
    compiled program: the solver's static parts hash the same from call to call."""
    from test_subspace import CompileCounter

    from lpvjax.refine import refine

    truth = _truth()
    refine(_perturbed(truth), _tests(truth, [0.0, 30.0], n=800, seed=1), OCV, max_steps=3)
    with CompileCounter() as cc:
        refine(_perturbed(truth, 1.1, 0.9), _tests(truth, [0.0, 30.0], n=800, seed=2), OCV, max_steps=3)
    assert cc.names == [], f"recompiled: {cc.names}"
