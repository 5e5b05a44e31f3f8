"""Gauss-Newton normal equations of the refinement residuals, assembled test by test.

The refinement residual (:func:`lpvjax._response.residuals`) stacks every
test's sample errors and a few hundred smoothness penalties.  A test's
errors depend on the free parameters ``y`` (P of them, several hundred) only
through its *local* parameters ``u_e``: the time constants, node resistances
and initial states at its own temperature plus the effects' parameters
(``p_u`` numbers, a few dozen).  So its Jacobian factors as
``J_e = A_e K_e`` with ``A_e = d r_e / d u_e`` (N_e x p_u, from the analytic
forward sensitivities of :mod:`lpvjax._sensitivity`) and
``K_e = d u_e / d y`` (p_u x P, the interpolation over temperature), and

    J^T J = sum_e K_e^T (A_e^T A_e) K_e + J_p^T J_p,
    J^T r = sum_e K_e^T (A_e^T r_e)     + J_p^T r_p.

That costs ``sum_e N_e p_u^2`` flops, against ``N P^2`` for the dense
``J^T J`` that a generic least-squares solver forms (and ``N P`` memory for a
dense ``J``: 250 MB for the demo campaign): a step of the joint refinement
becomes a few scans and one Cholesky factorisation of a P x P matrix.

:class:`NormalLevenbergMarquardt` is optimistix's Levenberg-Marquardt
(:class:`optimistix.AbstractGaussNewton` with the classical trust region),
whose damped Newton step solves ``(J^T J + lambda I) dy = -J^T r`` from these
normal equations (:class:`NormalDampedNewton`): the same iterates as
``optimistix.LevenbergMarquardt`` with ``lineax.Normal(lineax.Cholesky())``,
without the dense Jacobian.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, Float, PyTree

from ._response import (
    Problem,
    RefineParams,
    full_params,
    local_parameters,
    penalty_residuals,
    sample_scale,
    signals,
    test_response,
)

__all__ = ["NormalDampedNewton", "NormalLevenbergMarquardt", "normal_equations", "value_and_jacfwd"]


def value_and_jacfwd(f: Callable[[Array], Array], x: Float[Array, " p"]) -> tuple[Array, Array]:
    """``(f(x), J)`` with ``J[..., a] = d f(x)[...] / d x[a]`` (as ``jax.jacfwd``), from one
    forward pass: the JVPs of the unit vectors, vmapped, share the primal computation."""
    push = lambda t: jax.jvp(f, (x,), (t,))
    return jax.vmap(push, out_axes=(None, -1))(jnp.eye(x.shape[0], dtype=x.dtype))


def _local_vector(params: RefineParams, prob: Problem) -> Float[Array, "n_e p_u"]:
    """Every test's local parameters, flattened: its ``(log_tau, R, R0, x0)`` at its temperature
    (see :func:`lpvjax._response.local_parameters`), then the effects' inexact arrays."""
    theta = local_parameters(params, prob.batch)
    n_e = theta[0].shape[0]
    eff = ravel_pytree(eqx.filter(tuple(params.effects), eqx.is_inexact_array))[0]
    parts = [t.reshape(n_e, -1) for t in theta] + [jnp.broadcast_to(eff, (n_e, eff.shape[0]))]
    return jnp.concatenate(parts, axis=1)


def normal_equations(
    free: RefineParams, prob: Problem
) -> tuple[Float[Array, ""], Float[Array, " P"], Float[Array, "P P"]]:
    """``(cost, J^T r, J^T J)`` of :func:`lpvjax._response.problem_residuals` at ``free``.

    ``cost`` is ``sum(r**2) / 2``; gradient and Gauss-Newton matrix are with respect to
    ``ravel_pytree(free)``.  Exact (the same numbers as from the dense Jacobian, to rounding),
    assembled per test as the module docstring says.
    """
    flat, unravel = ravel_pytree(free)

    def params_of(v):
        return full_params(unravel(v), prob)

    params = params_of(flat)  # the local-parameter shapes and the effects' static parts
    # the shapes of one test's local parameters, to rebuild them from a flat vector
    theta0 = jax.tree.map(lambda x: x[0], local_parameters(params, prob.batch))
    sizes = [t.size for t in theta0]
    eff_arrays, eff_static = eqx.partition(tuple(params.effects), eqx.is_inexact_array)
    _, eff_unravel = ravel_pytree(eff_arrays)

    def test_residual(u, sig, y, scale):
        cuts = [sum(sizes[:i]) for i in range(1, len(sizes) + 1)]
        pieces = jnp.split(u, cuts)
        theta = tuple(p.reshape(t.shape) for p, t in zip(pieces[:-1], theta0))
        effects = eqx.combine(eff_unravel(pieces[-1]), eff_static)
        return (test_response(theta, sig, effects, prob.ocv) - y) * scale

    def value_and_jacobian(u, sig, y, scale):
        return value_and_jacfwd(lambda w: test_residual(w, sig, y, scale), u)

    b = prob.batch
    u, k = value_and_jacfwd(lambda v: _local_vector(params_of(v), prob), flat)  # (n_e, p_u), (n_e, p_u, P)
    r, a = jax.vmap(value_and_jacobian)(u, signals(b), b.y, sample_scale(b))  # (n_e, N), (n_e, N, p_u)
    ata = jnp.einsum("enu,env->euv", a, a)
    atr = jnp.einsum("enu,en->eu", a, r)
    hess = jnp.einsum("eup,euv,evq->pq", k, ata, k)
    grad = jnp.einsum("eup,eu->p", k, atr)

    def penalties(v):
        return penalty_residuals(params_of(v), prob.smooth_soc, prob.smooth_temperature, prob.log_tau_max)

    rp, jp = value_and_jacfwd(penalties, flat)  # (n_p,), (n_p, P)
    hess = hess + jp.T @ jp
    grad = grad + jp.T @ rp
    cost = 0.5 * (jnp.sum(r**2) + jnp.sum(rp**2))
    return cost, grad, hess


