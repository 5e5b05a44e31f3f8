"""The LPV battery model over temperature (paper step 5).

:class:`LPVModel` holds, on a grid of temperature knots, the continuous-time
quantities of the RC reading of the standard form:

- ``log_tau[t, k]``: log time constant (log s) of branch k,
- ``r_coef[t, k, d, :]``: spline coefficients of branch resistance R_k(z, dir) (ohm),
- ``r0_coef[t, d, :]``: spline coefficients of the series resistance R0(z, dir) (ohm),

with direction ``d`` 0 = charge, 1 = discharge and SoC splines
``R(z) = c_0 + sum_j c_j max(z - rho_j, 0)``.  Between temperature knots
the log resistances at the SoC nodes and ``log_tau`` are interpolated
linearly in 1/T (Arrhenius), or the coefficients linearly in T.
Storing time constants rather than eigenvalues makes the model independent
of the sampling period: a branch is discretised exactly (zero-order hold)
over each sample's own ``dt``, ``x+ = exp(-dt/tau) x + R (1 - exp(-dt/tau)) i``.

Everything is a pytree of ``jax`` arrays, so the model can be simulated,
differentiated and refined (:mod:`lpvjax.simulate`, :mod:`lpvjax.refine`).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .data import first_out_of_range
from .errors import LpvjaxError
from .isothermal import IsothermalModel, equivalent_circuit
from .scheduling import node_matrix as node_matrix  # re-export: it lived here
from .scheduling import _namespace, spline_design


class LPVModel(eqx.Module):
    """LPV over-voltage model scheduled on SoC, temperature and current direction.

    Attributes:
        temperatures_c: temperature knots (degC), strictly increasing, shape (n_T,).
        knots: SoC spline knots, shape (s,).
        log_tau: log time constants (log s), shape (n_T, n), ascending in k.
        r_coef: branch-resistance spline coefficients (ohm), shape (n_T, n, 2, s+1).
        r0_coef: series-resistance spline coefficients (ohm), shape (n_T, 2, s+1).
        interpolation: between temperature knots, ``"arrhenius"`` (default:
            log resistances at the SoC nodes and log time constants linear in
            1/T, exact for Arrhenius parameters; needs positive resistances at
            the nodes) or ``"linear"`` (coefficients and log tau linear in T).
        soc_range: the SoC range the model was identified on (the union over
            temperatures); simulating or refining outside it is an error unless
            extrapolation is asked for.
    """

    temperatures_c: Float[Array, " n_T"]
    knots: Float[Array, " s"]
    log_tau: Float[Array, "n_T n"]
    r_coef: Float[Array, "n_T n 2 s1"]
    r0_coef: Float[Array, "n_T 2 s1"]
    interpolation: str = eqx.field(static=True, default="arrhenius")
    soc_range: tuple[float, float] = eqx.field(static=True, default=(0.0, 1.0))

    def __check_init__(self):
        if self.interpolation not in INTERPOLATIONS:
            raise LpvjaxError(
                f"interpolation {self.interpolation!r} is unknown; use one of {', '.join(INTERPOLATIONS)}."
            )

    @property
    def order(self) -> int:
        return int(self.log_tau.shape[1])

    @property
    def temperature_range(self) -> tuple[float, float]:
        t = np.asarray(self.temperatures_c)
        return float(t[0]), float(t[-1])

    def at_temperature(self, temperature_c: ArrayLike, *, extrapolate: bool = False):
        """``(log_tau (.., n), r_coef (.., n, 2, s+1), r0_coef (.., 2, s+1))`` at ``temperature_c``."""
        return _interp_temperature(self, temperature_c, extrapolate)

    def resistances(self, z: ArrayLike, temperature_c: ArrayLike, direction: int, *, extrapolate: bool = False):
        """``(R0, R_k, tau_k)`` at SoC ``z`` and temperature ``temperature_c`` (broadcast).

        ``direction`` is 0 for charge, 1 for discharge.  Shapes (...,), (..., n), (..., n).
        """
        log_tau, rc, r0c = self.at_temperature(temperature_c, extrapolate=extrapolate)
        basis = spline_design(z, self.knots)
        r0 = jnp.sum(basis * r0c[..., direction, :], -1)
        r = jnp.sum(basis[..., None, :] * rc[..., :, direction, :], -1)
        return r0, r, jnp.exp(log_tau)


INTERPOLATIONS = ("arrhenius", "linear")


def coef_to_nodes(coef: Array, knots: Array) -> Array:
    """Spline coefficients (..., s+1) -> values at the nodes (knots and SoC 1), (..., s+1).

    numpy in, numpy out (no device program per shape); JAX for JAX arrays and tracers."""
    xp = _namespace(coef, knots)
    nodes = xp.concatenate([knots, xp.ones(1)])
    return coef[..., :1] + xp.sum(coef[..., None, 1:] * xp.maximum(nodes[:, None] - knots[None, :], 0.0), -1)


def nodes_to_coef(values: Array, knots: Array) -> Array:
    """Values at the nodes (..., s+1) -> spline coefficients (inverse of :func:`coef_to_nodes`).

    numpy in, numpy out; JAX for JAX arrays and tracers."""
    xp = _namespace(values, knots)
    nodes = xp.concatenate([knots, xp.ones(1)])
    slopes = xp.diff(values, axis=-1) / xp.diff(nodes)
    return xp.concatenate([values[..., :1], slopes[..., :1], xp.diff(slopes, axis=-1)], axis=-1)


def node_weights(knots: ArrayLike, soc: float) -> tuple[float, ...]:
    """Weights ``w`` (s+1,) with ``f(soc) = w @ f(nodes)`` for the SoC spline on ``knots``.

    The nodes are the knots and SoC 1 (fractions); ``f`` is any function of the model's
    linear-spline class (linear between the nodes, constant below the first knot), given by
    its values at the nodes.  Plain floats, so that a static field may hold them.
    """
    k = np.asarray(knots)
    phi = spline_design(np.asarray([soc], np.float64), k)[0] @ np.linalg.inv(node_matrix(k))
    return tuple(float(x) for x in phi)


def temperature_weights(grid: Array, temperature_c: Array, interpolation: str) -> tuple[Array, Array]:
    """Segment index ``k`` and weight ``w`` of each temperature between grid knots k and k+1.

    ``"arrhenius"`` interpolates in ``1 / T`` (kelvin), ``"linear"`` in degC;
    outside the grid the end segments extend (extrapolation).
    """
    k = jnp.clip(jnp.searchsorted(grid, temperature_c, side="right") - 1, 0, grid.shape[0] - 2)
    if interpolation == "arrhenius":
        u, ug = 1.0 / (temperature_c + 273.15), 1.0 / (grid + 273.15)
    else:
        u, ug = temperature_c, grid
    return k, (u - ug[k]) / (ug[k + 1] - ug[k])


def _interp_temperature(model: LPVModel, temperature_c, extrapolate: bool):
    tg = model.temperatures_c
    temp = jnp.asarray(temperature_c, jnp.float64)
    if tg.shape[0] == 1:
        return (
            jnp.broadcast_to(model.log_tau[0], temp.shape + model.log_tau.shape[1:]),
            jnp.broadcast_to(model.r_coef[0], temp.shape + model.r_coef.shape[1:]),
            jnp.broadcast_to(model.r0_coef[0], temp.shape + model.r0_coef.shape[1:]),
        )
    if not extrapolate:
        temp = eqx.error_if(
            temp,
            (temp < tg[0] - 1e-9) | (temp > tg[-1] + 1e-9),
            "temperature outside the model's temperature grid; identify a model at that temperature "
            "or pass extrapolate=True to extend it.",
        )
    k, w = temperature_weights(tg, temp, model.interpolation)

    def lerp(a):
        wa = w.reshape(w.shape + (1,) * (a.ndim - 1))
        return a[k] * (1.0 - wa) + a[k + 1] * wa

    if model.interpolation == "linear":
        return lerp(model.log_tau), lerp(model.r_coef), lerp(model.r0_coef)
    # Arrhenius: log resistance at each node linear in 1/T (exact for R = R_ref exp(Ea / (Rgas T)))
    def log_lerp(coef):
        return nodes_to_coef(jnp.exp(lerp(jnp.log(coef_to_nodes(coef, model.knots)))), model.knots)

    return lerp(model.log_tau), log_lerp(model.r_coef), log_lerp(model.r0_coef)


#: SoC margin (fraction) allowed beyond a model's identified SoC range.
SOC_MARGIN = 0.02


def check_soc(model: LPVModel, z: np.ndarray, *, extrapolate: bool, what: str) -> None:
    """Host-side check that SoC ``z`` stays in the model's identified range; names the sample."""
    lo, hi = model.soc_range
    if extrapolate:
        return
    if (out := first_out_of_range(z, lo - SOC_MARGIN, hi + SOC_MARGIN)) is not None:
        k = out[0]
        raise LpvjaxError(
            f"{what}, sample {k}: SoC {z[k]:.4f} is outside the SoC range the model was identified on "
            f"[{lo:.3f}, {hi:.3f}] (+- {SOC_MARGIN:g}); its spline gains there are extrapolations. Fit "
            "with data that cover it, or allow extrapolation explicitly (extrapolate=True / --extrapolate)."
        )


