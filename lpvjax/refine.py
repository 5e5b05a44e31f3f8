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

Each Levenberg-Marquardt step solves the damped normal equations assembled
test by test from the analytic sensitivities (:mod:`lpvjax._normal`), so a
step costs a few scans and one Cholesky factorisation of a matrix of the
size of the parameter vector, never a dense Jacobian over all samples.

The cost is ``mean over samples of (error / 1 mV)^2`` (so it reads as a
squared RMS in mV) plus optional smoothness penalties on the second
differences of the log parameters across SoC nodes and across temperature
knots.  The input model is never modified; an unconverged or failed solve
returns the best model found with its status.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array

from ._lapack_threads import single_thread_lapack
from ._normal import NormalLevenbergMarquardt
from ._response import (
    X0_SCALE,
    full_params,
    penalty_residuals,
    problem_residuals,
    sample_scale,
)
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
from ._status import Status as Status
from .data import Test
from .effects import ExtendedModel, split_model
from .errors import DataError
from .model import LPVModel, check_temperatures
from .ocv import OCVTable
from .rests import longest_rest_s
from .trim import trim_knees


@dataclasses.dataclass(frozen=True, kw_only=True)
class RefineOptions:
    """The settings of :func:`refine` (and of the refits of :func:`lpvjax.diagnose.repair`).

    ``refine(model, tests, ocv, options=RefineOptions(max_steps=30))`` and
    ``refine(model, tests, ocv, max_steps=30)`` are the same call; keywords given next to
    ``options`` override its fields (:meth:`with_`).

    Attributes:
        smooth_soc, smooth_temperature: weights of the second-difference penalties on the log
            parameters across SoC nodes and temperature knots (a unit penalty costs as much as
            1 mV^2 of squared RMS).  The small defaults barely bias the fit; they remove the
            flat directions (parameters the data do not determine) in which LM otherwise
            creeps without meeting its tolerance.
        fit_initial_state: also fit each test's initial branch voltages (V).  Off by default:
            campaign tests start after a long rest (zero branch voltages), which is also how
            they are validated; a free initial state there lets a very slow branch absorb
            offsets (hysteresis, OCV error) that a zero-state simulation then shows.
        max_steps: Levenberg-Marquardt step budget.
        rtol, atol: optimistix convergence tolerances (relative; absolute, in units of the cost).
        ftol, patience: the solve also stops when ``patience`` accepted steps in a row each
            lowered the cost by at most ``ftol`` of it (``ftol = 0``: only optimistix's test,
            which asks every residual sample to stop moving; on a DFN campaign of 1.2e5 samples
            that took 90 steps, the last 50 of them lowering the cost by 1e-4 of it in all).
        extrapolate: allow test temperatures outside the model's grid.
        interpolation: temperature interpolation of the refined model (``"arrhenius"`` or
            ``"linear"``, see :class:`~lpvjax.model.LPVModel`); ``None`` keeps the starting
            model's.  Arrhenius needs positive resistances, which the log parameterisation
            guarantees, so a subspace model that fell back to linear interpolation becomes
            Arrhenius here.
        progress: ``True`` prints ``step``/``cost`` as it goes; a callable gets ``(step, cost)``
            (pass the same function across calls: another one compiles the solve again).
        fit_base: ``False`` keeps the base model fixed and fits only the effects (and the
            initial states if asked): a few parameters, fast.
        trim_knee: leave out each test's end-of-discharge knee (:mod:`lpvjax.trim`), as
            identification does; each trim is warned.
        max_tau_s: a cap on every branch time constant (s), held by a one-sided penalty;
            ``None`` (the default): no cap; ``"auto"``: set from the tests and the starting model
            (:func:`default_tau_cap_s`: twice the longer of the tests' longest rest and the
            starting model's slowest time constant, so it never binds at the start).  A branch
            far slower than the tests' rests no longer relaxes in them: it integrates the
            current (per direction and SoC node), and can take over an offset or a hysteresis
            that belongs to an effect (:mod:`lpvjax.diagnose` caps its refits so).  Not the
            default of a plain refinement: on a known-truth entropic campaign the capped slow
            branch absorbs part of the offset that the uncapped one leaves to the entropic term.
    """

    smooth_soc: float = 1e-3
    smooth_temperature: float = 1e-3
    fit_initial_state: bool = False
    max_steps: int = 100
    rtol: float = 1e-4
    atol: float = 1e-6
    ftol: float = 1e-6
    patience: int = 3
    extrapolate: bool = False
    interpolation: str | None = "arrhenius"
    progress: bool | Callable[[int, float], None] = False
    fit_base: bool = True
    trim_knee: bool = True
    max_tau_s: float | str | None = None

    def __post_init__(self):
        ftol, patience = self.ftol, self.patience
        if isinstance(ftol, bool) or not isinstance(ftol, (int, float)) or not ftol >= 0.0:
            raise DataError(f"RefineOptions: ftol={ftol!r:.40} is invalid; give a relative cost decrease >= 0 "
                            "(e.g. 1e-6; 0 switches the stall test off).")
        if isinstance(patience, bool) or not isinstance(patience, int) or patience < 1:
            raise DataError(f"RefineOptions: patience={patience!r:.40} is invalid; give a whole number of "
                            "LM steps >= 1 (e.g. 3).")
        cap = self.max_tau_s
        if not (cap is None or cap == "auto") and (
                isinstance(cap, bool) or not isinstance(cap, (int, float)) or not 0.0 < cap < np.inf):
            raise DataError(f"RefineOptions: max_tau_s={cap!r:.40} is invalid; give a time constant in seconds > 0 "
                            "(e.g. 1800), \"auto\" (set from the tests' rests) or None for no cap.")

    def with_(self, **changes) -> RefineOptions:
        """A copy with ``changes`` (field names of this class; anything else is a ``TypeError``)."""
        return dataclasses.replace(self, **changes) if changes else self


