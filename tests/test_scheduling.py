"""Scheduling input (paper section 4.1) and the persistence-of-excitation check."""

import numpy as np
import pytest

from lpvjax.errors import ExcitationError
from lpvjax.scheduling import (
    channel_names,
    check_excitation,
    hankel_gram,
    scheduling_input,
    spline_basis,
    validate_knots,
)


def test_spline_basis_and_mu_layout():
    z = np.array([0.05, 0.35, 0.9])
    knots = [0.2, 0.5]
    np.testing.assert_allclose(spline_basis(z, knots), [[0, 0], [0.15, 0], [0.7, 0.4]], atol=1e-15)
    i = np.array([2.0, -1.0, 0.0])
    mu = np.asarray(scheduling_input(i, z, knots))
    assert mu.shape == (3, 6)  # 2 (s + 1)
    # [u_c, p u_c, u_d, p u_d]
    np.testing.assert_allclose(mu[0], [0, 0, 0, 2, 0, 0], atol=1e-15)
    np.testing.assert_allclose(mu[1], [-1, -0.15, 0, 0, 0, 0], atol=1e-15)
    np.testing.assert_allclose(mu[2], 0, atol=0)
    assert channel_names(knots) == ["u_c", "L(0.2)*u_c", "L(0.5)*u_c", "u_d", "L(0.2)*u_d", "L(0.5)*u_d"]


def test_spline_gain_is_piecewise_linear():
    # b(z) = c0 + sum c_j L_j(z) interpolates a piecewise-linear function through the knots
    knots = np.array([0.2, 0.5, 0.8])
    c = np.array([1.0, 2.0, -3.0, 0.5])
    z = np.linspace(0, 1, 101)
    b = c[0] + spline_basis(z, knots) @ c[1:]
    slopes = np.diff(np.asarray(b)) / np.diff(z)
    expect = np.select([z[:-1] < 0.2 - 1e-12, z[:-1] < 0.5 - 1e-12, z[:-1] < 0.8 - 1e-12], [0, 2, -1], -0.5)
    np.testing.assert_allclose(slopes, expect, atol=1e-9)


def test_hankel_gram_matches_explicit(rng):
    w = rng.standard_normal((157, 4))
    for k in (1, 3, 8):
        j = len(w) - k + 1
        h = np.vstack([w[p : p + j].T for p in range(k)])
        np.testing.assert_allclose(hankel_gram(w, k), h @ h.T, rtol=1e-12, atol=1e-10)


def _profile(rng, n=6000):
    i = np.repeat(rng.uniform(-2.0, 3.0, n // 15), 15)
    z = np.linspace(0.95, 0.05, n)
    return i, z


def test_excited_input_passes(rng):
    i, z = _profile(rng)
    knots = [0.2, 0.4, 0.6, 0.8]
    rep = check_excitation(np.asarray(scheduling_input(i, z, knots)), 8, knots=knots, current_a=i, z=z)
    assert rep.ok and rep.rank == rep.size == 8 * 10
    assert np.isfinite(rep.condition_number)


def test_no_charging_above_knot(rng):
    i, z = _profile(rng)
    i = np.where(z > 0.8, np.abs(i), i)
    knots = [0.2, 0.5, 0.8]
    with pytest.raises(ExcitationError, match="no charging above SoC 0.8.*knot at 0.8 is not excited in the charge channel"):
        check_excitation(np.asarray(scheduling_input(i, z, knots)), 8, knots=knots, current_a=i, z=z)


def test_knots_below_data_are_collinear(rng):
    i, z = _profile(rng)
    z = 0.5 + 0.45 * (z - 0.05) / 0.9  # data only between 0.5 and 0.95
    knots = [0.2, 0.3, 0.7]
    with pytest.raises(ExcitationError, match=r"nearly collinear.*knots at 0.2, 0.3 give splines that differ by a constant"):
        check_excitation(np.asarray(scheduling_input(i, z, knots)), 4, knots=knots, current_a=i, z=z)


def test_constant_current_is_not_exciting():
    n = 3000
    i = np.full(n, 1.0)
    mu = np.stack([i, i * np.linspace(0, 1, n) ** 0], axis=1) * [1.0, 2.0]
    with pytest.raises(ExcitationError, match="nearly collinear"):
        check_excitation(mu, 4)
    # a single channel that never changes cannot excite several block rows
    with pytest.raises(ExcitationError, match="varies too little in time"):
        check_excitation(i[:, None], 4)
    rep = check_excitation(i[:, None], 4, raise_on_failure=False)
    assert not rep.ok and rep.rank < rep.size


def test_too_few_samples():
    with pytest.raises(ExcitationError, match="too few"):
        check_excitation(np.ones((10, 2)), 4)


def test_validate_knots():
    np.testing.assert_allclose(validate_knots([0.1, 0.5]), [0.1, 0.5])
    with pytest.raises(ValueError, match="strictly inside"):
        validate_knots([10, 50])
    with pytest.raises(ValueError, match="increasing"):
        validate_knots([0.5, 0.2])


def test_host_and_device_paths_of_the_spline_functions_agree():
    """numpy in, numpy out (no device program per record length); JAX in, JAX out; same values."""
    import jax
    import jax.numpy as jnp

    from lpvjax.scheduling import spline_design

    rng = np.random.default_rng(3)
    z, i, knots = rng.uniform(0.0, 1.0, 50), rng.normal(0.0, 3.0, 50), np.array([0.2, 0.5, 0.8])
    host_d, host_mu = spline_design(z, knots), scheduling_input(i, z, knots)
    dev_d, dev_mu = spline_design(jnp.asarray(z), knots), scheduling_input(jnp.asarray(i), jnp.asarray(z), knots)
    assert type(host_d) is np.ndarray and type(host_mu) is np.ndarray
    assert isinstance(dev_d, jax.Array) and isinstance(dev_mu, jax.Array)
    np.testing.assert_allclose(host_d, np.asarray(dev_d), rtol=0, atol=0)
    np.testing.assert_allclose(host_mu, np.asarray(dev_mu), rtol=0, atol=1e-15)
    traced = jax.jit(lambda i, z: scheduling_input(i, z, knots))(i, z)  # inside jitted code: the JAX path
    np.testing.assert_allclose(host_mu, np.asarray(traced), rtol=0, atol=1e-15)