class _NormalState(eqx.Module):
    template: PyTree[Array]
    grad: Float[Array, " P"]
    hessian: Float[Array, "P P"]


class NormalDampedNewton(optx.AbstractDescent):
    """The damped Newton (Levenberg-Marquardt) step ``-(J^T J + lambda I)^{-1} J^T r``, with
    ``lambda = 1 / step_size``, from :func:`normal_equations` (Cholesky factorisation).

    ``prob`` is the problem whose residuals the solve minimises (the ``args`` of the solve)."""

    prob: Problem

    def init(self, y: PyTree[Array], f_info_struct: Any) -> _NormalState:
        del f_info_struct
        n = ravel_pytree(y)[0].shape[0]
        template = jax.tree.map(jnp.zeros_like, y)
        return _NormalState(template, jnp.zeros(n), jnp.zeros((n, n)))

    def query(self, y: PyTree[Array], f_info: Any, state: _NormalState) -> _NormalState:
        del f_info
        _, grad, hess = normal_equations(y, self.prob)
        return _NormalState(state.template, grad, hess)

    def step(self, step_size: Array, state: _NormalState) -> tuple[PyTree[Array], optx.RESULTS]:
        positive = step_size > jnp.finfo(step_size.dtype).eps
        lm = jnp.where(positive, 1.0 / jnp.where(positive, step_size, 1.0), jnp.finfo(step_size.dtype).max)
        n = state.grad.shape[0]
        op = lx.MatrixLinearOperator(state.hessian + lm * jnp.eye(n), lx.positive_semidefinite_tag)
        sol = lx.linear_solve(op, state.grad, lx.Cholesky(), throw=False)
        _, unravel = ravel_pytree(state.template)
        return jax.tree.map(jnp.negative, unravel(sol.value)), optx.RESULTS.promote(sol.result)


def _quiet(**kw) -> None:
    """The silent ``verbose`` hook (one function, so that the compiled solve is reused)."""


class NormalLevenbergMarquardt(optx.AbstractGaussNewton):
    """Levenberg-Marquardt for :func:`lpvjax._response.problem_residuals` whose damped Newton step
    comes from the per-test normal equations (:class:`NormalDampedNewton`).

    Besides optimistix's Cauchy test (every parameter *and every residual* moved by less than
    ``atol + rtol |.|``: on a campaign of 1e5 samples the residual part can take dozens of steps
    that lower the cost by a few parts in a million), the solve stops when ``patience``
    accepted steps in a row each lowered the cost by at most ``ftol`` of it (a stall test on
    the cost, as in MINPACK's ``ftol``; ``ftol = 0`` switches it off).

    Args:
        prob: the problem (also to be passed as the solve's ``args``).
        rtol, atol: optimistix's Cauchy termination tolerances.
        ftol, patience: the stall test on the cost (relative decrease per accepted step, and
            how many such steps in a row end the solve).
        verbose: a ``**kwargs`` callable, called every step as optimistix's ``verbose`` hooks
            are (see :class:`optimistix.LevenbergMarquardt`), or ``False`` for none.
    """

    rtol: float
    atol: float
    ftol: float
    patience: int = eqx.field(static=True)
    norm: Callable[[PyTree], Array]
    descent: NormalDampedNewton
    search: optx.ClassicalTrustRegion
    verbose: Callable[..., None]

    def __init__(self, prob: Problem, rtol: float, atol: float, verbose: Callable[..., None] | bool = False,
                 *, ftol: float = 0.0, patience: int = 3):
        if not (callable(verbose) or verbose is False):
            raise TypeError("verbose must be a **kwargs callable or False.")
        if not ftol >= 0.0:
            raise ValueError(f"ftol must be >= 0 (0 switches the stall test off), got {ftol!r}.")
        if isinstance(patience, bool) or not isinstance(patience, int) or patience < 1:
            raise ValueError(f"patience must be a positive integer, got {patience!r}.")
        self.rtol = rtol
        self.atol = atol
        self.ftol = ftol
        self.patience = patience
        self.norm = optx.max_norm
        self.descent = NormalDampedNewton(prob)
        self.search = optx.ClassicalTrustRegion()
        self.verbose = verbose if callable(verbose) else _quiet

    # The state is optimistix's, paired with the count of accepted steps in a row that stalled.

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        return super().init(fn, y, args, options, f_struct, aux_struct, tags), jnp.array(0)

    def step(self, fn, y, args, options, state, tags):
        inner, stalled = state
        y_new, new, aux = super().step(fn, y, args, options, inner, tags)
        accepted = new.num_accepted_steps > inner.num_accepted_steps
        loss_old, loss_new = (0.5 * sum(jnp.sum(r ** 2) for r in jax.tree.leaves(s.f_info.residual))
                              for s in (inner, new))
        # the first accepted step compares with optimistix's zero placeholder: never a stall
        small = (inner.num_accepted_steps > 0) & (loss_old - loss_new <= self.ftol * loss_new)
        stalled = jnp.where(accepted, jnp.where(small, stalled + 1, 0), stalled)
        stop = (self.ftol > 0) & (stalled >= self.patience)
        new = eqx.tree_at(lambda s: s.terminate, new, new.terminate | stop)
        return y_new, (new, stalled), aux

    def terminate(self, fn, y, args, options, state, tags):
        return super().terminate(fn, y, args, options, state[0], tags)

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return super().postprocess(fn, y, aux, args, options, state[0], tags, result)
