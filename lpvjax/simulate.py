"""Differentiable simulation of the LPV model (``lax.scan``, jitted).

:func:`lpv_overvoltage` is the pure core (differentiable, no host work, one
array carried by the scan); :func:`simulate` wraps it for one
:class:`~lpvjax.data.Test` with the host-side checks and the OCV.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._recurrence import linear_scan
from ._response import X0_SCALE, batch_response_jit, make_batch, to_params
from .data import sample_periods as sample_periods  # re-export: it lived here
from .data import soc
from .effects import ExtendedModel
from .errors import LpvjaxError
from .model import check_soc, check_temperatures
from .ocv import check_coverage
from .scheduling import spline_design

# --------------------------------------------------------------------------
# the LPV model over (SoC, temperature, direction)


class Simulation(eqx.Module):
    """Simulated response of an :class:`~lpvjax.model.LPVModel` to one test.

    Attributes:
        time_s: sample times (s).
        voltage_v: simulated terminal voltage (V).
        overvoltage_v: simulated over-voltage ``V - OCV`` (V).
        states_v: RC-branch voltages (V, positive on discharge), shape (N, n); shape (N, 0)
            for an :class:`~lpvjax.effects.ExtendedModel` (its effects carry states of their own).
        soc: coulomb-counted SoC.
        temperature_c: temperature used at each sample (degC).
    """

    time_s: np.ndarray
    voltage_v: Array
    overvoltage_v: Array
    states_v: Array
    soc: np.ndarray
    temperature_c: np.ndarray


def lpv_overvoltage(
    model,
    dt_s: Float[Array, " N"],
    current_a: Float[Array, " N"],
    z: Float[Array, " N"],
    temperature_c: Float[Array, " N"],
    x0: Float[Array, " n"],
    *,
    extrapolate: bool = False,
) -> tuple[Float[Array, " N"], Float[Array, "N n"]]:
    """Over-voltage (V) and branch voltages (V) of an LPV model; pure, differentiable, jittable.

    Sample ``k`` holds current ``i_k`` for ``dt_k`` seconds; branch k is
    discretised exactly: ``x+ = exp(-dt/tau) x + R (1 - exp(-dt/tau)) i``;
    ``y = -sum(x) - R0 i``.  Resistances are evaluated at each sample's SoC,
    temperature and current direction.  ``temperature_c`` is a scalar for an
    isothermal test (the model is then evaluated once, which keeps forward-
    mode Jacobians small) or one value per sample.
    """
    log_tau, rc, r0c = model.at_temperature(temperature_c, extrapolate=extrapolate)
    basis = spline_design(z, model.knots)  # (N, s+1)
    on_d = (current_a > 0).astype(basis.dtype)[:, None]
    b_c, b_d = basis * (1.0 - on_d), basis * on_d  # the direction picks the coefficient set
    if jnp.ndim(temperature_c) == 0:  # one temperature: evaluate the model once, then matmuls
        r0 = b_c @ r0c[0] + b_d @ r0c[1]
        r = b_c @ rc[:, 0, :].T + b_d @ rc[:, 1, :].T
    else:
        r0 = jnp.einsum("ts,ts->t", b_c, r0c[:, 0]) + jnp.einsum("ts,ts->t", b_d, r0c[:, 1])
        r = jnp.einsum("ts,tks->tk", b_c, rc[:, :, 0]) + jnp.einsum("ts,tks->tk", b_d, rc[:, :, 1])
    tau = jnp.exp(log_tau)
    lam = jnp.exp(-dt_s[:, None] / tau)
    drive = r * (1.0 - lam) * current_a[:, None]
    xs = linear_scan(lam, drive, x0)
    return -jnp.sum(xs, axis=1) - r0 * current_a, xs


_lpv_overvoltage_jit = eqx.filter_jit(lpv_overvoltage)


#: Simulations are padded to a multiple of this many samples, so that tests of different
#: lengths share compiled programs (padding carries zero current and is cut off).
PAD_MULTIPLE = 4096


def _pad(a: np.ndarray, value: float) -> np.ndarray:
    n = a.shape[0]
    total = -(-n // PAD_MULTIPLE) * PAD_MULTIPLE
    return np.concatenate([a, np.full(total - n, value)])


def simulate(
    model,
    test,
    ocv,
    *,
    x0: ArrayLike | None = None,
    use_measured_temperature: bool = False,
    extrapolate: bool = False,
) -> Simulation:
    """Simulate ``model`` on ``test`` (its current, time stamps and SoC) with OCV table ``ocv``.

    ``model`` is an :class:`~lpvjax.model.LPVModel` or an
    :class:`~lpvjax.effects.ExtendedModel` (base model plus effects; simulated
    at the test's soak temperature, through the same response that
    :func:`lpvjax.refine` fits).  The initial branch voltages ``x0`` (V)
    default to zero (a test that starts after a long rest).  The temperature is the test's soak temperature, or
    its measured temperature when ``use_measured_temperature`` (then it may
    vary in time).  Temperatures outside the model's grid, SoC outside the
    range the model was identified on, and SoC outside the OCV table are
    errors unless ``extrapolate``.
    """
    if isinstance(model, ExtendedModel):
        return _simulate_extended(model, test, ocv, x0, use_measured_temperature, extrapolate)
    z = soc(test)
    if use_measured_temperature:
        if test.measured_temperature_c is None:
            raise LpvjaxError(f"{test.source}: has no measured temperature column; use the soak temperature.")
        temp = np.asarray(test.measured_temperature_c, np.float64)
    else:
        temp = np.full_like(z, test.temperature_c)
    check_temperatures(model, [float(temp.min()), float(temp.max())], extrapolate=extrapolate, what=test.source)
    check_coverage(ocv, z, temp, extrapolate=extrapolate, source=test.source)
    check_soc(model, z, extrapolate=extrapolate, what=test.source)
    x0 = jnp.zeros(model.order) if x0 is None else jnp.asarray(x0, jnp.float64)
    n = z.shape[0]
    dt, cur, zz, tt = (_pad(a, edge) for a, edge in (
        (sample_periods(test.time_s), 1.0), (test.current_a, 0.0), (z, z[-1]), (temp, temp[-1])))
    # the temperatures were checked on the host above (the same rule as the traced check), so the
    # compiled program runs without its error callback: one with a callback is never kept in the
    # persistent compilation cache
    y, xs = _lpv_overvoltage_jit(
        model, jnp.asarray(dt), jnp.asarray(cur), jnp.asarray(zz), jnp.asarray(tt) if use_measured_temperature
        else jnp.asarray(float(test.temperature_c)), x0, extrapolate=True,
    )
    if isinstance(y, jax.core.Tracer):  # differentiated through: slice in the trace
        y, xs = y[:n], xs[:n]
    else:  # cut on the host: an eager slice of a device array compiles once per length
        y, xs = (jnp.asarray(np.asarray(a)[:n]) for a in (y, xs))
    v = ocv(z, temp, extrapolate=extrapolate) + y
    check_voltage(v, test)
    return Simulation(test.time_s, v, y, xs, z, temp)


#: Physical bounds (V) of a simulated terminal voltage; outside them the model has diverged.
VOLTAGE_BOUNDS_V = (0.0, 5.0)


def check_voltage(voltage_v, test) -> None:
    """Raise :class:`LpvjaxError` naming the test and the time where a simulated voltage leaves
    :data:`VOLTAGE_BOUNDS_V` or is not finite (a diverging model), instead of returning it."""
    if isinstance(voltage_v, jax.core.Tracer):  # under jit or grad: nothing concrete to check
        return
    v = np.asarray(voltage_v)
    lo, hi = VOLTAGE_BOUNDS_V
    bad = np.flatnonzero(~np.isfinite(v) | (v <= lo) | (v >= hi))
    if bad.size:
        k = int(bad[0])
        raise LpvjaxError(
            f"{test.source}: the simulated voltage leaves the physical range ({lo:g}, {hi:g}) V at t = "
            f"{float(test.time_s[k]):.6g} s (sample {k}, {float(v[k]):.4g} V; {bad.size} samples outside): the "
            "model diverges on this test. Check the model's resistances and time constants (lpvjax fit makes "
            "them physical), or whether the test leaves the model's SoC or temperature range."
        )


def _simulate_extended(model, test, ocv, x0, use_measured_temperature: bool, extrapolate: bool) -> Simulation:
    if use_measured_temperature:
        raise LpvjaxError(
            f"{test.source}: an extended model is simulated at the soak temperature (its self-heating effect, "
            "if any, models the rise); call simulate without use_measured_temperature."
        )
    check_temperatures(model.base, [float(test.temperature_c)], extrapolate=extrapolate, what=test.source)
    params = to_params(model, 1)
    if x0 is not None:
        params = eqx.tree_at(lambda p: p.x0, params, jnp.asarray(x0, jnp.float64)[None, :] / X0_SCALE)
    batch = make_batch([test], ocv, None, extrapolate, model, pad_multiple=PAD_MULTIPLE)
    y = batch_response_jit(params, batch, ocv)[0, : test.n_samples]
    z = soc(test)
    temp = np.full_like(z, test.temperature_c)
    v = ocv(z, temp, extrapolate=extrapolate) + y
    check_voltage(v, test)
    return Simulation(test.time_s, v, y, jnp.zeros((z.shape[0], 0)), z, temp)

