"""The batched, padded LTI simulation used by the order search and the fit RMS (lpvjax._lti)."""

import numpy as np

from lpvjax._lti import PAD_SAMPLES, _batched_outputs, lti_outputs


def _numpy_lti(A, B, C, D, mu, x0):
    """Plain NumPy oracle: x+ = A x + B mu, y = C x + D mu."""
    x, ys = np.array(x0, float), []
    for m in mu:
        ys.append(C @ x + D @ m)
        x = A @ x + B @ m
    return np.array(ys)


def _model(n, m, rng):
    A = np.diag(rng.uniform(0.5, 0.99, n))
    return A, rng.normal(size=(n, m)), -np.ones((1, n)), rng.normal(size=(1, m))


def test_lti_outputs_match_numpy_and_compile_once_per_size_class():
    rng = np.random.default_rng(0)
    lengths = (300, 1234, PAD_SAMPLES - 7)
    before = _batched_outputs._cache_size()  # other tests in this process may have compiled it already
    for n in (1, 2, 3):
        A, B, C, D = _model(n, 6, rng)
        mus = [rng.normal(size=(k, 6)) for k in lengths]
        x0s = [None, rng.normal(size=n), None]
        got = lti_outputs(A, B, C, D, mus, x0s)
        for g, mu, x0 in zip(got, mus, x0s):
            want = _numpy_lti(A, B, C, D, mu, np.zeros(n) if x0 is None else x0)
            assert g.shape == want.shape and np.allclose(g, want, rtol=1e-10, atol=1e-10)
    # orders 1-3 and three test lengths under one pad class: a single compiled program
    assert _batched_outputs._cache_size() - before <= 1
