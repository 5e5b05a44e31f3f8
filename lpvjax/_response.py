"""The response engine: the batched LPV simulator that simulate, refine and diagnose all run.

One model, one simulator.  A batch of tests (:class:`Batch`, padded to one
length) and the parameters (:class:`RefineParams`: log time constants and log
resistances at the SoC nodes per temperature knot, initial states, effects)
give every test's predicted over-voltage (V) by :func:`batch_response`: each
test's parameters at its own temperature (:func:`local_parameters`), then the
one scan that yields the voltage and its forward sensitivities
(:func:`lpvjax._sensitivity.isothermal_response`), through the effects'
hooks (:func:`lpvjax.effects.response`) when the model has any.

On top of it, the least-squares problem that refinement solves and the
discrepancy workflow linearises: :func:`residuals` (errors in mV plus
smoothness penalties), :class:`Problem` (everything but the free
parameters) built by :func:`make_problem`, and :func:`problem_residuals`
(residuals of the free parameters).

Pipeline position: below :mod:`lpvjax.simulate`, :mod:`lpvjax.refine` and
:mod:`lpvjax.diagnose`, which import from here and not from each other.
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._sensitivity import isothermal_response, node_basis
from .data import Test, sample_periods, soc
from .effects import Effect, ExtendedModel, Signals, response, split_model
from .errors import LpvjaxError
from .model import LPVModel, check_soc, node_matrix, nodes_to_coef, temperature_weights
from .ocv import OCVTable, check_coverage

__all__ = [
    "V_SCALE",
    "X0_SCALE",
    "Batch",
    "Problem",
    "RefineParams",
    "batch_response",
    "batch_response_jit",
    "full_params",
    "local_parameters",
    "make_batch",
    "make_problem",
    "penalty_residuals",
    "problem_residuals",
    "residuals",
    "sample_scale",
    "signals",
    "test_response",
    "to_model",
    "to_params",
]


#: Volts per unit of the initial-state parameter ``RefineParams.x0`` (it is fitted in units of 10 mV).
X0_SCALE = 0.01
#: Volts per unit of a residual (residuals are in units of 1 mV).
V_SCALE = 1e-3


class RefineParams(eqx.Module):
    """The parameters of the response (and the free parameters of :func:`lpvjax.refine.refine`).

    ``log_tau[t, k]``: log time constants (ln s) per temperature knot ``t`` and branch ``k``;
    ``log_r[t, k, d, j]``, ``log_r0[t, d, j]``: log branch and series resistances (ln ohm) at
    SoC node ``j`` (the knots and SoC 1) for direction ``d`` (0 charge, 1 discharge);
    ``x0[e, k]``: each test's initial branch voltages in units of :data:`X0_SCALE` (10 mV);
    ``effects``: the :class:`~lpvjax.effects.Effect` parameters, in their own scaled units.
    """

    log_tau: Float[Array, "n_T n"]
    log_r: Float[Array, "n_T n 2 s1"]
    log_r0: Float[Array, "n_T 2 s1"]
    x0: Float[Array, "n_e n"]
    effects: tuple[Effect, ...] = ()


def _log_nodes(coef: np.ndarray, M: np.ndarray, what: str, warn: list[str]) -> np.ndarray:
    """Log of the resistance at the nodes; non-positive values are raised to a floor, and said so."""
    vals = coef @ M.T
    floor = 1e-6
    bad = vals <= floor
    if np.any(bad):
        warn.append(
            f"{int(bad.sum())} node value(s) of {what} were <= {floor:g} ohm in the starting model (min "
            f"{vals.min():.3g} ohm) and start from {floor:g} ohm: log-parameterised resistances must be "
            "positive."
        )
        vals = np.where(bad, floor, vals)
    return np.log(vals)


def to_params(model: LPVModel | ExtendedModel, n_tests: int, warn: list[str] | None = None) -> RefineParams:
    """Parameters of ``model`` (resistances at the SoC nodes, its effects), with zero initial states."""
    warn = [] if warn is None else warn
    model, effects = split_model(model)
    M = node_matrix(np.asarray(model.knots))
    return RefineParams(
        jnp.asarray(model.log_tau),
        jnp.asarray(_log_nodes(np.asarray(model.r_coef), M, "R_k", warn)),
        jnp.asarray(_log_nodes(np.asarray(model.r0_coef), M, "R0", warn)),
        jnp.zeros((n_tests, model.order)),
        tuple(effects),
    )


def to_model(params: RefineParams, template: LPVModel | ExtendedModel) -> LPVModel | ExtendedModel:
    """The model of ``params`` (grid, knots and interpolation from ``template``); extended if it has effects."""
    template, _ = split_model(template)
    if isinstance(params.log_r, jax.core.Tracer):
        r, r0 = (nodes_to_coef(jnp.exp(x), template.knots) for x in (params.log_r, params.log_r0))
    else:  # concrete parameters: on the host (eager jax ops would compile a program each)
        knots = np.asarray(template.knots)
        r, r0 = (jnp.asarray(nodes_to_coef(np.exp(np.asarray(x)), knots)) for x in (params.log_r, params.log_r0))
    base = LPVModel(
        template.temperatures_c,
        template.knots,
        params.log_tau,
        r,
        r0,
        template.interpolation,
        template.soc_range,
    )
    return ExtendedModel(base, tuple(params.effects)) if params.effects else base


class Batch(eqx.Module):
    """Tests padded to one length for ``vmap``: arrays (n_tests, N_max), mask 1 on real samples.

    ``dt`` hold times (s, 1 on padding), ``current`` (A, positive on discharge, 0 on
    padding), ``y`` the measured over-voltage ``V - OCV`` (V), ``weight`` one per test;
    ``h`` is the node basis of each sample (n_tests, N_max, 2, s+1);
    ``t_index``/``t_weight`` place each test's temperature on the model's grid;
    the other per-test fields are those of :class:`~lpvjax.effects.Signals`."""

    dt: Array
    current: Array
    y: Array
    mask: Array
    weight: Array
    h: Array
    t_index: Array
    t_weight: Array
    z: Array
    elapsed: Array
    temperature_c: Array
    initial_soc: Array
    capacity_ah: Array
    coulombic_efficiency: Array
    dlogr0_dt: Array
    dlogrb_dt: Array
    log_interpolation: bool = eqx.field(static=True)
    n_samples: np.ndarray
    sources: tuple[str, ...] = eqx.field(static=True)


@eqx.filter_jit
def _model_fields(model: LPVModel, m_inv: Array, z: Array, current: Array, temperature_c: Array):
    """The batch fields that depend on the model, in one compiled program: the node basis
    ``h`` of every sample, each test's place on the temperature grid, and ``-d ln R / dT``
    (1/K) of R0 and of the summed branch resistances at each test's temperature (SoC 0.5 on
    discharge, a central difference over +-0.5 K; 0 where a resistance is not positive).
    ``m_inv`` is the inverse of the model's :func:`~lpvjax.scheduling.node_matrix`."""
    h = jax.vmap(node_basis, in_axes=(0, 0, None, None))(z, current, m_inv, model.knots)
    if model.temperatures_c.shape[0] == 1:
        t_index, t_weight = jnp.zeros(temperature_c.shape, int), jnp.zeros(temperature_c.shape)
    else:
        t_index, t_weight = temperature_weights(model.temperatures_c, temperature_c, model.interpolation)
    temps = jnp.stack([temperature_c - 0.5, temperature_c + 0.5])
    r0, rk, _ = model.resistances(jnp.full(temps.shape, 0.5), temps, 1, extrapolate=True)

    def slope(r):
        ok = jnp.min(r, axis=0) > 0
        return jnp.where(ok, -(jnp.log(jnp.where(ok, r[1], 1.0)) - jnp.log(jnp.where(ok, r[0], 1.0))), 0.0)

    return h, t_index, t_weight, slope(r0), slope(jnp.sum(rk, axis=-1))


