"""The candidate scoring's projected normal equations against the explicit projection."""

import equinox as eqx
import jax
import numpy as np
from jax.flatten_util import ravel_pytree
from test_refine import OCV, _perturbed, _tests, _truth

from lpvjax._response import make_problem, problem_residuals
from lpvjax._scoring import _Linearisation, _projected_normal
from lpvjax.effects import effect_class


def test_projected_normal_equals_the_explicit_projection():
    truth = _truth()
    start = _perturbed(truth)
    lin = _Linearisation(start, _tests(truth, [0.0, 30.0], n=800), OCV)
    effect = effect_class("hysteresis").starts(start)[0]
    params = eqx.tree_at(lambda p: p.effects, lin.params, (effect,))
    free, prob = make_problem(params, lin.batch, OCV, fit_base=False, free_effects=[True])
    x, unravel = ravel_pytree(free)
    x = x + 0.1  # away from the start
    cost, a, g, uw = (np.asarray(t) for t in _projected_normal(x, unravel, prob, lin.u))
    # the oracle: project the residual and every Jacobian column explicitly
    u = np.asarray(lin.u)
    res = lambda v: problem_residuals(unravel(v), prob)
    w, jac = np.asarray(res(x)), np.asarray(jax.jacfwd(res)(x))
    p = np.eye(u.shape[0]) - u @ u.T
    r, jp = p @ w, p @ jac
    assert u.shape[1] > 5 and np.linalg.norm(r) < 0.99 * np.linalg.norm(w)  # the projection matters
    np.testing.assert_allclose(cost, r @ r, rtol=1e-9)
    np.testing.assert_allclose(a, jp.T @ jp, rtol=1e-8, atol=1e-10 * np.abs(jp.T @ jp).max())
    np.testing.assert_allclose(g, jp.T @ r, rtol=1e-8, atol=1e-10 * np.abs(jp.T @ r).max())
    np.testing.assert_allclose(uw, u.T @ w, rtol=1e-10, atol=1e-12 * np.abs(u.T @ w).max())