@dataclasses.dataclass(frozen=True, kw_only=True)
class RefineResult:
    """Outcome of :func:`refine` (a host-side report, not a pytree).

    Attributes:
        model: the refined model (the best found; the input model if nothing improved it).
        initial_states_v: estimated initial branch voltages per test (V), shape (n_tests, n).
        rms_before_mv, rms_after_mv: open-loop RMS error (mV) per test before and after.
        sources: the test of each RMS entry.
        status: how the solve ended (:class:`Status`; compares equal to ``"converged"``, ...).
        message: the status as text, with the reason: ``"converged"``, ``"max-steps"``,
            ``"failed: ..."`` or ``"no-improvement (...)"``.
        n_steps: LM steps taken.
        cost_before, cost_after: the least-squares cost (squared RMS in mV plus penalties).
        seconds: wall time of the solve (s), compile included.
        notes: warnings raised while setting up the problem.
        tau_cap_s: the cap on the time constants that the solve held (s; ``inf``: none).
    """

    model: LPVModel | ExtendedModel
    initial_states_v: np.ndarray
    rms_before_mv: np.ndarray
    rms_after_mv: np.ndarray
    sources: tuple[str, ...]
    status: Status
    message: str
    n_steps: int
    cost_before: float
    cost_after: float
    seconds: float
    notes: tuple[str, ...] = ()
    tau_cap_s: float = float("inf")

    @property
    def converged(self) -> bool:
        """Whether the solver met its tolerances."""
        return self.status == Status.CONVERGED

    @property
    def at_tau_cap(self) -> int:
        """How many of the refined base model's time constants ended at ``tau_cap_s``
        (:func:`n_at_tau_cap`)."""
        return n_at_tau_cap(self.model, self.tau_cap_s)


#: :func:`default_tau_cap_s`: the default cap on the time constants, as a multiple of the tests'
#: longest rest (or of the starting model's slowest time constant).
TAU_CAP_FACTOR = 2.0


