"""Isothermal test response with analytic forward sensitivities (``jax.custom_jvp``).

For one test at one temperature the LPV over-voltage is, with node basis
``h_t`` (direction one-hot times the SoC hat functions, shape (2, s+1)):

    x_k[t+1] = lam_k[t] x_k[t] + (1 - lam_k[t]) i_t <h_t, Rn_k>,   lam_k[t] = exp(-dt_t / tau_k)
    y[t]     = -sum_k x_k[t] - i_t <h_t, R0n>

The parameters are ``theta = (log_tau (n,), Rn (n, 2, s+1), R0n (2, s+1), x0 (n,))``,
optionally with a fifth entry ``dlt (N, n)``: per-sample shifts of the log
time constants (``tau_k[t] = exp(log_tau_k + dlt[t, k])``, e.g. SoC-dependent
time constants, :mod:`lpvjax.effects`).
Its Jacobian follows from the sensitivity recursions, all driven by the voltages ``x``:

    dx_k/dRn_k  : Q[t+1] = lam Q[t] + (1 - lam) i_t h_t
    dx_k/dlogtau: s[t+1] = lam s[t] + lam (dt / tau) (x[t] - i_t <h_t, Rn_k>)
    dx_k/dx0_k  : p[t+1] = lam p[t],   p[0] = 1

and, for a tangent ``ddlt`` of the shifts, ``u[t+1] = lam u[t] + dlam[t] (x[t] - i_t r[t]) ddlt[t]``
(one more linear scan, run per tangent).  Every recursion is the package's one RC recursion
(:func:`lpvjax._recurrence.linear_scan`): a forward-mode Jacobian costs two scans, the voltages
``x`` (n numbers carried) and then ``Q, s, p`` stacked in one array of n (2 (s+1) + 2) numbers,
instead of one scan per parameter.  The JVP is ``S @ dtheta`` with
``S`` from those scans: linear in the tangent, so it linearises and transposes
like any JAX function.  (A ``custom_jvp``, not a ``custom_vjp``: forward-mode
Jacobians keep working.)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._recurrence import linear_scan
from .scheduling import spline_design

Theta = tuple[Array, Array, Array, Array]


def _scan(theta: Theta, dt: Array, current: Array, h: Array, with_sensitivity: bool):
    log_tau, rn, r0n, x0 = theta[:4]
    n = log_tau.shape[0]
    tau = jnp.exp(log_tau if len(theta) == 4 else log_tau[None, :] + theta[4])  # (n,) or (N, n)
    lam = jnp.exp(-dt[:, None] / tau)  # (N, n)
    r_t = jnp.einsum("tds,kds->tk", h, rn)  # branch resistance at each sample (N, n)
    drive = (1.0 - lam) * current[:, None]
    xs = linear_scan(lam, drive * r_t, x0)  # branch voltages (N, n)
    if not with_sensitivity:
        return -xs.sum(1) - current * jnp.einsum("tds,ds->t", h, r0n), None, None

    hflat = h.reshape(h.shape[0], -1)  # (N, 2(s+1))
    m2 = hflat.shape[1]
    dlam = lam * dt[:, None] / tau  # d lam / d log tau
    shift_gain = dlam * (xs - current[:, None] * r_t)  # d x[t+1] / d dlt[t]  (N, n)
    # the sensitivities, one state array (n, m2 + 2) per branch: [dx/dRn | dx/dlog_tau | dx/dx0]
    gain = jnp.concatenate([
        drive[:, :, None] * hflat[:, None, :],  # Q: (1 - lam) i_t h_t
        shift_gain[:, :, None],  # s: lam (dt / tau) (x - i <h, Rn>)
        jnp.zeros(lam.shape + (1,)),  # p: lam p
    ], axis=2)
    init = jnp.concatenate([jnp.zeros((n, m2 + 1)), jnp.ones((n, 1))], axis=1)
    sv = linear_scan(lam[:, :, None], gain, init)  # (N, n, m2 + 2)
    qs, ss, ps = sv[:, :, :m2], sv[:, :, m2], sv[:, :, m2 + 1]
    y = -xs.sum(1) - current * (hflat @ r0n.ravel())
    sens = jnp.concatenate([-ss, -qs.reshape(qs.shape[0], -1), -current[:, None] * hflat, -ps], axis=1)
    return y, sens, (lam, shift_gain)


def _shift_tangent(lam: Array, gain: Array, ddlt: Array) -> Array:
    """Output tangent of a log-tau shift tangent ``ddlt`` (N, n): ``-sum_k u_k`` (see module doc)."""

    us = linear_scan(lam, gain * ddlt, jnp.zeros(lam.shape[1]))
    return -us.sum(1)


@jax.custom_jvp
def isothermal_response(theta: Theta, dt: Float[Array, " N"], current: Float[Array, " N"], h: Float[Array, "N 2 s1"]):
    """Over-voltage (V) of one isothermal test for local parameters ``theta`` (see module doc)."""
    return _scan(theta, dt, current, h, with_sensitivity=False)[0]


@isothermal_response.defjvp
def _isothermal_response_jvp(primals, tangents):
    theta, dt, current, h = primals
    dtheta = tangents[0]
    y, sens, (lam, gain) = _scan(theta, dt, current, h, with_sensitivity=True)
    flat = jnp.concatenate([t.ravel() for t in dtheta[:4]])
    dy = sens @ flat
    if len(theta) == 5:
        dy = dy + _shift_tangent(lam, gain, dtheta[4])
    return y, dy


def node_basis(z: Array, current: Array, m_inv: Array, knots: Array) -> Float[Array, "N 2 s1"]:
    """``h_t``: hat functions of SoC on the nodes (knots and 1) times the direction one-hot."""
    phi = spline_design(z, knots) @ m_inv  # (N, s+1): R(z) = phi . node_values
    on_d = (current > 0).astype(phi.dtype)[:, None]
    return jnp.stack([phi * (1.0 - on_d), phi * on_d], axis=1)
