"""Simulation of an LTI state-space model on the scheduling input (jitted).

``x[k+1] = A x[k] + B mu[k]``, ``y[k] = C x[k] + D mu[k]`` from ``x[0] = x0``.
The scan carries one array (the state); shapes are static, so a model is
compiled once per data length and reused.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._recurrence import linear_scan


@jax.jit
def simulate_lti(
    A: ArrayLike, B: ArrayLike, C: ArrayLike, D: ArrayLike, mu: ArrayLike, x0: ArrayLike | None = None
) -> tuple[Float[Array, "N l"], Float[Array, "N n"]]:
    """Output (N, l) and states (N, n) of an LTI model driven by ``mu`` (N, m) from ``x0``."""
    A, B, C, D, mu = (jnp.asarray(x, jnp.float64) for x in (A, B, C, D, mu))
    x0 = jnp.zeros(A.shape[0]) if x0 is None else jnp.asarray(x0, jnp.float64)
    bu = mu @ B.T  # (N, n): the input term, computed outside the loop
    xs = linear_scan(A, bu, x0, matrix=True)
    return xs @ C.T + mu @ D.T, xs