def default_tau_cap_s(model: LPVModel | ExtendedModel, tests: Sequence[Test]) -> float:
    """The default cap (s) on the branch time constants of a refit (``max_tau_s="auto"``):
    :data:`TAU_CAP_FACTOR` times the longer of the ``tests``' longest rest
    (:func:`lpvjax.rests.longest_rest_s`) and ``model``'s slowest time constant.

    A branch much slower than every rest never relaxes in the tests: it integrates the current
    (per direction and SoC node), so a refit can let it take over an offset or a hysteresis
    (leaving an effect meant for it a constant), and it extrapolates as a drift beyond the
    tests.  The cap never binds at the start."""
    base, _ = split_model(model)
    slowest = float(np.exp(np.max(np.asarray(base.log_tau))))
    return TAU_CAP_FACTOR * max(longest_rest_s(tests), slowest)


def n_at_tau_cap(model: LPVModel | ExtendedModel, cap_s: float) -> int:
    """How many of ``model``'s base time constants (temperature knots x branches) lie at or
    above 0.99 ``cap_s`` (0 for an infinite cap)."""
    if not np.isfinite(cap_s):
        return 0
    base, _ = split_model(model)
    return int(np.sum(np.asarray(base.log_tau) >= np.log(0.99 * cap_s)))


@eqx.filter_jit
def _cost_and_rms(free: RefineParams, prob: Problem) -> tuple[Array, Array]:
    """Least-squares cost and the unweighted open-loop RMS error (mV) of every test."""
    params = full_params(free, prob)
    b = prob.batch
    err = batch_response(params, b, prob.ocv) - b.y  # one simulation serves the cost and the RMS
    penalties = penalty_residuals(params, prob.smooth_soc, prob.smooth_temperature, prob.log_tau_max)
    cost = jnp.sum((err * sample_scale(b)) ** 2) + jnp.sum(penalties**2)
    rms = 1e3 * jnp.sqrt(jnp.sum((err * b.mask) ** 2, axis=1) / jnp.sum(b.mask, axis=1))
    return cost, rms


def _print_progress(step: int, cost: float) -> None:
    print(f"  refine step {step:4d}  cost {cost:.6g}", flush=True)


#: The solve's ``options`` and ``tags`` (optimistix's): forward-mode Jacobians, no structure tags.
_OPTIONS = {"jac": "fwd"}
_TAGS: frozenset = frozenset()


def _with_aux(y, prob):
    return problem_residuals(y, prob), None


def _finite(y) -> Array:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(y)]))


@eqx.filter_jit
def _lm_init(solver, y0: RefineParams, prob: Problem):
    """The solver's first state, and whether it already terminates (as optimistix's loop starts)."""
    f_struct, aux_struct = jax.eval_shape(lambda: _with_aux(y0, prob))
    state = solver.init(_with_aux, y0, prob, _OPTIONS, f_struct, aux_struct, _TAGS)
    stop, result = solver.terminate(_with_aux, y0, prob, _OPTIONS, state, _TAGS)
    return state, stop, optx.RESULTS.where(_finite(y0), result, optx.RESULTS.nonfinite)


#: LM steps per compiled call of :func:`_solve` when it reports (its progress arrives in bursts of these).
REPORT_CHUNK = 8


