"""Simulation of an LTI state-space model on the scheduling input (jitted).

``x[k+1] = A x[k] + B mu[k]``, ``y[k] = C x[k] + D mu[k]`` from ``x[0] = x0``.
The scan carries one array (the state); shapes are static, so a model is
compiled once per data length and reused.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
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


#: Test lengths are padded to a multiple of this many samples, and orders to a multiple of
#: :data:`PAD_STATES`, so that :func:`lti_outputs` compiles once per size class, not per test.
PAD_SAMPLES = 4096
PAD_STATES = 4


@jax.jit
def _batched_outputs(A: Array, B: Array, C: Array, D: Array, mu: Array, x0: Array) -> Array:
    return jax.vmap(lambda m, x: simulate_lti(A, B, C, D, m, x)[0])(mu, x0)


def lti_outputs(
    A: ArrayLike, B: ArrayLike, C: ArrayLike, D: ArrayLike, mus: Sequence[ArrayLike],
    x0s: Sequence[ArrayLike | None] | None = None,
) -> list[np.ndarray]:
    """Outputs (N_j, l) of one LTI model driven by each ``mus[j]`` (N_j, m) from ``x0s[j]`` (default 0).

    All tests run in one batched, jitted scan.  Lengths are zero-padded to a
    multiple of :data:`PAD_SAMPLES` (padding after a test's end cannot change
    its outputs) and the state to a multiple of :data:`PAD_STATES` (extra
    states with zero dynamics, input and output), so the program is compiled
    once per size class instead of once per test length and model order.
    """
    A, B, C, D = (np.asarray(x, np.float64) for x in (A, B, C, D))
    mus = [np.asarray(m, np.float64) for m in mus]
    n, npad = A.shape[0], -(-max(A.shape[0], 1) // PAD_STATES) * PAD_STATES
    Ap = np.zeros((npad, npad))
    Ap[:n, :n] = A
    Bp = np.zeros((npad, B.shape[1]))
    Bp[:n] = B
    Cp = np.zeros((C.shape[0], npad))
    Cp[:, :n] = C
    length = -(-max(m.shape[0] for m in mus) // PAD_SAMPLES) * PAD_SAMPLES
    mu = np.zeros((len(mus), length, B.shape[1]))
    x0 = np.zeros((len(mus), npad))
    for j, m in enumerate(mus):
        mu[j, : m.shape[0]] = m
        if x0s is not None and x0s[j] is not None:
            x0[j, :n] = np.asarray(x0s[j], np.float64)
    y = np.asarray(_batched_outputs(Ap, Bp, Cp, D, mu, x0))
    return [y[j, : m.shape[0]] for j, m in enumerate(mus)]
