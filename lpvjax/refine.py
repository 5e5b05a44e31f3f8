"""Joint multi-temperature refinement of an LPV model (paper step 6).

The subspace step identifies each temperature on its own; :func:`refine`
fits all temperatures at once by Levenberg-Marquardt
(``optimistix.least_squares``) on the open-loop simulation error of every
test, through the differentiable simulator (:mod:`lpvjax.simulate`).

Parameters, chosen so that the model stays physical by construction:

- ``log_tau[t, k]``: log time constants at each temperature knot (tau > 0,
  so every branch is stable for any sampling period);
- ``log_r[t, k, d, j]`` and ``log_r0[t, d, j]``: log branch and series
  resistances at the SoC *nodes* (the knots plus SoC 1), per temperature
  knot and direction; the resistance is linear between nodes, constant below
  the first, so it is positive everywhere;
- ``x0[e, k]``: each test's initial branch voltages (optional), in units of
  10 mV;
- ``effects``: the parameters of an :class:`~lpvjax.effects.ExtendedModel`'s
  effects (hysteresis, a slow branch, ...), in their own scaled units, fitted
  jointly with the base model (or alone, ``fit_base=False``).

The cost is ``mean over samples of (error / 1 mV)^2`` (so it reads as a
squared RMS in mV) plus optional smoothness penalties on the second
differences of the log parameters across SoC nodes and across temperature
knots.  The input model is never modified; an unconverged or failed solve
returns the best model found with its status.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jaxtyping import Array

from ._lapack_threads import single_thread_lapack
from ._response import X0_SCALE, full_params, problem_residuals
from ._response import Batch as Batch
from ._response import Problem as Problem
from ._response import RefineParams as RefineParams
from ._response import batch_response as batch_response
from ._response import batch_response_jit as batch_response_jit
from ._response import local_parameters as local_parameters
from ._response import make_batch as make_batch
from ._response import make_problem as make_problem
from ._response import residuals as residuals
from ._response import signals as signals
from ._response import to_model as to_model
from ._response import to_params as to_params
from .data import Test
from .effects import ExtendedModel, split_model
from .errors import DataError
from .model import LPVModel, check_temperatures
from .ocv import OCVTable
from .trim import trim_knees


class RefineResult(eqx.Module):
    """Outcome of :func:`refine`.

    Attributes:
        model: the refined model (the best found; the input model if nothing improved it).
        initial_states_v: estimated initial branch voltages per test (V), shape (n_tests, n).
        rms_before_mv, rms_after_mv: open-loop RMS error (mV) per test before and after.
        sources: the test of each RMS entry.
        status: ``"converged"``, ``"max-steps"``, ``"failed: ..."`` or ``"no-improvement"``.
        n_steps: LM steps taken.
        cost_before, cost_after: the least-squares cost (squared RMS in mV plus penalties).
        seconds: wall time of the solve, compile included.
        notes: warnings raised while setting up the problem.
    """

    model: LPVModel
    initial_states_v: np.ndarray
    rms_before_mv: np.ndarray
    rms_after_mv: np.ndarray
    sources: tuple[str, ...] = eqx.field(static=True)
    status: str = eqx.field(static=True)
    n_steps: int
    cost_before: float
    cost_after: float
    seconds: float
    notes: tuple[str, ...] = eqx.field(static=True, default=())

    @property
    def converged(self) -> bool:
        return self.status == "converged"


@eqx.filter_jit
def _cost_and_rms(free: RefineParams, prob: Problem) -> tuple[Array, Array]:
    """Least-squares cost and the unweighted open-loop RMS error (mV) of every test."""
    params = full_params(free, prob)
    res = residuals(params, prob.batch, prob.smooth_soc, prob.smooth_temperature, prob.ocv)
    b = prob.batch
    y = batch_response(params, b, prob.ocv)
    rms = 1e3 * jnp.sqrt(jnp.sum(((y - b.y) * b.mask) ** 2, axis=1) / jnp.sum(b.mask, axis=1))
    return jnp.sum(res**2), rms


_progress_sink: list[Callable[[int, float], None]] = []


def _emit(step, cost) -> None:
    for f in _progress_sink:
        f(int(step), float(cost))


def _verbose(**kw) -> None:
    jax.debug.callback(_emit, kw["num_steps"][1], kw["loss_last_accepted_step"][1])


def _print_progress(step: int, cost: float) -> None:
    print(f"  refine step {step:4d}  cost {cost:.6g}", flush=True)


@eqx.filter_jit
def _solve(solver, params0: RefineParams, prob: Problem, max_steps: int):
    return optx.least_squares(
        problem_residuals, solver, params0, args=prob, options={"jac": "fwd"}, max_steps=max_steps, throw=False
    )


def refine(
    model: LPVModel | ExtendedModel,
    tests: Sequence[Test],
    ocv: OCVTable,
    *,
    weights: Sequence[float] | None = None,
    smooth_soc: float = 1e-3,
    smooth_temperature: float = 1e-3,
    fit_initial_state: bool = False,
    max_steps: int = 100,
    rtol: float = 1e-4,
    atol: float = 1e-6,
    extrapolate: bool = False,
    interpolation: str | None = "arrhenius",
    progress: bool | Callable[[int, float], None] = False,
    fit_base: bool = True,
    trim_knee: bool = True,
) -> RefineResult:
    """Refine ``model`` on ``tests`` (all temperatures jointly) by Levenberg-Marquardt.

    Args:
        model: the starting model (e.g. from :func:`~lpvjax.pipeline.fit_campaign`), plain or an
            :class:`~lpvjax.effects.ExtendedModel` (its effects are fitted jointly); unchanged.
        tests: the tests to fit, at temperatures inside the model's grid.
        ocv: the OCV table.
        weights: one non-negative weight per test (default 1); 0 excludes a test.
        smooth_soc, smooth_temperature: weights of the second-difference
            penalties on the log parameters across SoC nodes and temperature
            knots (a unit penalty costs as much as 1 mV^2 of squared RMS).  The
            small defaults barely bias the fit; they remove the flat directions
            (parameters the data do not determine) in which LM otherwise creeps
            without meeting its tolerance.
        fit_initial_state: also fit each test's initial branch voltages.  Off by
            default: campaign tests start after a long rest (zero branch
            voltages), which is also how they are validated; a free initial
            state there lets a very slow branch absorb offsets (hysteresis, OCV
            error) that a zero-state simulation then shows.
        max_steps: LM step budget.
        rtol, atol: optimistix convergence tolerances.
        extrapolate: allow test temperatures outside the model's grid.
        interpolation: temperature interpolation of the refined model
            (``"arrhenius"`` or ``"linear"``, see :class:`LPVModel`); ``None``
            keeps the starting model's.  Arrhenius needs positive resistances,
            which the log parameterisation guarantees, so a subspace model that
            fell back to linear interpolation becomes Arrhenius here.
        progress: True prints ``step``/``cost`` as it goes; a callable gets ``(step, cost)``.
        fit_base: False keeps the base model fixed and fits only the effects (and the
            initial states if asked): a few parameters, fast; how the discrepancy
            workflow scores a candidate effect.
        trim_knee: leave out each test's end-of-discharge knee (:mod:`lpvjax.trim`), as
            identification does; each trim is warned.
    """
    tests = list(tests)
    if trim_knee:
        tests, knees = trim_knees(tests, ocv)
        for k in knees:
            warnings.warn(k.describe(), stacklevel=2)
    if not tests:
        raise DataError("refine: no tests given.")
    base, effects = split_model(model)
    check_temperatures(base, [t.temperature_c for t in tests], extrapolate=extrapolate, what="refine")
    if not fit_base and not effects and not fit_initial_state:
        raise DataError("refine: fit_base=False leaves nothing to fit; give an ExtendedModel with effects.")
    if interpolation is not None and interpolation != base.interpolation:
        base = LPVModel(base.temperatures_c, base.knots, base.log_tau, base.r_coef, base.r0_coef,
                        interpolation, base.soc_range)
    model = ExtendedModel(base, effects) if effects else base
    notes: list[str] = []
    params_all = to_params(model, len(tests), notes)
    for msg in notes:
        warnings.warn(msg, stacklevel=2)
    batch = make_batch(tests, ocv, weights, extrapolate, model)
    params0, prob = make_problem(params_all, batch, ocv, smooth_soc=smooth_soc,
                                 smooth_temperature=smooth_temperature, fit_initial_state=fit_initial_state,
                                 fit_base=fit_base)
    report = _print_progress if progress is True else (progress if callable(progress) else None)
    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol, linear_solver=lx.Normal(lx.Cholesky()),
                                     verbose=_verbose if report else False)
    t0 = time.perf_counter()
    cost0, rms0 = (float(x) if x.ndim == 0 else np.asarray(x) for x in _cost_and_rms(params0, prob))
    _progress_sink[:] = [report] if report else []
    try:
        with single_thread_lapack():
            sol = _solve(solver, params0, prob, int(max_steps))
        p_best = sol.value
        n_steps = int(sol.stats["num_steps"])
        if sol.result == optx.RESULTS.successful:
            status = "converged"
        elif sol.result == optx.RESULTS.nonlinear_max_steps_reached:
            status = "max-steps"
        else:
            status = f"failed: {sol.result}"
        cost1, rms1 = (float(x) if x.ndim == 0 else np.asarray(x) for x in _cost_and_rms(p_best, prob))
    except Exception as e:  # noqa: BLE001 - a failure inside the solve must not lose the starting model
        p_best, n_steps, status, cost1, rms1 = params0, 0, f"failed: {type(e).__name__}: {e}", cost0, rms0
    finally:
        _progress_sink.clear()
    if not np.isfinite(cost1) or cost1 > cost0:
        status = f"no-improvement ({status})"
        p_best, cost1, rms1 = params0, cost0, rms0
    seconds = time.perf_counter() - t0
    p_best = p_best if prob.frozen is None else eqx.combine(p_best, prob.frozen)
    x0 = np.asarray(p_best.x0) * X0_SCALE if fit_initial_state else np.zeros((len(tests), model.order))
    return RefineResult(
        to_model(p_best, model), x0, rms0, rms1, batch.sources, status, n_steps, cost0, cost1, seconds,
        tuple(notes),
    )