def check_temperatures(model: LPVModel, temperatures: Sequence[float], *, extrapolate: bool, what: str) -> None:
    """Host-side check that ``temperatures`` lie on the model's grid range; names the offender."""
    lo, hi = model.temperature_range
    if extrapolate or np.asarray(model.temperatures_c).size == 1:
        return
    bad = [t for t in temperatures if t < lo - 1e-9 or t > hi + 1e-9]
    if bad:
        raise LpvjaxError(
            f"{what}: temperature(s) {sorted(set(bad))} degC are outside the model's range [{lo:g}, {hi:g}] "
            "degC. Fit a model that covers them, or allow extrapolation explicitly (extrapolate=True / "
            "--extrapolate)."
        )


def from_isothermal(
    models: Sequence[IsothermalModel],
    temperatures_c: Sequence[float] | None = None,
    *,
    interpolation: str = "arrhenius",
) -> LPVModel:
    """Interpolate standardised isothermal models over temperature into one :class:`LPVModel`.

    All models must share the SoC knots and the order and be in the diagonal
    RC standard form.  With ``temperatures_c`` the grid may be coarser than
    the models' temperatures: each grid point takes the coefficients linearly
    interpolated from the two nearest models (refine the result to fit all
    temperatures jointly).  ``interpolation`` is ``"arrhenius"`` or
    ``"linear"`` (see :class:`LPVModel`); Arrhenius needs positive node
    resistances and falls back to linear, with a warning, where they are not.
    """
    models = sorted(models, key=lambda m: m.temperature_c)
    if not models:
        raise LpvjaxError("from_isothermal: no isothermal models given.")
    knots = np.asarray(models[0].knots)
    n = models[0].order
    for m in models:
        if m.order != n or not np.allclose(np.asarray(m.knots), knots):
            raise LpvjaxError(
                f"from_isothermal: the model at {m.temperature_c:g} degC has order {m.order} and knots "
                f"{np.asarray(m.knots).tolist()}, unlike order {n} and knots {knots.tolist()} of the first; "
                "identify all temperatures with the same order and soc_knots."
            )
    temps = np.array([m.temperature_c for m in models])
    if np.any(np.diff(temps) <= 0):
        raise LpvjaxError(f"from_isothermal: two models share a temperature ({temps.tolist()}).")
    s1 = len(knots) + 1
    log_tau = np.empty((len(models), n))
    r_coef = np.empty((len(models), n, 2, s1))
    r0_coef = np.empty((len(models), 2, s1))
    for a, m in enumerate(models):
        ec = equivalent_circuit(m, np.array([0.5]))  # raises if there is no RC reading
        log_tau[a] = np.log(ec.tau_s)
        r0_coef[a], r_coef[a] = m.resistance_coefficients()
    if interpolation == "arrhenius" and len(models) > 1:
        M = node_matrix(knots)
        for name, coef in (("R0", r0_coef), ("R_k", r_coef)):
            vals = coef @ M.T
            if np.any(vals <= 0):
                idx = np.argwhere(vals <= 0)[0]
                warnings.warn(
                    f"from_isothermal: {name} is not positive at every SoC node (first at "
                    f"{temps[idx[0]]:g} degC, {vals[tuple(idx)]:.3g} ohm), so Arrhenius (log) interpolation "
                    "over temperature is impossible; using linear interpolation. Refining the model "
                    "(lpvjax.refine) makes every resistance positive.",
                    stacklevel=2,
                )
                interpolation = "linear"
                break
    soc_range = (min(m.soc_range[0] for m in models), max(m.soc_range[1] for m in models))
    full = LPVModel(jnp.asarray(temps), jnp.asarray(knots), jnp.asarray(log_tau), jnp.asarray(r_coef),
                    jnp.asarray(r0_coef), interpolation, soc_range)
    if temperatures_c is None:
        return full
    grid = np.asarray(temperatures_c, np.float64)
    if np.any(np.diff(grid) <= 0):
        raise LpvjaxError(f"temperatures_c {grid.tolist()} must be strictly increasing.")
    lt, rc, r0c = full.at_temperature(jnp.asarray(grid), extrapolate=True)
    return LPVModel(jnp.asarray(grid), jnp.asarray(knots), lt, rc, r0c, full.interpolation, soc_range)