@eqx.filter_jit
def _lm_chunk(solver, y: RefineParams, state, stop, result, n_done, max_steps, prob: Problem, chunk):
    """Up to ``chunk`` LM steps of optimistix's loop from ``(y, state)``, and ``(step, cost)`` of the first
    :data:`REPORT_CHUNK` of them.

    The loop body is optimistix's (``step``, then ``terminate`` on the state it leads to), run
    while the solver has not stopped or failed and fewer than ``max_steps`` steps are done in
    all (``n_done`` before this call).  ``chunk`` and ``max_steps`` are traced, so one compiled
    program serves every budget.  Returns the new ``(y, state, stop, result, n_done)`` and a
    ``(REPORT_CHUNK, 2)`` table of the step number and cost (the state a step started from;
    rows past the last step reported are NaN).
    """
    dynamic, static = eqx.partition(state, eqx.is_array)
    ok = optx.RESULTS.successful

    def cond(carry):
        _, _, stop_, result_, n_, k, _ = carry
        return (k < chunk) & (n_ < max_steps) & jnp.invert(stop_) & (result_ == ok)

    def body(carry):
        y_, dyn, _, _, n_, k, table = carry
        st = eqx.combine(dyn, static)
        y_new, st_new, _ = solver.step(_with_aux, y_, prob, _OPTIONS, st, _TAGS)
        stop_, result_ = solver.terminate(_with_aux, y_, prob, _OPTIONS, st_new, _TAGS)
        result_ = optx.RESULTS.where(_finite(y_), result_, optx.RESULTS.nonfinite)
        inner = st[0]
        cost = 0.5 * sum(jnp.sum(r ** 2) for r in jax.tree.leaves(inner.f_info.residual))
        table = table.at[k].set(jnp.stack([inner.num_steps.astype(cost.dtype), cost]), mode="drop")
        return y_new, eqx.partition(st_new, eqx.is_array)[0], stop_, result_, n_ + 1, k + 1, table

    table0 = jnp.full((REPORT_CHUNK, 2), jnp.nan)
    y, dynamic, stop, result, n_done, _, table = jax.lax.while_loop(
        cond, body, (y, dynamic, stop, result, n_done, jnp.array(0), table0))
    return y, eqx.combine(dynamic, static), stop, result, n_done, table


def _solve(solver, params0: RefineParams, prob: Problem, max_steps: int,
           report: Callable[[int, float], None] | None = None) -> tuple[RefineParams, object, int]:
    """The Levenberg-Marquardt solve: optimistix's loop (``init``, then ``step`` and ``terminate``
    until the solver stops, fails or ``max_steps`` is spent), as :func:`optimistix.least_squares`
    runs it.

    Silent, it is one compiled loop; with ``report``, compiled chunks of :data:`REPORT_CHUNK`
    steps, after each of which ``report(step, cost)`` hears its steps.  No compiled program holds
    a host callback, so JAX's persistent cache keeps them (a solve that reported from inside its
    loop could not be cached and compiled again on every run).  Returns the final parameters,
    the optimistix result and the number of steps.
    """
    state, stop, result = _lm_init(solver, params0, prob)
    y, n = params0, np.asarray(0)
    ok = optx.RESULTS.successful
    while int(n) < max_steps and not bool(stop) and bool(result == ok):
        chunk = REPORT_CHUNK if report is not None else max_steps
        y, state, stop, result, n, table = _lm_chunk(solver, y, state, stop, result, n, np.asarray(max_steps), prob,
                                                    np.asarray(chunk))
        for step, cost in (np.asarray(table) if report is not None else ()):
            if np.isfinite(step):
                report(int(step), float(cost))
    if bool(result == ok) and not bool(stop):
        result = optx.RESULTS.nonlinear_max_steps_reached
    return y, result, int(n)


