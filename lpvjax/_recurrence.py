"""A vectorised linear recurrence (no Python loop over samples, nothing to compile)."""

from __future__ import annotations

import numpy as np


def linear_recurrence(a: np.ndarray, b: np.ndarray, x0: np.ndarray | float = 0.0) -> np.ndarray:
    """Solve ``x_0 = x0``, ``x_{k+1} = a_k x_k + b_k`` for ``k = 0..n-1``; returns x, shape (..., n+1).

    ``a`` and ``b`` have shape (..., n) (broadcast against each other), ``x0``
    shape (...) or scalar.  The affine maps are composed by a log-depth
    prefix scan (``ceil(log2 n)`` vectorised passes), so there is no Python
    loop over samples; with ``|a_k| <= 1`` it is as accurate as the
    sequential loop (a few ulps of the result's scale).
    """
    a, b = np.broadcast_arrays(np.asarray(a, np.float64), np.asarray(b, np.float64))
    A, B = a.copy(), b.copy()
    n = A.shape[-1]
    d = 1
    while d < n:
        # prefix k := (map k) o (prefix k-d), for all k >= d at once
        B[..., d:] = A[..., d:] * B[..., :-d] + B[..., d:]
        A[..., d:] = A[..., d:] * A[..., :-d]
        d *= 2
    x0 = np.broadcast_to(np.asarray(x0, np.float64), A.shape[:-1])
    return np.concatenate([x0[..., None], A * x0[..., None] + B], axis=-1)


