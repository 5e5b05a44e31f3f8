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


#: Block length of the constant-coefficient sweep: within a block the states are one product
#: with the ``(L, L)`` Toeplitz matrix of powers ``a^(i-j)``, the block ends a short recurrence.
SWEEP_BLOCK = 32


def _doubling(a: np.ndarray, B: np.ndarray) -> np.ndarray:
    """States ``x_1 .. x_n`` of ``x_{k+1} = a x_k + B_k`` from ``x_0 = 0``, one coefficient ``a``
    (shape (..., 1)) per recurrence: ``ceil(log2 n)`` doubling passes (overwrites ``B``)."""
    n = B.shape[-1]
    power = a.copy()
    d = 1
    while d < n:
        # prefix k := (map k) o (prefix k-d), for all k >= d at once
        B[..., d:] += power * B[..., :-d]
        power = power * power
        d *= 2
    return B


def _sweep_constant(a: np.ndarray, B: np.ndarray) -> np.ndarray:
    """:func:`_doubling` by blocks of :data:`SWEEP_BLOCK` samples (``B``: (..., n), C order).

    The zero-start states of every block are ``B_block @ T`` with ``T[j, i] = a^(i-j)``
    (``i >= j``), one matrix product per recurrence; the state entering block ``p`` is
    ``c_p = a^L c_{p-1} + s_{p-1}`` (``s`` a block's last zero-start state), a recurrence
    ``L`` times shorter; ``x_{pL+i+1} = a^(i+1) c_p + s_{p,i}``.  The same sums as the
    sequential loop to rounding (every power has ``|a| <= 1`` for a stable branch), with one
    pass over the data instead of ``log2 n``.
    """
    n = B.shape[-1]
    L = SWEEP_BLOCK
    if n <= 4 * L:
        return _doubling(a, B)
    nb = -(-n // L)
    lead = B.shape[:-1]
    blocks = np.zeros(lead + (nb * L,))
    blocks[..., :n] = B
    blocks = blocks.reshape(lead + (nb, L))
    lag = np.arange(L)[None, :] - np.arange(L)[:, None]  # i - j
    apow = a[..., :1] ** np.arange(L + 1)  # (..., L + 1): a^0 .. a^L
    toeplitz = np.where(lag >= 0, apow[..., np.maximum(lag, 0)], 0.0)  # (..., L, L)
    s = np.matmul(blocks, toeplitz)  # (..., nb, L) zero-start states within each block
    carry = np.zeros(lead + (nb,))
    carry[..., 1:] = _doubling(apow[..., L:], np.ascontiguousarray(s[..., :-1, L - 1]))
    s += carry[..., None] * apow[..., None, 1:]
    return s.reshape(lead + (nb * L,))[..., :n]


def linear_recurrence(a: np.ndarray, b: np.ndarray, x0: np.ndarray | float = 0.0) -> np.ndarray:
    """Solve ``x_0 = x0``, ``x_{k+1} = a_k x_k + b_k`` for ``k = 0..n-1``; returns x, shape (..., n+1).

    ``a`` and ``b`` have shape (..., n) (broadcast against each other), ``x0``
    shape (...) or scalar.  The affine maps are composed by a log-depth
    prefix scan (``ceil(log2 n)`` vectorised passes), so there is no Python
    loop over samples; with ``|a_k| <= 1`` it is as accurate as the
    sequential loop (a few ulps of the result's scale).  An ``a`` whose last axis has
    length 1 is one coefficient for the whole recurrence (an RC branch at a fixed
    sampling period): the record is then swept by blocks (:func:`_sweep_constant`, one
    matrix product per block row instead of ``log2 n`` passes).
    """
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    shape = np.broadcast_shapes(a.shape, b.shape)
    n = shape[-1]
    B = np.array(np.broadcast_to(b, shape), order="C")  # the sweep runs along the last axis
    constant = a.ndim == 0 or a.shape[-1] == 1
    x0 = np.broadcast_to(np.asarray(x0, np.float64), shape[:-1])
    if constant:
        A = np.broadcast_to(a, shape[:-1] + (1,)).copy()
        B = _sweep_constant(A, B)
        if not np.any(x0):
            return np.concatenate([x0[..., None], B], axis=-1)
        A = A ** np.arange(1, n + 1)  # the composed coefficient a^(k+1) that multiplies x0
        return np.concatenate([x0[..., None], A * x0[..., None] + B], axis=-1)
    A = np.array(np.broadcast_to(a, shape), order="C")
    d = 1
    while d < n:
        B[..., d:] = A[..., d:] * B[..., :-d] + B[..., d:]
        A[..., d:] = A[..., d:] * A[..., :-d]
        d *= 2
    return np.concatenate([x0[..., None], A * x0[..., None] + B], axis=-1)