def refine(
    model: LPVModel | ExtendedModel,
    tests: Sequence[Test],
    ocv: OCVTable,
    *,
    options: RefineOptions | None = None,
    weights: Sequence[float] | None = None,
    **keywords,
) -> RefineResult:
    """Refine ``model`` on ``tests`` (all temperatures jointly) by Levenberg-Marquardt.

    Args:
        model: the starting model (e.g. from :func:`~lpvjax.pipeline.fit_campaign`), plain or an
            :class:`~lpvjax.effects.ExtendedModel` (its effects are fitted jointly); unchanged.
        tests: the tests to fit, at temperatures inside the model's grid.
        ocv: the OCV table.
        options: the settings (:class:`RefineOptions`; default ``RefineOptions()``).
        weights: one non-negative weight per test (default 1); 0 excludes a test.
        **keywords: fields of :class:`RefineOptions` (``max_steps=30``, ``smooth_soc=...``,
            ``progress=True``, ...), overriding those of ``options``.

    Returns:
        The :class:`RefineResult`: the best model found, its :class:`Status` and message, and
        the RMS errors (mV) per test before and after.

    Raises:
        DataError: no tests, nothing to fit, or bad weights or temperatures (an unconverged or
            failed solve is not raised: it is the result's ``status``).
        TypeError: a keyword that is not a field of :class:`RefineOptions`.
    """
    opt = (options or RefineOptions()).with_(**keywords)
    tests = list(tests)
    if opt.trim_knee:
        tests, knees = trim_knees(tests, ocv)
        for k in knees:
            warnings.warn(k.describe(), stacklevel=2)
    if not tests:
        raise DataError("refine: no tests given.")
    base, effects = split_model(model)
    check_temperatures(base, [t.temperature_c for t in tests], extrapolate=opt.extrapolate, what="refine")
    if not opt.fit_base and not effects and not opt.fit_initial_state:
        raise DataError("refine: fit_base=False leaves nothing to fit; give an ExtendedModel with effects.")
    if opt.interpolation is not None and opt.interpolation != base.interpolation:
        base = LPVModel(base.temperatures_c, base.knots, base.log_tau, base.r_coef, base.r0_coef,
                        opt.interpolation, base.soc_range)
    model = ExtendedModel(base, effects) if effects else base
    notes: list[str] = []
    params_all = to_params(model, len(tests), notes)
    for msg in notes:
        warnings.warn(msg, stacklevel=2)
    batch = make_batch(tests, ocv, weights, opt.extrapolate, model)
    cap = default_tau_cap_s(model, tests) if opt.max_tau_s == "auto" else opt.max_tau_s
    params0, prob = make_problem(params_all, batch, ocv, smooth_soc=opt.smooth_soc,
                                 smooth_temperature=opt.smooth_temperature,
                                 fit_initial_state=opt.fit_initial_state, fit_base=opt.fit_base,
                                 max_tau_s=cap)
    report = _print_progress if opt.progress is True else (opt.progress if callable(opt.progress) else None)
    solver = NormalLevenbergMarquardt(prob, rtol=opt.rtol, atol=opt.atol, ftol=opt.ftol, patience=opt.patience)
    t0 = time.perf_counter()
    cost0, rms0 = (float(x) if x.ndim == 0 else np.asarray(x) for x in _cost_and_rms(params0, prob))
    try:
        with single_thread_lapack():
            p_best, result, n_steps = _solve(solver, params0, prob, int(opt.max_steps), report)
        if result == optx.RESULTS.successful:
            status, message = Status.CONVERGED, "converged"
        elif result == optx.RESULTS.nonlinear_max_steps_reached:
            status, message = Status.MAX_STEPS, "max-steps"
        else:
            status, message = Status.FAILED, f"failed: {result}"
        cost1, rms1 = (float(x) if x.ndim == 0 else np.asarray(x) for x in _cost_and_rms(p_best, prob))
    except Exception as e:  # noqa: BLE001 - a failure inside the solve must not lose the starting model
        p_best, n_steps, cost1, rms1 = params0, 0, cost0, rms0
        status, message = Status.FAILED, f"failed: {type(e).__name__}: {e}"
    if not np.isfinite(cost1) or cost1 > cost0:
        status, message = Status.NO_IMPROVEMENT, f"no-improvement ({message})"
        p_best, cost1, rms1 = params0, cost0, rms0
    seconds = time.perf_counter() - t0
    p_best = p_best if prob.frozen is None else eqx.combine(p_best, prob.frozen)
    x0 = np.asarray(p_best.x0) * X0_SCALE if opt.fit_initial_state else np.zeros((len(tests), model.order))
    return RefineResult(
        model=to_model(p_best, model), initial_states_v=x0, rms_before_mv=rms0, rms_after_mv=rms1,
        sources=batch.sources, status=status, message=message, n_steps=n_steps, cost_before=cost0,
        cost_after=cost1, seconds=seconds, notes=tuple(notes), tau_cap_s=float("inf") if cap is None else float(cap),
    )
