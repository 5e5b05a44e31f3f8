"""The linear recurrence ``x[k+1] = a_k x[k] + b_k``: the one RC-branch recursion of the package.

Every simulator of the package runs it: the LPV response and its
sensitivities (:mod:`lpvjax._sensitivity`), the spline-coefficient simulator
(:mod:`lpvjax.simulate`), the effects' extra branches and thermal state
(:mod:`lpvjax.effects`) and the LTI simulator (:mod:`lpvjax._lti`), all
through :func:`linear_scan` (JAX, jittable, differentiable).
:func:`linear_recurrence` is its host-side numpy form (a vectorised prefix
scan, for the synthetic truth and the physical fits).
"""

from __future__ import annotations

import jax
import numpy as np
from jaxtyping import Array, ArrayLike


def linear_scan(a: ArrayLike, b: ArrayLike, x0: ArrayLike, *, matrix: bool = False) -> Array:
    """States ``x[0], ..., x[N-1]`` of ``x[k+1] = a_k x[k] + b_k`` from ``x[0] = x0``, shape ``b.shape``.

    Row ``k`` of the result is the state sample ``k`` starts from (before its
    input ``b_k`` acts), in the units of ``x0`` and ``b`` (volts for an RC
    branch: ``a_k = exp(-dt_k / tau)``, ``b_k = R (1 - a_k) i_k``).  One
    ``lax.scan`` carrying one array of ``x0``'s shape.

    ``a``: per-sample factors (N, ...) applied elementwise, broadcast against the
    state (RC branches, a diagonal model, a stacked sensitivity state); or, with
    ``matrix=True``, one constant matrix (n, n) applied as ``a @ x`` (an LTI model).
    """
    if matrix:

        def step(x, bk):
            return a @ x + bk, x

        _, xs = jax.lax.scan(step, x0, b)
        return xs

    def step(x, inp):
        ak, bk = inp
        return ak * x + bk, x

    _, xs = jax.lax.scan(step, x0, (a, b))
    return xs


def linear_recurrence(a: np.ndarray, b: np.ndarray, x0: np.ndarray | float = 0.0) -> np.ndarray:
    """Solve ``x_0 = x0``, ``x_{k+1} = a_k x_k + b_k`` for ``k = 0..n-1``; returns x, shape (..., n+1).

    ``a`` and ``b`` have shape (..., n) (broadcast against each other), ``x0``
    shape (...) or scalar.  The affine maps are composed by a log-depth
    prefix scan (``ceil(log2 n)`` vectorised passes), so there is no Python
    loop over samples; with ``|a_k| <= 1`` it is as accurate as the
    sequential loop (a few ulps of the result's scale).  An ``a`` whose last axis has
    length 1 is one coefficient for the whole recurrence (an RC branch at a fixed
    sampling period): the composed map over ``d`` steps is then the scalar ``a^d``, and
    only ``b`` is swept (the same arithmetic, without the coefficient arrays).
    """
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    shape = np.broadcast_shapes(a.shape, b.shape)
    n = shape[-1]
    B = np.array(np.broadcast_to(b, shape), order="C")  # the sweep runs along the last axis
    constant = a.ndim == 0 or a.shape[-1] == 1
    A = np.broadcast_to(a, shape[:-1] + (1,)).copy() if constant else np.array(np.broadcast_to(a, shape), order="C")
    power = A.copy() if constant else None
    d = 1
    while d < n:
        # prefix k := (map k) o (prefix k-d), for all k >= d at once
        if constant:
            B[..., d:] += power * B[..., :-d]
            power = power * power
        else:
            B[..., d:] = A[..., d:] * B[..., :-d] + B[..., d:]
            A[..., d:] = A[..., d:] * A[..., :-d]
        d *= 2
    x0 = np.broadcast_to(np.asarray(x0, np.float64), shape[:-1])
    if constant:
        if not np.any(x0):
            return np.concatenate([x0[..., None], B], axis=-1)
        A = A ** np.arange(1, n + 1)  # the composed coefficient a^(k+1) that multiplies x0
    return np.concatenate([x0[..., None], A * x0[..., None] + B], axis=-1)