def make_batch(
    tests: Sequence[Test],
    ocv: OCVTable,
    weights: Sequence[float] | None,
    extrapolate: bool,
    model: LPVModel | ExtendedModel,
    pad_multiple: int = 1,
) -> Batch:
    """Stack tests (zero current, mask 0 past their end) with their measured over-voltage.

    The common length is the longest test's, rounded up to a multiple of ``pad_multiple``
    (so that batches of other lengths share compiled programs)."""
    model, _ = split_model(model)
    n_max = -(-max(t.n_samples for t in tests) // pad_multiple) * pad_multiple
    if weights is not None and len(weights) != len(tests):
        raise LpvjaxError(f"weights has {len(weights)} entries for {len(tests)} tests; give one per test.")
    rows = {k: np.zeros((len(tests), n_max)) for k in ("dt", "current", "z", "y", "mask", "elapsed")}
    for e, t in enumerate(tests):
        n = t.n_samples
        z = soc(t)
        temp = np.full(n, t.temperature_c)
        check_coverage(ocv, z, temp, extrapolate=extrapolate, source=t.source)
        check_soc(model, z, extrapolate=extrapolate, what=t.source)
        rows["dt"][e] = 1.0
        rows["dt"][e, :n] = sample_periods(t.time_s)
        rows["current"][e, :n] = t.current_a
        rows["z"][e] = z[-1]
        rows["z"][e, :n] = z
        rows["y"][e, :n] = t.voltage_v - np.asarray(ocv(z, temp, extrapolate=extrapolate))
        rows["mask"][e, :n] = 1.0
        rows["elapsed"][e] = t.time_s[-1] - t.time_s[0]
        rows["elapsed"][e, :n] = t.time_s - t.time_s[0]
    w = np.ones(len(tests)) if weights is None else np.asarray(weights, float)
    if np.any(~np.isfinite(w)) or np.any(w < 0):
        raise LpvjaxError(f"weights {w.tolist()} must be finite and non-negative.")
    temps = np.array([t.temperature_c for t in tests], np.float64)
    m_inv = jnp.asarray(np.linalg.inv(node_matrix(np.asarray(model.knots))))  # host-side, once
    h, t_index, t_weight, dlogr0_dt, dlogrb_dt = _model_fields(
        model, m_inv, jnp.asarray(rows["z"]), jnp.asarray(rows["current"]), jnp.asarray(temps))
    return Batch(
        dt=jnp.asarray(rows["dt"]),
        current=jnp.asarray(rows["current"]),
        y=jnp.asarray(rows["y"]),
        mask=jnp.asarray(rows["mask"]),
        weight=jnp.asarray(w),
        h=h,
        t_index=t_index,
        t_weight=t_weight,
        z=jnp.asarray(rows["z"]),
        elapsed=jnp.asarray(rows["elapsed"]),
        temperature_c=jnp.asarray(temps),
        initial_soc=jnp.asarray([float(t.initial_soc) for t in tests]),
        capacity_ah=jnp.asarray([float(t.capacity_ah) for t in tests]),
        coulombic_efficiency=jnp.asarray([float(t.coulombic_efficiency) for t in tests]),
        dlogr0_dt=dlogr0_dt,
        dlogrb_dt=dlogrb_dt,
        log_interpolation=model.interpolation == "arrhenius",
        n_samples=np.array([t.n_samples for t in tests]),
        sources=tuple(t.source for t in tests),
    )


def _second_diff(x: Array, axis: int) -> Array:
    """Second differences of ``x`` along ``axis``, flattened (empty below three entries)."""
    if x.shape[axis] < 3:
        return jnp.zeros((0,))
    a = jnp.moveaxis(x, axis, 0)
    return (a[2:] - 2.0 * a[1:-1] + a[:-2]).ravel()


def local_parameters(params: RefineParams, batch: Batch) -> tuple[Array, Array, Array, Array]:
    """Each test's parameters at its own temperature: ``(log_tau, R nodes, R0 nodes, x0)``, batched.

    The interpolation over temperature is the model's (see :class:`LPVModel`):
    log node values linear in 1/T (Arrhenius) or node values linear in T.
    """
    a, w = batch.t_index, batch.t_weight
    b = jnp.minimum(a + 1, params.log_tau.shape[0] - 1)

    def lerp(x, wx):
        wx = wx.reshape(wx.shape + (1,) * (x.ndim - 1))
        return x[a] * (1.0 - wx) + x[b] * wx

    if batch.log_interpolation:  # Arrhenius: log node values linear in 1/T
        r, r0 = jnp.exp(lerp(params.log_r, w)), jnp.exp(lerp(params.log_r0, w))
    else:
        r, r0 = lerp(jnp.exp(params.log_r), w), lerp(jnp.exp(params.log_r0), w)
    return lerp(params.log_tau, w), r, r0, params.x0 * X0_SCALE


def signals(batch: Batch) -> Signals:
    """The batch's per-test :class:`~lpvjax.effects.Signals` (leading axis: tests)."""
    b = batch
    return Signals(b.dt, b.current, b.z, b.elapsed, b.h, b.mask, b.temperature_c, b.initial_soc, b.capacity_ah,
                   b.coulombic_efficiency, b.t_index, b.t_weight, b.dlogr0_dt, b.dlogrb_dt)


def test_response(theta, sig: Signals, effects: tuple[Effect, ...], ocv: OCVTable | None) -> Float[Array, " N"]:
    """Predicted over-voltage (V) of one test from its local parameters ``theta`` (see
    :func:`local_parameters`) and the model's effects (none: the plain LPV response)."""
    if not effects:
        return isothermal_response(theta, sig.dt, sig.current, sig.h)
    return response(theta, sig, effects, ocv)


def batch_response(params: RefineParams, batch: Batch, ocv: OCVTable) -> Float[Array, "n_e N"]:
    """Predicted over-voltage (V) of every test of ``batch`` (base model and effects)."""
    theta = local_parameters(params, batch)
    return jax.vmap(test_response, in_axes=(0, 0, None, None))(theta, signals(batch), tuple(params.effects), ocv)


#: :func:`batch_response` compiled once, for every caller (simulation of extended models, diagnosis).
batch_response_jit = eqx.filter_jit(batch_response)


def sample_scale(batch: Batch) -> Float[Array, "n_e N"]:
    """Factor turning each sample's error (V) into its residual: ``sqrt(weight) / (1 mV sqrt(n))``
    on the samples of tests with a positive weight (``n`` of them in all), 0 on padding."""
    n_total = jnp.sum(batch.mask * (batch.weight[:, None] > 0))
    return jnp.sqrt(batch.weight)[:, None] * batch.mask / (V_SCALE * jnp.sqrt(n_total))


#: Weight of the time-constant cap (:attr:`lpvjax.refine.RefineOptions.max_tau_s`): a time
#: constant 10 % above the cap costs as much as ~10 mV^2 of squared RMS.
TAU_CAP_WEIGHT = 1e3


def penalty_residuals(params: RefineParams, smooth_soc: Array, smooth_temperature: Array,
                      log_tau_max: Array | float = float("inf")) -> Array:
    """The penalties: second differences of the log parameters over the SoC nodes (weight
    ``smooth_soc``) and over the temperature knots (weight ``smooth_temperature``), each
    effect's prior across SoC nodes (:meth:`~lpvjax.effects.Effect.soc_smoothness`, weight
    ``smooth_soc``), and a one-sided cap on the log time constants (``log_tau_max``, ln s;
    weight :data:`TAU_CAP_WEIGHT`; zero below the cap)."""
    ws, wt = jnp.sqrt(smooth_soc), jnp.sqrt(smooth_temperature)
    parts = [ws * _second_diff(params.log_r, 3), ws * _second_diff(params.log_r0, 2)]
    parts += [wt * _second_diff(p, 0) for p in (params.log_tau, params.log_r, params.log_r0)]
    parts += [ws * e.soc_smoothness() for e in params.effects]
    parts.append(np.sqrt(TAU_CAP_WEIGHT) * jax.nn.relu(params.log_tau - log_tau_max).ravel())
    return jnp.concatenate(parts)


def residuals(
    params: RefineParams,
    batch: Batch,
    smooth_soc: Array,
    smooth_temperature: Array,
    ocv: OCVTable | None = None,
    log_tau_max: Array | float = float("inf"),
) -> Array:
    """All residuals: per-sample errors (units of 1 mV, scaled by 1/sqrt(total samples)), penalties.

    ``ocv`` is needed only by effects that evaluate it (SoC drift)."""
    y_sim = batch_response(params, batch, ocv)
    samples = ((y_sim - batch.y) * sample_scale(batch)).ravel()
    return jnp.concatenate([samples, penalty_residuals(params, smooth_soc, smooth_temperature, log_tau_max)])


class Problem(eqx.Module):
    """Everything the residual function needs besides the free parameters.

    ``frozen`` holds the parameters that are not fitted (``None`` where free);
    the free ones are combined with it (``eqx.combine``)."""

    batch: Batch
    smooth_soc: Array
    smooth_temperature: Array
    x0_on: Array
    ocv: OCVTable
    frozen: RefineParams | None = None
    log_tau_max: Array | float = float("inf")


def full_params(free: RefineParams, prob: Problem) -> RefineParams:
    """All parameters: the free ones combined with ``prob.frozen``, initial states zeroed unless fitted."""
    params = free if prob.frozen is None else eqx.combine(free, prob.frozen)
    return eqx.tree_at(lambda q: q.x0, params, params.x0 * prob.x0_on)


def problem_residuals(free: RefineParams, prob: Problem) -> Array:
    """:func:`residuals` (units of 1 mV, scaled; penalties) of the free parameters ``free``."""
    return residuals(full_params(free, prob), prob.batch, prob.smooth_soc, prob.smooth_temperature, prob.ocv,
                     prob.log_tau_max)


def make_problem(
    params: RefineParams,
    batch: Batch,
    ocv: OCVTable,
    *,
    smooth_soc: float = 1e-3,
    smooth_temperature: float = 1e-3,
    fit_initial_state: bool = False,
    fit_base: bool = True,
    free_effects: Sequence[bool] | None = None,
    free_spec: RefineParams | None = None,
    max_tau_s: float | None = None,
) -> tuple[RefineParams, Problem]:
    """``(free parameters, problem)`` for :func:`problem_residuals`: all of ``params`` free, or only
    its effects (and initial states) when ``fit_base`` is False; ``free_effects`` (one flag per
    effect) then says which effects are free (default all).  ``free_spec`` (a RefineParams of
    booleans, as for ``eqx.partition``) overrides both.  ``max_tau_s`` caps the branch time
    constants (s) by a penalty (:func:`penalty_residuals`); ``None``: no cap."""
    if free_spec is not None:
        free, frozen = eqx.partition(params, free_spec)
    elif fit_base:
        free, frozen = params, None
    else:
        flags = [True] * len(params.effects) if free_effects is None else list(free_effects)
        spec = RefineParams(False, False, False, fit_initial_state,
                            tuple(jax.tree.map(lambda x, f=f: f and eqx.is_inexact_array(x), e)
                                  for e, f in zip(params.effects, flags)))
        free, frozen = eqx.partition(params, spec)
    prob = Problem(batch, jnp.asarray(float(smooth_soc)), jnp.asarray(float(smooth_temperature)),
                   jnp.asarray(1.0 if fit_initial_state else 0.0), ocv, frozen,
                   jnp.asarray(np.inf if max_tau_s is None else np.log(float(max_tau_s))))
    return free, prob
